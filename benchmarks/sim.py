"""Simulator steps/s (log replay + metrics, no policy) vs highway-env's env.step on the same traffic; eval time split."""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from magnified.config import load_config  # noqa: E402
from sim import simulator  # noqa: E402
from sim.eval.closed_loop import EvalSettings, Timing, evaluate_batch  # noqa: E402
from sim.eval.results import closed_loop_record
from sim.scenes.highway.adapter import make_env  # noqa: E402
from sim.scenes.highway.recording import record_episode
from sim.eval.baselines import make_planner  # noqa: E402
from magnified.io.checkpoint import checkpoint_dir, save_checkpoint
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer

ENV_ID = "highway-v0"


def recorded_scene(vehicles: int, seed: int):
    """A highway-env episode (its IDM/MOBIL ego) recorded as a 91-step Scene holding every vehicle."""
    env = make_env(ENV_ID, {"vehicles_count": vehicles})
    for k in range(20):
        scene = record_episode(env, ENV_ID, seed + k, agent_radius_m=1e9)
        if scene is not None:
            env.close()
            return scene
    raise RuntimeError("no clean highway-env episode in 20 seeds")


def our_steps_per_s(scene, agents: str, seconds: float) -> tuple[float, int]:
    """Log-replayed episodes (ego on its log, 80 steps + the closed-loop metrics) per second x 80."""
    tr = scene.tracks
    poses = np.stack([tr.x[0], tr.y[0], tr.heading[0], tr.speed[0]], -1)  # (T, 4) the logged ego

    def episode():
        st = simulator.reset(scene, agents)
        for t in range(st.start + 1, st.end + 1):
            st = simulator.step(st, poses[t])
        closed_loop_record(st, 0.0, st.dt)
        return st.end - st.start

    episode()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        steps += episode()
    return steps / (time.perf_counter() - start), steps


def highway_steps_per_s(vehicles: int, seed: int, seconds: float) -> tuple[float, int]:
    """highway-env's own env.step at 10 Hz (simulation and policy), IDLE action, Kinematics observation."""
    env = make_env(ENV_ID, {"vehicles_count": vehicles})
    env.reset(seed=seed)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated, _ = env.step(1)  # IDLE
        steps += 1
        if terminated or truncated:
            env.reset(seed=seed + steps)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate, steps


def eval_split(scene, num_scenes: int, policy: str, cfg) -> Timing:
    """Policy vs simulation time of a full closed-loop evaluation (K = 5) of num_scenes copies of scene."""
    _, timing = evaluate_batch([scene] * num_scenes, make_planner(policy, cfg), EvalSettings(5, "log"))
    return timing


def model_checkpoint(tmp: str, cfg) -> str:
    """An untrained checkpoint of the default model (for the policy's share of the time; not its skill)."""
    import torch


    torch.set_num_threads(1)
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    return str(save_checkpoint(checkpoint_dir(tmp, 1), build_policy(cfg, tok, device="cpu"), tok, cfg, {"step": 1}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--vehicles", type=int, default=50, help="highway-env vehicles_count (its default)")
    p.add_argument("--seconds", type=float, default=4.0, help="time per throughput measurement [s]")
    p.add_argument("--scenes", type=int, default=8, help="scenes in the time-split evaluation")
    p.add_argument("--model-scenes", type=int, default=2, help="scenes evaluated with the untrained default model (0: skip)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    scene = recorded_scene(args.vehicles, args.seed)
    n_obj = scene.tracks.num_objects
    ours, our_n = our_steps_per_s(scene, "log", args.seconds)
    idm, idm_n = our_steps_per_s(scene, "idm", args.seconds)
    hw, hw_n = highway_steps_per_s(args.vehicles, args.seed, args.seconds)
    print(f"scene: {ENV_ID} recorded, {n_obj} objects (ego included), {scene.num_steps} steps")
    print(f"simulator, log replay + metrics : {ours:9.1f} steps/s  ({our_n} steps)")
    print(f"simulator, IDM agents + metrics : {idm:9.1f} steps/s  ({idm_n} steps)")
    print(f"highway-env env.step (10 Hz)    : {hw:9.1f} steps/s  ({hw_n} steps)")
    print(f"ratio log replay / highway-env  : {ours / hw:.2f}x; IDM / highway-env: {idm / hw:.2f}x")

    cfg = load_config()
    t = eval_split(scene, args.scenes, "constant_velocity", cfg)
    total = t.policy_s + t.sim_s
    print(f"eval split, constant_velocity, {args.scenes} scenes x 80 steps, K=5: policy {t.policy_s:.3f} s "
          f"({100 * t.policy_s / total:.1f} %), simulation {t.sim_s:.3f} s ({100 * t.sim_s / total:.1f} %)")
    if args.model_scenes > 0:
        with tempfile.TemporaryDirectory() as tmp:
            t = eval_split(scene, args.model_scenes, model_checkpoint(tmp, cfg), cfg)
        total = t.policy_s + t.sim_s
        print(f"eval split, untrained default model, {args.model_scenes} scenes, K=5 ({t.policy_calls} batched calls): "
              f"policy {t.policy_s:.2f} s ({100 * t.policy_s / total:.1f} %), simulation {t.sim_s:.2f} s "
              f"({100 * t.sim_s / total:.1f} %)")
    print(json.dumps({"name": "sim_steps_per_s_log_replay_metrics", "value": round(ours, 1), "unit": "steps/s",
                      "baseline": f"highway-env env.step, {args.vehicles} vehicles, 10 Hz",
                      "baseline_value": round(hw, 1), "ratio": round(ours / hw, 3)}))


if __name__ == "__main__":
    main()
