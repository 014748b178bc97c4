"""A valid rollout with plausible contents, for tests and benchmarks."""
from __future__ import annotations

import cv2
import numpy as np

from magnified.io.rollout import RolloutData


def example_rollout(seed: int = 0, *, run: str = "test", actor_id: str = "actor-0", policy_version: int = 0,
                    num_tokens: int = 60, num_waypoints: int = 16, num_agents: int = 4, raster_px: int = 128,
                    prompt_tokens: int = 200, vocab_size: int = 512) -> RolloutData:
    """A valid rollout with plausible contents (a drawn raster, a straight plan), for tests and benchmarks."""
    rng = np.random.default_rng(seed)
    raster = np.zeros((raster_px, raster_px, 3), np.uint8)
    for _ in range(6):  # lane-like lines in R, a trail in G, boxes in B
        p, q = rng.integers(0, raster_px, 2), rng.integers(0, raster_px, 2)
        cv2.line(raster, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), (255, 0, 0), 1)
    c = raster_px // 2
    cv2.line(raster, (c, c), (c, min(raster_px - 1, c + raster_px // 8)), (0, 255, 0), 2)
    agent_boxes = np.column_stack([rng.uniform(-30, 30, (num_agents, 2)), np.full(num_agents, 4.5),
                                   np.full(num_agents, 2.0), rng.uniform(-np.pi, np.pi, num_agents)])
    for x, y, *_ in agent_boxes:
        u, v = int(c - y * 2), int(c - x * 2)
        cv2.rectangle(raster, (u - 2, v - 4), (u + 2, v + 4), (0, 0, 255), -1)
    speed = rng.uniform(2.0, 15.0)  # [m/s]
    t = np.arange(1, num_waypoints + 1) / 2.0  # 2 Hz [s]
    waypoints = np.column_stack([speed * t, rng.normal(0, 0.2, num_waypoints)])
    overlap = rng.integers(0, 2, num_waypoints) * (rng.random(num_waypoints) < 0.1)
    offroad = rng.random(num_waypoints) < 0.05
    rewards = np.zeros(num_tokens, np.float32)
    ends = np.linspace(3, num_tokens - 1, num_waypoints).astype(int)
    rewards[ends] = -(0.5 * overlap + 0.5 * offroad)
    return RolloutData(
        run=run, actor_id=actor_id, policy_version=policy_version, scene_id=f"scene-{seed}", time_index=10,
        seed=seed, raster=raster, prompt_ids=rng.integers(0, vocab_size, prompt_tokens),
        output_ids=rng.integers(0, vocab_size, num_tokens), sample_logprobs=-rng.exponential(0.5, num_tokens),
        token_rewards=rewards, waypoints=waypoints, overlap_counts=overlap, offroad=offroad, parse_ok=True,
        ego_box=[0.0, 0.0, 4.8, 2.0, 0.0], agent_boxes=agent_boxes,
        reward_terms={"overlap": float(-0.5 * overlap.sum()), "offroad": float(-0.5 * offroad.sum())},
        group_id=f"{actor_id}:{seed // 4}", waypoint_token_ends=ends if np.all(np.diff(ends) > 0) else np.zeros(0))
