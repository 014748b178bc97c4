"""Benchmark: vectorised overlap counts and off-road flags against shapely loops on the same inputs."""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import shapely  # noqa: E402

from magnified.metrics.edges import EdgeIndex  # noqa: E402
from magnified.metrics.geometry import box_corners, plan_headings
from magnified.metrics.planning import offroad, overlap_counts  # noqa: E402

DT = 0.1  # [s]


def random_plans(rng: np.random.Generator, num_plans: int, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Smooth plans (K, T, 2) [m] from the origin at 0-15 m/s with gentle turns, and their headings."""
    speed = rng.uniform(0.0, 15.0, (num_plans, 1))
    yaw = rng.uniform(-0.15, 0.15, (num_plans, 1)) * np.arange(1, num_steps + 1) * DT  # (K, T)
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[..., None] * DT, axis=1)  # (K, T, 2)
    return xy, plan_headings(xy, 0.0)


def random_agents(rng: np.random.Generator, num_agents: int, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Traffic (A, T, 4, 2) around the ego's path: cars along +-x at 0-15 m/s; 90 % valid steps."""
    x0, y0 = rng.uniform(-20, 120, num_agents), rng.uniform(-12, 12, num_agents)
    heading = np.where(rng.random(num_agents) < 0.7, 0.0, np.pi) + rng.normal(0, 0.1, num_agents)
    speed = rng.uniform(0, 15, num_agents)
    t = np.arange(1, num_steps + 1) * DT
    x = x0[:, None] + speed[:, None] * np.cos(heading)[:, None] * t  # (A, T)
    y = y0[:, None] + speed[:, None] * np.sin(heading)[:, None] * t  # (A, T)
    corners = box_corners(x, y, heading[:, None], rng.uniform(3.5, 5.5, (num_agents, 1)), rng.uniform(1.6, 2.2, (num_agents, 1)))
    return corners, rng.random((num_agents, num_steps)) < 0.9


def _square_ring(x0: float, y0: float, x1: float, y1: float, spacing: float, clockwise: bool) -> np.ndarray:
    """A rectangle's ring (n, 2) sampled every ~spacing m, counter-clockwise unless `clockwise`."""
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    if clockwise:
        corners = corners[::-1]
    pts = []
    for a, b in zip(corners[:-1], corners[1:]):
        n = max(1, int(round(np.linalg.norm(b - a) / spacing)))
        pts.append(a + (b - a) * (np.arange(n) / n)[:, None])
    return np.concatenate(pts)


def city_grid(num_points: int, blocks: int = 7, pitch_m: float = 60.0, road_m: float = 14.0):
    """A WOMD-like street grid: the drivable area is a square with `blocks` x `blocks` city blocks
    cut out, its boundary sampled to about `num_points` road-edge points (WOMD samples 0.5 m).
    The outer ring runs counter-clockwise and each block clockwise, so the road is on the left of
    every edge. Returns the rings and the shapely polygon. The origin is mid-road."""
    size = blocks * pitch_m + road_m
    length = 4 * size + blocks * blocks * 4 * (pitch_m - road_m)
    spacing = length / num_points
    lo = -road_m / 2 - pitch_m * (blocks // 2)
    outer = _square_ring(lo, lo, lo + size, lo + size, spacing, clockwise=False)
    holes = [_square_ring(lo + road_m + i * pitch_m, lo + road_m + j * pitch_m,
                          lo + (i + 1) * pitch_m, lo + (j + 1) * pitch_m, spacing, clockwise=True)
             for i in range(blocks) for j in range(blocks)]
    return [outer] + holes, shapely.Polygon(outer, holes)


def timed(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def shapely_overlap_loop(ego: np.ndarray, agents: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The plain shapely way: a polygon per box, then a loop over (plan, step, agent)."""
    k, t = ego.shape[:2]
    agent_polys = [[shapely.Polygon(agents[a, s]) for a in range(agents.shape[0])] for s in range(t)]
    out = np.zeros((k, t), np.int32)
    for i in range(k):
        for s in range(t):
            e = shapely.Polygon(ego[i, s])
            for a, poly in enumerate(agent_polys[s]):
                # Interiors must intersect: touching does not count.
                if valid[a, s] and e.intersects(poly) and shapely.relate_pattern(e, poly, "T********"):
                    out[i, s] += 1
    return out


def shapely_offroad_loop(ego: np.ndarray, poly: shapely.Polygon) -> np.ndarray:
    """Off-road by containment in the drivable polygon, one prepared `covers` per corner."""
    shapely.prepare(poly)
    k, t = ego.shape[:2]
    out = np.zeros((k, t), bool)
    for i in range(k):
        for s in range(t):
            out[i, s] = not all(poly.covers(shapely.Point(c)) for c in ego[i, s])
    return out


def shapely_strtree_offroad(ego: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """The same question our code answers (side of the nearest edge), with shapely's STRtree for
    the nearest segments (all ties) and numpy for the side of the most perpendicular one."""
    lines = shapely.linestrings(segs)
    tree = shapely.STRtree(lines)
    pts = ego.reshape(-1, 2)
    (pi, si), dist = tree.query_nearest(shapely.points(pts), all_matches=True, return_distance=True)
    a, d = segs[si, 0], segs[si, 1] - segs[si, 0]
    w = pts[pi] - a
    cross = (d[:, 0] * w[:, 1] - d[:, 1] * w[:, 0]) / np.linalg.norm(d, axis=1)
    top = np.full(len(pts), -1.0)
    np.maximum.at(top, pi, np.abs(cross))
    side = np.full(len(pts), -np.inf)
    np.maximum.at(side, pi, np.where(np.abs(cross) == top[pi], cross, -np.inf))
    off = np.zeros(len(pts), bool)
    off[pi] = (side[pi] < 0) & (dist > 1e-9)
    return off.reshape(ego.shape[:-1]).any(-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--plans", type=int, default=64, help="plans in the batch")
    ap.add_argument("--agents", type=int, default=128, help="other agents")
    ap.add_argument("--steps", type=int, default=80, help="10 Hz steps per plan")
    ap.add_argument("--road-points", type=int, default=20_000, help="road-edge vertices")
    ap.add_argument("--repeats", type=int, default=20, help="timed repeats of the vectorised versions (best kept)")
    ap.add_argument("--baseline-repeats", type=int, default=3, help="timed repeats of the shapely loops (best kept)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    xy, heading = random_plans(rng, args.plans, args.steps)
    ego = box_corners(xy[..., 0], xy[..., 1], heading, 4.8, 2.0)  # (K, T, 4, 2)
    agents, valid = random_agents(rng, args.agents, args.steps)

    t_vec, counts = timed(lambda: overlap_counts(ego, agents, valid), args.repeats)
    t_loop, ref = timed(lambda: shapely_overlap_loop(ego, agents, valid), args.baseline_repeats)
    ego_flat = np.broadcast_to(ego[:, None], (args.plans,) + agents.shape).reshape(-1, 4, 2)
    agent_flat = np.broadcast_to(agents[None], (args.plans,) + agents.shape).reshape(-1, 4, 2)
    t_svec, hits = timed(lambda: shapely.relate_pattern(shapely.polygons(ego_flat), shapely.polygons(agent_flat),
                                                       "T********"), 1)
    ref_vec = (hits.reshape(args.plans, args.agents, args.steps) & valid[None]).sum(1)
    pairs = args.plans * args.agents * args.steps
    same = bool(np.array_equal(counts, ref) and np.array_equal(counts, ref_vec))
    print(f"overlap: {args.plans} plans x {args.agents} agents x {args.steps} steps = {pairs} box pairs, "
          f"{int(counts.sum())} overlaps, identical to shapely: {same}")
    print(f"  vectorised {t_vec * 1e3:.1f} ms | shapely loop {t_loop * 1e3:.0f} ms ({t_loop / t_vec:.0f}x) | "
          f"shapely array API {t_svec * 1e3:.0f} ms ({t_svec / t_vec:.1f}x)")
    if not same:
        raise SystemExit("overlap counts differ from shapely")

    rings, poly = city_grid(args.road_points)
    segs = np.concatenate([np.stack([r, np.roll(r, -1, axis=0)], 1) for r in rings])  # (S, 2, 2)
    t_off, (off, _) = timed(lambda: offroad(ego, segs), max(1, args.repeats // 4))
    t_build, index = timed(lambda: EdgeIndex(segs), max(1, args.repeats // 4))  # what road_edge_index caches
    t_cached, (off_cached, _) = timed(lambda: offroad(ego, index), max(1, args.repeats // 4))
    t_off_loop, off_ref = timed(lambda: shapely_offroad_loop(ego, poly), args.baseline_repeats)
    t_tree, off_tree = timed(lambda: shapely_strtree_offroad(ego, segs), args.baseline_repeats)
    same_off = bool(np.array_equal(off, off_ref) and np.array_equal(off, off_tree) and np.array_equal(off, off_cached))
    print(f"off-road: {args.plans} plans x {args.steps} steps x 4 corners vs {len(segs)} edge segments, "
          f"{int(off.sum())} off-road steps, identical to shapely: {same_off}")
    print(f"  vectorised {t_off * 1e3:.1f} ms | shapely prepared-covers loop {t_off_loop * 1e3:.0f} ms "
          f"({t_off_loop / t_off:.2f}x) | shapely STRtree nearest edge + numpy side {t_tree * 1e3:.0f} ms "
          f"({t_tree / t_off:.2f}x)")
    print(f"  with the road-edge EdgeIndex built once ({t_build * 1e3:.1f} ms) and reused, as score_plans does: "
          f"{t_cached * 1e3:.1f} ms per call ({t_off_loop / t_cached:.2f}x the covers loop)")
    if not same_off:
        raise SystemExit("off-road flags differ from shapely")
    print(json.dumps({"name": "overlap_counts_vs_shapely_loop", "value": round(t_vec * 1e3, 3), "unit": "ms",
                      "baseline": "shapely loop (intersects + relate_pattern per pair)",
                      "baseline_value": round(t_loop * 1e3, 1), "ratio": round(t_loop / t_vec, 1)}))


if __name__ == "__main__":
    main()
