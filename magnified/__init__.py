"""The method, pure and process-free: scene types, model inputs, metrics, the policy, RL, file formats and the
Zenoh transport. Nothing here starts a process; actors, learner, evaluator and the Gymnasium env all import it,
so they see a scene, a plan and a cost the same way."""
