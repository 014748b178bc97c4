"""Scene-source throughput: TFRecord read MB/s with CRCs checked (and with Scene decode) vs a raw read()."""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from magnified.types.roadgraph import FeatureKind, MapFeature, Roadgraph  # noqa: E402
from magnified.types.scene import Scene, Tracks
from sim.scenes.tfrecord import iter_records  # noqa: E402
from sim.scenes.womd import iter_scenes, write_scenes  # noqa: E402
from sim.scenes.synthetic.generate import generate_scenes

MB = 1e6


def womd_sized_scene(rng: np.random.Generator, name: str, num_tracks: int = 64, num_lanes: int = 150,
                     points_per_lane: int = 60) -> Scene:
    """A random scene about the size of a real WOMD Scenario (~0.5-1 MB serialised)."""
    a, t = num_tracks, 91
    f32 = lambda: rng.normal(0, 5, (a, t)).astype(np.float32)  # noqa: E731
    valid = rng.random((a, t)) < 0.9
    valid[0, 10] = True
    tracks = Tracks(x=rng.normal(0, 50, (a, t)), y=rng.normal(0, 50, (a, t)), z=rng.normal(0, 1, (a, t)),
                    heading=f32(), vx=f32(), vy=f32(), length=np.abs(f32()), width=np.abs(f32()),
                    height=np.abs(f32()), valid=valid, object_type=rng.integers(1, 4, a).astype(np.int8),
                    ids=np.arange(a, dtype=np.int64))
    feats = [MapFeature(id=i, kind=FeatureKind.LANE, points=rng.normal(0, 80, (points_per_lane, 3)), subtype=2,
                        entry_lanes=(i - 1,), exit_lanes=(i + 1,), speed_limit_mph=25.0)
             for i in range(num_lanes)]
    feats += [MapFeature(id=10_000 + i, kind=FeatureKind.ROAD_EDGE, points=rng.normal(0, 80, (40, 3)), subtype=1)
              for i in range(num_lanes // 2)]
    return Scene(scenario_id=name, timestamps_s=np.arange(t) * 0.1, current_time_index=10, sdc_index=0,
                 tracks=tracks, roadgraph=Roadgraph(tuple(feats)))


def write_fixture(out_dir: Path, num_scenes: int, num_shards: int = 2, seed: int = 0) -> list[Path]:
    rng = np.random.default_rng(seed)
    paths = []
    per_shard = -(-num_scenes // num_shards)
    for k in range(num_shards):
        path = out_dir / f"bench.tfrecord-{k:05d}-of-{num_shards:05d}"
        n = min(per_shard, num_scenes - k * per_shard)
        write_scenes(path, [womd_sized_scene(rng, f"bench-{k}-{i}") for i in range(n)])
        paths.append(path)
    return paths


def _best_of(repeats: int, fn) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def raw_read(paths: list[Path]) -> int:
    """Baseline: read() every byte of every file."""
    total = 0
    for p in paths:
        with open(p, "rb") as f:
            total += len(f.read())
    return total


def framed_read(paths: list[Path]) -> int:
    """Every record, with length and data CRCs checked."""
    return sum(len(data) for p in paths for _, data in iter_records(p))


def decoded_read(paths: list[Path]) -> int:
    """Every record, CRC-checked and decoded into a Scene (route built)."""
    return sum(1 for _ in iter_scenes(paths))


def bench_read(paths: list[Path], repeats: int) -> dict:
    """MB/s of raw read(), CRC-checked framing, and full Scene decode, on the same (page-cached) bytes."""
    size = sum(p.stat().st_size for p in paths)
    raw_read(paths)  # warm the page cache so every variant reads from memory
    t_raw, n_raw = _best_of(repeats, lambda: raw_read(paths))
    t_crc, n_data = _best_of(repeats, lambda: framed_read(paths))
    t_dec, n_scenes = _best_of(max(1, repeats // 2), lambda: decoded_read(paths))
    assert n_raw == size and n_data < size
    return {"bytes": size, "scenes": n_scenes, "raw_mb_s": size / t_raw / MB, "crc_mb_s": size / t_crc / MB,
            "decode_mb_s": size / t_dec / MB, "decode_scenes_s": n_scenes / t_dec}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--num-scenes", type=int, default=24, help="WOMD-sized scenes in the read fixture")
    parser.add_argument("--repeats", type=int, default=5, help="timed passes per variant (best is kept)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        paths = write_fixture(Path(tmp), args.num_scenes)
        print(f"fixture: {args.num_scenes} scenes in {len(paths)} shards, "
              f"{sum(p.stat().st_size for p in paths) / MB:.1f} MB, written in {time.perf_counter() - start:.1f} s")
        r = bench_read(paths, args.repeats)
    print(f"raw read():            {r['raw_mb_s']:9.1f} MB/s")
    print(f"TFRecord, CRC checked: {r['crc_mb_s']:9.1f} MB/s  ({r['crc_mb_s'] / r['raw_mb_s']:.3f} x raw)")
    print(f"CRC + Scene decode:    {r['decode_mb_s']:9.1f} MB/s  ({r['decode_scenes_s']:.1f} scenes/s, "
          f"{r['decode_mb_s'] / r['raw_mb_s']:.4f} x raw)")
    print(json.dumps({"name": "scene_read_throughput_crc", "value": round(r["crc_mb_s"], 1), "unit": "MB/s",
                      "baseline": "raw read() of the same bytes", "baseline_value": round(r["raw_mb_s"], 1),
                      "ratio": round(r["crc_mb_s"] / r["raw_mb_s"], 4)}))
    bench_generator()


def bench_generator(num_scenes: int = 60, seed: int = 0) -> dict:
    """Synthetic generator scenes/s (sim.scenes.synthetic.generate.generate_scenes, checks and retries included), against
    encoding and writing the same scenes as a Scenario TFRecord shard (sim.scenes.womd.write_scenes)."""

    next(iter(generate_scenes(1, seed + 1)))  # warm imports and caches outside the timing
    start = time.perf_counter()
    scenes = list(generate_scenes(num_scenes, seed))
    t_gen = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        write_scenes(Path(tmp) / "scenes.tfrecord-00000-of-00001", scenes)
        t_write = time.perf_counter() - start
        size = (Path(tmp) / "scenes.tfrecord-00000-of-00001").stat().st_size
    gen, write = num_scenes / t_gen, num_scenes / t_write
    print(f"generator: {num_scenes} scenes in {t_gen:.2f} s = {gen:.1f} scenes/s "
          f"({gen * 9.1:.0f} x real time of 9.1 s logs), {size / num_scenes / 1e3:.0f} kB per scene")
    print(f"encode + write of the same scenes: {write:.1f} scenes/s; generate / write = {gen / write:.2f}")
    result = {"name": "synthetic_generator_scenes_per_s", "value": round(gen, 1), "unit": "scenes/s",
              "baseline": "encode + write (sim.scenes.womd.write_scenes) of the same scenes", "baseline_value": round(write, 1),
              "ratio": round(gen / write, 3)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
