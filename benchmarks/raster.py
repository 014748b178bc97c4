"""Raster frames/s vs highway-env's own pygame rgb_array rendering of the same scene; tokenizer throughput."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402,F401  (registers the envs)
import numpy as np  # noqa: E402

from magnified.config import RasterConfig, load_config  # noqa: E402
from magnified.inputs.prompt import build_prompt  # noqa: E402
from magnified.inputs.raster import render  # noqa: E402
from magnified.inputs.tokenizer import BuiltinTokenizer, HFTokenizer  # noqa: E402
from magnified.inputs.codec import encode_plan  # noqa: E402
from sim.scenes.highway.adapter import HighwayAdapter  # noqa: E402


def per_second(fn, seconds: float) -> float:
    """Calls of fn per second over about `seconds` (after one warm-up call)."""
    fn()
    n, start = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n / elapsed


def best_rates(fns: dict, seconds: float, rounds: int = 5) -> dict:
    """Best calls/s of each fn over `rounds` alternating rounds of seconds/rounds each: the machine
    is shared, so alternating and keeping the best round compares both sides under the same load."""
    best = {name: 0.0 for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            best[name] = max(best[name], per_second(fn, seconds / rounds))
    return best


def highway_env_renderer(size: int, meters_per_px: float, vehicles: int, seed: int):
    """(env, render fn, vehicle count): highway-env's env.render() (pygame, rgb_array, offscreen)
    at size x size and the same m/px."""
    config = {"screen_width": size, "screen_height": size, "offscreen_rendering": True,
              "scaling": 1.0 / meters_per_px, "vehicles_count": vehicles}
    env = gym.make("highway-v0", render_mode="rgb_array", config=config, disable_env_checker=True)
    env.reset(seed=seed)
    try:
        env.render()
        # highway-env turns its viewer off under SDL_VIDEODRIVER=dummy and returns black frames;
        # offscreen drawing needs no display, so turn it back on to time real drawing.
        env.unwrapped.viewer.enabled = True
        frame = env.render()
        assert frame.shape[:2] == (size, size) and frame.std() > 0, "highway-env drew nothing"
    except Exception:
        env.close()
        raise
    return env, env.render, len(env.unwrapped.road.vehicles)


def tokenizer_rates(seconds: float) -> list[dict]:
    """Encode and decode characters/s of the built-in tokenizer vs a Hugging Face BPE (Rust) trained here."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    rng = np.random.default_rng(0)
    plans = [encode_plan(np.cumsum(rng.normal(size=(16, 2)) * [3.0, 0.3], axis=0)) for _ in range(64)]
    hf = Tokenizer(models.BPE())
    hf.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    hf.decoder = decoders.ByteLevel()
    hf.train_from_iterator(plans, trainers.BpeTrainer(vocab_size=600, special_tokens=["<pad>", "<s>", "</s>"],
                                                      initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                                      show_progress=False))
    ours, theirs = BuiltinTokenizer(), HFTokenizer(hf)
    chars = sum(len(p) for p in plans)
    rows = []
    for what in ("encode", "decode"):
        rates: dict = {}
        for name, tok in (("builtin", ours), ("hf", theirs)):
            ids = [tok.encode(p).ids for p in plans]
            fn = (lambda t=tok: [t.encode(p) for p in plans]) if what == "encode" else \
                 (lambda t=tok: [t.decode(i) for i in ids])
            rates[name] = fn
        rates = {name: rate * chars for name, rate in best_rates(rates, seconds).items()}
        rows.append({"name": f"tokenizer_{what}_throughput", "value": round(rates["builtin"]), "unit": "chars/s",
                     "baseline": "Hugging Face tokenizers BPE (byte-level, Rust) via the same wrapper",
                     "baseline_value": round(rates["hf"]), "ratio": round(rates["builtin"] / rates["hf"], 3)})
    ours_per_wp = np.mean([len(ours.encode(p).ids) / 16 for p in plans])
    hf_per_wp = np.mean([len(hf.encode(p).ids) / 16 for p in plans])
    print(f"tokens per waypoint: builtin {ours_per_wp:.2f}, HF byte-level BPE (vocab 600) {hf_per_wp:.2f}")
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seconds", type=float, default=2.0, help="time per side of each measurement [s]")
    p.add_argument("--vehicles", type=int, default=50, help="highway-env vehicles_count")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    adapter = HighwayAdapter("highway-v0", seed=args.seed, config_overrides={"vehicles_count": args.vehicles},
                             agent_radius_m=1e4)
    scene = adapter.scene()
    adapter.close()
    ours_vehicles = int(scene.tracks.valid[:, scene.current_time_index].sum())
    rows = []
    for label, raster in (("default", load_config("configs/default.toml").raster),
                          ("paper", load_config("configs/paper.toml").raster)):
        raster = RasterConfig(raster_px=raster.raster_px, meters_per_px=raster.meters_per_px,
                              history_steps=raster.history_steps)
        env, env_render, theirs_vehicles = highway_env_renderer(raster.raster_px, raster.meters_per_px,
                                                                args.vehicles, args.seed)
        try:
            rates = best_rates({"ours": lambda r=raster: render(scene, r), "theirs": env_render}, 2 * args.seconds)
        finally:
            env.close()
        ours, theirs = rates["ours"], rates["theirs"]
        size = raster.raster_px
        rows.append({"name": f"raster_fps_{size}", "value": round(ours, 1), "unit": "frames/s",
                     "baseline": f"highway-env 1.12 pygame rgb_array render, {size}x{size} px, same m/px, "
                                 f"{theirs_vehicles} vehicles (ours: {ours_vehicles})",
                     "baseline_value": round(theirs, 1), "ratio": round(ours / theirs, 2)})
        print(f"{label}: {size}x{size} px at {raster.meters_per_px} m/px: ours {ours:.0f} frames/s "
              f"({1e3 / ours:.2f} ms), highway-env {theirs:.0f} frames/s ({1e3 / theirs:.2f} ms)")
    rows += tokenizer_rates(args.seconds / 2)
    prompt = build_prompt(scene, load_config("configs/default.toml").prompt)
    print(f"default prompt of this scene: {len(BuiltinTokenizer().encode(prompt).ids)} built-in tokens")
    for row in rows[1:]:
        print(json.dumps(row))
    print(json.dumps(rows[0]))  # the headline figure: 128 px raster frames/s vs highway-env


if __name__ == "__main__":
    main()
