"""Where this process stands in a torchrun job, read from torchrun's environment (no torch: the entry point
checks its run directory before the heavy imports)."""
from __future__ import annotations

import os
from pathlib import Path

from magnified.config import Config, ConfigError
from magnified.io.run_dir import latest_checkpoint


def world_size() -> int:
    """Ranks in this job: torchrun's WORLD_SIZE, 1 for a plain process."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def check_world_size(cfg: Config, stage: str) -> None:
    """Each rank takes an equal share of every batch: the stage's batch size must divide by the ranks."""
    world = world_size()
    key, batch = ("sft.batch_size", cfg.sft.batch_size) if stage == "sft" else ("rl.batch_size", cfg.rl.batch_size)
    if world < 1 or batch % world:
        raise ConfigError(f"{key} = {batch} does not split evenly over {world} ranks (torchrun --nproc-per-node)")
    if world > 1 and stage == "rlft" and cfg.rl.value_warmup_steps > 0:  # DDP wants every parameter in each backward
        raise ConfigError("rl.value_warmup_steps > 0 is not supported under torchrun yet: set it to 0")


def restart_count() -> int:
    """How often torchrun has restarted this job's ranks (--max-restarts); 0 for a plain process."""
    return int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0"))


def is_rank_zero() -> bool:
    """True in a plain process and in torchrun's rank 0: the one process that owns the run directory."""
    return int(os.environ.get("RANK", "0")) == 0


def resuming(resume: bool, out: str | Path) -> bool:
    """--resume, or a torchrun restart (--max-restarts) of a job that has written a checkpoint."""
    return resume or (restart_count() > 0 and latest_checkpoint(out) is not None)
