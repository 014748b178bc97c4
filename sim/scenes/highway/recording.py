"""highway-env episodes recorded as WOMD-format scenes: highway-env's own IDM/MOBIL ego is the logged SDC."""
from __future__ import annotations

import dataclasses
from typing import Iterator

import highway_env  # noqa: F401  (registers the envs)
import numpy as np

from magnified.types.route import build_route
from magnified.types.scene import Scene
from sim.scenes.highway.adapter import (CURRENT_INDEX, NUM_STEPS, STEP_S, TrackIds, advance, env_spec, make_env,
                                       reset_env, snapshot, tracks_from_snapshots)
from sim.scenes.highway.roads import network_roadgraph


# ----------------------------------------------------------------------------- recording


def record_episode(env, env_id: str, episode_seed: int, num_steps: int = NUM_STEPS, map_margin_m: float = 100.0,
                   agent_radius_m: float = 100.0, scenario_id: str | None = None) -> Scene | None:
    """One episode driven by highway-env's IDM/MOBIL ego as a WOMD-format Scene, or None when the ego
    crashed or left the road (highway-env's own flags), which stops the episode at once."""
    ego = reset_env(env, episode_seed)
    ids = TrackIds()
    snaps = [snapshot(env, ego, ids)]
    for _ in range(num_steps - 1):
        if snaps[-1].crashed or not snaps[-1].on_road:
            return None
        advance(env)
        snaps.append(snapshot(env, ego, ids))
    if snaps[-1].crashed or not snaps[-1].on_road:
        return None
    tracks = tracks_from_snapshots(snaps, num_steps, 0, agent_radius_m)
    ego_xy = tracks.xy[0]
    lo, hi = ego_xy.min(axis=0) - map_margin_m, ego_xy.max(axis=0) + map_margin_m
    roadgraph = network_roadgraph(env.unwrapped.road.network, env_spec(env_id).lane_type, (*lo, *hi))
    scene = Scene(scenario_id=scenario_id or f"{env_id}-episode{episode_seed}",
                  timestamps_s=np.arange(num_steps) * STEP_S, current_time_index=CURRENT_INDEX, sdc_index=0,
                  tracks=tracks, roadgraph=roadgraph)
    scene = dataclasses.replace(scene, route=build_route(scene))
    scene.validate()
    return scene


def record_scenes(env_id: str, num_scenes: int, seed: int, config_overrides: dict | None = None, *,
                  num_steps: int = NUM_STEPS, max_attempts: int | None = None,
                  map_margin_m: float = 100.0, agent_radius_m: float = 100.0) -> Iterator[Scene]:
    """num_scenes clean 91-step scenes (10 Hz, current index 10) of env_id, deterministic per seed.

    Episode k of the attempt sequence uses env seed seed * 1_000_003 + k; episodes where the ego
    crashes or leaves the road are skipped. Raises RuntimeError after max_attempts (default
    10 * num_scenes + 10) tries without enough clean episodes.
    """
    if num_steps <= CURRENT_INDEX:
        raise ValueError(f"record_scenes: num_steps must exceed {CURRENT_INDEX}, got {num_steps}")
    env = make_env(env_id, config_overrides)
    limit = max_attempts if max_attempts is not None else 10 * num_scenes + 10
    made = attempt = 0
    try:
        while made < num_scenes:
            if attempt >= limit:
                raise RuntimeError(f"record_scenes({env_id!r}, seed={seed}): only {made} of {num_scenes} episodes "
                                   f"kept the ego crash-free and on the road in {attempt} attempts")
            episode_seed = seed * 1_000_003 + attempt
            attempt += 1
            scene = record_episode(env, env_id, episode_seed, num_steps, map_margin_m, agent_radius_m,
                                   scenario_id=f"{env_id}-seed{seed}-{made:05d}")
            if scene is not None:
                made += 1
                yield scene
    finally:
        env.close()
