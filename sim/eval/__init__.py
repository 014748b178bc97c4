"""Evaluation: the one re-plan loop (open and closed loop, used by the evaluator, the Gymnasium env and the live
highway loop), the baseline policies, the outputs (metrics.json, per_scene.jsonl, plots) and videos."""
