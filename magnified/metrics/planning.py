"""Planning metrics on batched arrays (overlap, off-road, ADE/FDE, route progress, kinematics) and their aggregates."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from magnified.metrics.edges import EdgeIndex, signed_distance_to_edges
from magnified.metrics.geometry import box_corners, box_gaps, frame_rows, overlapping_pairs, plan_headings
from magnified.metrics.kinematics import kinematic_infeasibility
from magnified.metrics.masked import Masked
from magnified.types.roadgraph import FeatureKind, Roadgraph
from magnified.types.scene import Scene


METRIC_KEYS = (
    "ade_3s", "ade_5s", "ade_8s", "fde_3s", "fde_5s", "fde_8s",
    "overlap_rate", "overlap_count", "offroad_rate", "route_progress",
    "kinematic_infeasibility_rate", "parse_failure_rate",
)  # docs/design.md's M, the keys of metrics.json's open_loop / closed_loop
HORIZONS_S = (3, 5, 8)  # [s] ADE/FDE horizons
OFFROAD_EPS_M = 1e-9  # [m] a corner must be farther than this outside an edge to be off-road
MIN_LOG_PROGRESS_M = 1.0  # [m] route progress is only defined when the log moves this far
_ONES6 = np.ones(6)  # sums a frame's 6 fields: finite exactly when every field is


# ----------------------------------------------------------------------------- per step


def _finite_frames(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames as rows (6, n) of the finite ones of boxes (N, 4, 2) or (N, 8), and their indices (n,):
    a non-finite box overlaps nothing (normally every box is kept)."""
    with np.errstate(invalid="ignore", over="ignore"):
        f = frame_rows(corners)  # (6, N)
        keep = np.flatnonzero(np.isfinite(_ONES6 @ f))
    return (f if len(keep) == f.shape[1] else f[:, keep]), keep


def overlap_counts(ego_corners: np.ndarray, agent_corners: np.ndarray, agent_valid: np.ndarray) -> np.ndarray:
    """c_t: valid other agents whose box overlaps the ego box, (B, T) int32.

    ego_corners (B, T, 4, 2) [m]; agent_corners (B, A, T, 4, 2) or (A, T, 4, 2) shared by the
    batch; agent_valid (B, A, T) or (A, T) bool. Touching boxes do not count.
    """
    ego = np.asarray(ego_corners, np.float64)
    agents = np.asarray(agent_corners, np.float64)
    valid = np.asarray(agent_valid, bool)
    b, t = ego.shape[:2]
    shared = agents.ndim == 4
    if shared:
        agents, valid = agents[None], valid[None]
    counts = np.zeros((b, t), np.int32)
    flat_valid = np.flatnonzero(valid)  # valid agent boxes only
    if len(flat_valid) == 0 or b == 0:
        return counts
    fe, ke = _finite_frames(ego.reshape(-1, 4, 2))  # (6, B*T) normally
    fa, ka = _finite_frames(np.take(agents.reshape(-1, 8), flat_valid, axis=0))  # (6, V) normally
    # Group = time step (agents shared by the batch) or (plan, time step), both from the flat indices.
    fv = flat_valid[ka]
    group_e = ke % t if shared else ke
    group_a = fv % t if shared else fv // (valid.shape[1] * t) * t + fv % t
    ie, _ = overlapping_pairs(fe, group_e, fa, group_a)
    counts.reshape(-1)[:] = np.bincount(ke[ie], minlength=b * t)
    return counts


def road_edge_index(roadgraph: Roadgraph) -> EdgeIndex | None:
    """The roadgraph's ROAD_EDGE segments as an EdgeIndex, built on first use and cached on the
    (frozen) roadgraph like its segments(); None when it has no road edges."""
    cache = roadgraph.__dict__.setdefault("_edge_index_cache", {})
    if FeatureKind.ROAD_EDGE not in cache:
        segs = roadgraph.segments(FeatureKind.ROAD_EDGE)
        cache[FeatureKind.ROAD_EDGE] = EdgeIndex(segs) if len(segs) else None
    return cache[FeatureKind.ROAD_EDGE]


def offroad(ego_corners: np.ndarray, edge_segments: np.ndarray | EdgeIndex | None) -> Masked:
    """I_t: any ego corner on the off-road side of its nearest road edge, (B, T) bool.

    ego_corners (..., 4, 2) [m]; edge_segments (S, 2, 2) [m], road on each edge's left, or an
    EdgeIndex of them (road_edge_index) to reuse across calls. With no road edges (none, or None)
    the value is False and invalid everywhere.
    """
    outside = edge_outside(ego_corners, edge_segments)
    return Masked(outside.value > OFFROAD_EPS_M, outside.valid)


def edge_outside(ego_corners: np.ndarray, edge_segments: np.ndarray | EdgeIndex | None) -> Masked:
    """How far the ego's outermost corner is on the off-road side of its nearest road edge, (...) float64 [m]:
    negative on the road (minus the clearance to the edge), from corners (..., 4, 2) and road edges as for offroad;
    -inf and invalid everywhere with no road edges."""
    corners = np.asarray(ego_corners, np.float64)
    shape = corners.shape[:-2]
    edges = edge_segments
    if not isinstance(edges, EdgeIndex):
        edges = np.zeros((0, 2, 2)) if edges is None else np.asarray(edges, np.float64).reshape(-1, 2, 2)
        if len(edges) == 0:
            return Masked(np.full(shape, -np.inf), np.zeros(shape, bool))
    return Masked(signed_distance_to_edges(corners, edges).max(-1), np.ones(shape, bool))  # (...) over the corners


# ----------------------------------------------------------------------------- displacement


def ade_fde(plan: np.ndarray, log: np.ndarray, log_valid: np.ndarray, hz: float = 10.0,
            plan_valid: np.ndarray | None = None) -> dict[str, Masked]:
    """ADE/FDE at 3, 5 and 8 s, each (B,) [m] with a mask: {"ade_3s": Masked, ..., "fde_8s": Masked}.

    plan, log (B, T, 2) [m] at `hz`, step 1 = 1/hz after t0. ADE@k is the mean L2 over the
    jointly valid steps up to k s; FDE@k the L2 at k s, valid where both are valid there.
    """
    plan = np.asarray(plan, np.float64)
    log = np.asarray(log, np.float64)
    ok = np.asarray(log_valid, bool)
    if plan_valid is not None:
        ok = ok & np.asarray(plan_valid, bool)
    err = np.linalg.norm(plan - log, axis=-1)  # (B, T)
    b, t = err.shape
    out: dict[str, Masked] = {}
    for k in HORIZONS_S:
        n = int(round(k * hz))
        if n > t:
            out[f"ade_{k}s"] = Masked(np.zeros(b), np.zeros(b, bool))
            out[f"fde_{k}s"] = Masked(np.zeros(b), np.zeros(b, bool))
            continue
        w = ok[:, :n]
        cnt = w.sum(1)
        out[f"ade_{k}s"] = Masked(np.where(w, err[:, :n], 0).sum(1) / np.maximum(cnt, 1), cnt > 0)
        out[f"fde_{k}s"] = Masked(np.where(ok[:, n - 1], err[:, n - 1], 0.0), ok[:, n - 1].copy())
    return out


# ----------------------------------------------------------------------------- route progress


def route_arc_length(points: np.ndarray, route_xy: np.ndarray, route_valid: np.ndarray) -> Masked:
    """Arc length (...) [m] along the route polyline of each point's projection onto it.

    route_xy (R, 2), route_valid (R,): the valid points in order form the polyline, extended
    straight on past both ends (so a point before the start has negative arc length and one
    beyond the end keeps gaining). Valid where the route has at least two valid points.
    """
    pts = np.asarray(points, np.float64)
    r = np.asarray(route_xy, np.float64)[np.asarray(route_valid, bool)]  # (R', 2)
    if len(r):  # drop repeated points (a stopped log) so the end segments have a direction
        keep = np.concatenate([[True], np.linalg.norm(np.diff(r, axis=0), axis=-1) > 1e-6])
        r = r[keep]
    shape = pts.shape[:-1]
    if len(r) < 2:
        return Masked(np.zeros(shape), np.zeros(shape, bool))
    a, d = r[:-1], r[1:] - r[:-1]  # (S, 2)
    seg_len = np.linalg.norm(d, axis=-1)  # (S,)
    start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])  # (S,)
    flat = pts.reshape(-1, 2)
    w = flat[:, None, :] - a[None]  # (P, S, 2)
    lo = np.zeros(len(a)); lo[0] = -np.inf  # the route extends straight on past both ends
    hi = np.ones(len(a)); hi[-1] = np.inf
    u = np.clip((w * d).sum(-1) / np.maximum(seg_len**2, 1e-12), lo, hi)  # (P, S)
    dist2 = ((w - u[..., None] * d) ** 2).sum(-1)  # (P, S)
    best = dist2.argmin(axis=1)  # (P,)
    s = start[best] + u[np.arange(len(flat)), best] * seg_len[best]
    return Masked(s.reshape(shape), np.ones(shape, bool))


def _last_valid(xy: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, T, 2), (B, T) -> the last valid point (B, 2) and whether there is one (B,)."""
    idx = np.where(valid, np.arange(valid.shape[1]), -1).max(axis=1)  # (B,)
    return xy[np.arange(len(xy)), np.maximum(idx, 0)], idx >= 0


def route_progress(plan: np.ndarray, route_xy: np.ndarray, route_valid: np.ndarray, log: np.ndarray,
                   log_valid: np.ndarray, plan_valid: np.ndarray | None = None, origin_xy=(0.0, 0.0)) -> Masked:
    """Route progress (B,): the plan's final arc-length progress along the route over the log's.

    plan, log (B, T, 2) [m]; route_xy (R, 2) shared by the batch; progress is measured from the
    projection of `origin_xy` (the ego at t0). Valid where the log progresses > 1 m.
    """
    plan = np.asarray(plan, np.float64)
    log = np.asarray(log, np.float64)
    pv = np.ones(plan.shape[:2], bool) if plan_valid is None else np.asarray(plan_valid, bool)
    p_end, p_ok = _last_valid(plan, pv)
    l_end, l_ok = _last_valid(log, np.asarray(log_valid, bool))
    s0, r_ok = route_arc_length(np.asarray(origin_xy, np.float64)[None], route_xy, route_valid)
    sp, _ = route_arc_length(p_end, route_xy, route_valid)
    sl, _ = route_arc_length(l_end, route_xy, route_valid)
    log_prog = sl - s0[0]
    ok = p_ok & l_ok & bool(r_ok[0]) & (log_prog > MIN_LOG_PROGRESS_M)
    return Masked(np.where(ok, (sp - s0[0]) / np.where(ok, log_prog, 1.0), 0.0), ok)


# ----------------------------------------------------------------------------- scoring plans


@dataclass(frozen=True)
class PlanCosts:
    """Per-step planning costs of K plans over T steps (10 Hz, step 1 = t0 + 0.1 s).

    overlap        (K, T) int32, c_t: other valid agents overlapped
    offroad        (K, T) bool, I_t: any ego corner off-road
    valid          (K, T) bool, the plan step exists (c_t and I_t are meaningless elsewhere)
    offroad_valid  (K, T) bool, valid and the scene has road edges
    heading        (K, T) float64 [rad], the ego heading used for its box (plan tangent)
    edge_clearance (K, T) float64 [m], how far the ego box stays inside the road edges (negative: off-road by that
                   much; +inf where not offroad_valid)
    agent_clearance (K, T) float64 [m], the ego box's clearance to the nearest other agent's box (box_gaps;
                   negative: overlapping; +inf with none or where not valid)
    """

    overlap: np.ndarray
    offroad: np.ndarray
    valid: np.ndarray
    offroad_valid: np.ndarray
    heading: np.ndarray
    edge_clearance: np.ndarray
    agent_clearance: np.ndarray

    def validate(self) -> None:
        k, t = self.overlap.shape
        for name in ("offroad", "valid", "offroad_valid", "heading", "edge_clearance", "agent_clearance"):
            if getattr(self, name).shape != (k, t):
                raise ValueError(f"PlanCosts.{name} must be {(k, t)}, got {getattr(self, name).shape}")


def score_plans_against(ego_xy: np.ndarray, ego_heading: np.ndarray, ego_size: tuple[float, float],
                        agent_corners: np.ndarray, agent_valid: np.ndarray,
                        edge_segments: np.ndarray | EdgeIndex | None, ego_valid: np.ndarray | None = None) -> PlanCosts:
    """Costs of ego plans xy (K, T, 2) with headings (K, T) and size (length, width) [m] against
    agent boxes (A, T, 4, 2) valid (A, T) and road edges (S, 2, 2) or their EdgeIndex (see offroad),
    all in one frame."""
    ego_xy = np.asarray(ego_xy, np.float64)
    k, t = ego_xy.shape[:2]
    valid = np.ones((k, t), bool) if ego_valid is None else np.asarray(ego_valid, bool)
    corners = box_corners(ego_xy[..., 0], ego_xy[..., 1], ego_heading, ego_size[0], ego_size[1])  # (K, T, 4, 2)
    counts = overlap_counts(corners, agent_corners, agent_valid)  # (K, T)
    outside, off_ok = edge_outside(corners, edge_segments)  # (K, T)
    gaps = box_gaps(corners, agent_corners, agent_valid)  # (K, T)
    return PlanCosts(overlap=np.where(valid, counts, 0).astype(np.int32), offroad=(outside > OFFROAD_EPS_M) & valid,
                     valid=valid, offroad_valid=off_ok & valid, heading=np.asarray(ego_heading, np.float64),
                     edge_clearance=np.where(off_ok & valid, -outside, np.inf),
                     agent_clearance=np.where(valid, gaps, np.inf))


def scene_agents(scene: Scene, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (A, T, 4, 2) and valid (A, T) of every track but the SDC at t0+1..t0+num_steps."""
    t0 = scene.current_time_index
    tr = scene.tracks
    others = np.flatnonzero(np.arange(tr.num_objects) != scene.sdc_index)
    idx = t0 + 1 + np.arange(num_steps)
    inside = idx < tr.num_steps
    ic = np.minimum(idx, tr.num_steps - 1)
    sel = (others[:, None], ic[None, :])
    corners = box_corners(tr.x[sel], tr.y[sel], tr.heading[sel], tr.length[sel], tr.width[sel])  # (A, T, 4, 2)
    return corners, tr.valid[sel] & inside[None, :]


def score_plans(scene: Scene, plans_10hz: np.ndarray, ego_length: float | None = None, ego_width: float | None = None,
                plan_valid: np.ndarray | None = None) -> PlanCosts:
    """Costs of plans (K, T, 2) [m] at 10 Hz written in the scene's frame (normally the SDC's ego frame
    at t0) against the scene's logged other agents and road edges. The ego box defaults to the
    SDC's logged size at t0; its heading follows each plan's tangent from the SDC's t0 heading."""
    plans = np.asarray(plans_10hz, np.float64)
    t0, sdc = scene.current_time_index, scene.sdc_index
    tr = scene.tracks
    length = float(tr.length[sdc, t0]) if ego_length is None else ego_length
    width = float(tr.width[sdc, t0]) if ego_width is None else ego_width
    origin = np.array([tr.x[sdc, t0], tr.y[sdc, t0]])
    held = plans
    if plan_valid is not None:
        # Invalid steps hold the last valid point, so they cannot bend the tangent of a valid one.
        pv = np.asarray(plan_valid, bool)
        last = np.maximum.accumulate(np.where(pv, np.arange(plans.shape[1]), -1), axis=1)  # (K, T)
        held = np.where((last >= 0)[..., None], np.take_along_axis(plans, np.maximum(last, 0)[..., None], 1), origin)
    heading = plan_headings(held, float(tr.heading[sdc, t0]), origin_xy=origin)  # (K, T)
    corners, valid = scene_agents(scene, plans.shape[1])
    return score_plans_against(plans, heading, (length, width), corners, valid, road_edge_index(scene.roadgraph),
                               plan_valid)


def logged_future(scene: Scene, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The SDC's logged xy (T, 2) and valid (T,) at t0+1..t0+num_steps, in the scene's frame."""
    t0, sdc = scene.current_time_index, scene.sdc_index
    idx = t0 + 1 + np.arange(num_steps)
    inside = idx < scene.num_steps
    ic = np.minimum(idx, scene.num_steps - 1)
    return scene.sdc_xy[ic], scene.tracks.valid[sdc, ic] & inside


# ----------------------------------------------------------------------------- per scene and aggregates


def metric_record(displacement: Mapping[str, Masked], costs: PlanCosts, row: int, progress: Masked,
                  infeasible: Masked, parse_failed: bool) -> dict:
    """One scene's metrics as a flat JSON-able dict: each METRIC_KEYS name and `<name>_valid`.

    `displacement` is ade_fde's output, `progress` / `infeasible` route_progress's and
    kinematic_infeasibility's; `row` picks this scene's entry of each batched input.
    """
    rec: dict = {}
    for key, m in displacement.items():
        rec[key], rec[key + "_valid"] = float(m.value[row]), bool(m.valid[row])
    ok = costs.valid[row]
    rec["overlap_rate"], rec["overlap_rate_valid"] = float((costs.overlap[row][ok] > 0).any()), bool(ok.any())
    rec["overlap_count"], rec["overlap_count_valid"] = float(costs.overlap[row][ok].sum()), bool(ok.any())
    off_ok = costs.offroad_valid[row]
    rec["offroad_rate"], rec["offroad_rate_valid"] = float(costs.offroad[row][off_ok].any()), bool(off_ok.any())
    rec["route_progress"], rec["route_progress_valid"] = float(progress.value[row]), bool(progress.valid[row])
    rec["kinematic_infeasibility_rate"] = float(infeasible.value[row])
    rec["kinematic_infeasibility_rate_valid"] = bool(infeasible.valid[row])
    rec["parse_failure_rate"], rec["parse_failure_rate_valid"] = float(bool(parse_failed)), True
    return rec


def scene_metrics(scene: Scene, plan_10hz: np.ndarray, plan_valid: np.ndarray | None = None, parse_failed: bool = False,
                  ego_length: float | None = None, ego_width: float | None = None, hz: float = 10.0,
                  kinematic_window_steps: int = 1) -> dict:
    """Open-loop metric record (see metric_record) of one plan (T, 2) at 10 Hz in the scene's frame.
    For plans written at a lower rate and upsampled, pass kinematic_window_steps = hz / written rate."""
    plan = np.asarray(plan_10hz, np.float64)[None]  # (1, T, 2)
    t = plan.shape[1]
    pv = None if plan_valid is None else np.asarray(plan_valid, bool)[None]
    log, log_ok = logged_future(scene, t)
    costs = score_plans(scene, plan, ego_length, ego_width, pv)
    t0, sdc = scene.current_time_index, scene.sdc_index
    origin = scene.sdc_xy[t0]
    if scene.route is not None:
        progress = route_progress(plan, scene.route.xy, scene.route.valid, log[None], log_ok[None], pv, origin)
    else:
        progress = Masked(np.zeros(1), np.zeros(1, bool))
    tr = scene.tracks
    infeasible = kinematic_infeasibility(plan, 1.0 / hz, initial_speed=float(tr.speed[sdc, t0]),
                                         initial_heading=float(tr.heading[sdc, t0]), origin_xy=origin,
                                         plan_valid=pv, window_steps=kinematic_window_steps)
    return metric_record(ade_fde(plan, log[None], log_ok[None], hz, pv), costs, 0, progress, infeasible, parse_failed)


def aggregate(per_scene: Iterable[Mapping] | Mapping[str, np.ndarray]) -> dict:
    """docs/design.md's M from per-scene records: each METRIC_KEYS name -> mean over scenes where it is
    valid (None where no scene is). Accepts a list of metric_record dicts, or a dict of (n,) arrays
    holding `<name>` and `<name>_valid` columns."""
    if isinstance(per_scene, Mapping):
        cols = per_scene
    else:
        rows = list(per_scene)
        cols = {key: np.array([r[key] for r in rows]) for key in (rows[0].keys() if rows else ())}
    out: dict = {}
    for key in METRIC_KEYS:
        if key not in cols:
            out[key] = None
            continue
        v = np.asarray(cols[key], np.float64)
        ok = np.asarray(cols.get(key + "_valid", np.ones(v.shape, bool)), bool)
        out[key] = float(v[ok].mean()) if ok.any() else None
    return out
