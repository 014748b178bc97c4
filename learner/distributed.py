"""Data parallelism under torchrun: the process group, DDP, SFT's shard of each batch, RLFT's batch split by rows.

`torchrun --nproc-per-node N -m learner ...` starts N ranks; a plain `python -m learner` is one rank and
nothing here does anything. Rank 0 alone talks Zenoh and writes checkpoints, TensorBoard, progress and
archives. Each update's global batch is split into equal row shares, gradients are averaged by DDP, and
the losses are scaled so that the averaged gradient is the one a single process gets on the whole batch
(checked by tests/learner/test_distributed.py). Batches travel as tensors (broadcast and scatter), never
pickled. A rank that dies takes the job down: torchrun stops the others, and a restart resumes from the
newest checkpoint (docs/multi-machine.md).
"""
from __future__ import annotations

import dataclasses
import datetime
import os
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn

from magnified.rl.batch import RLBatch
from learner.ranks import check_world_size, is_rank_zero, restart_count, resuming, world_size  # noqa: F401

# Followers wait in a collective while rank 0 waits for actors, evaluates or checkpoints; a dead rank is
# noticed by torchrun when its process exits, not by this timeout.
COLLECTIVE_TIMEOUT = datetime.timedelta(hours=1)
DTYPES = (torch.uint8, torch.int64, torch.bool, torch.float32)  # what an RLBatch holds (bool travels as uint8)
MAX_DIMS = 4  # RLBatch.images is (B, H, W, 3)


class NullWriter:
    """TensorBoard's SummaryWriter on ranks that write nothing."""

    def add_scalar(self, *args, **kwargs) -> None:
        pass

    def add_histogram(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


class TeacherForced(nn.Module):
    """SFT's forward as one module DDP can wrap: the policy's unconstrained teacher-forced logits (B, L, V)."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, images, prompt_ids, prompt_mask, target_ids) -> torch.Tensor:
        return self.policy(images, prompt_ids, prompt_mask, target_ids, constrained=False).logits  # (B, L, V)


@dataclasses.dataclass(frozen=True)
class DataParallel:
    """This process's place in the job: rank `rank` of `world`; `device` carries the collectives (CPU for
    gloo, this rank's GPU for NCCL). world = 1 is a plain process: every method is then the identity."""

    rank: int = 0
    world: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def start(cls) -> DataParallel:
        """Join torchrun's process group (NCCL on CUDA, gloo on CPU); one rank without torchrun."""
        world = world_size()
        if world == 1:
            return cls()
        if torch.cuda.is_available():
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)  # "cuda" (pick_device) is now this rank's GPU
            device, backend = torch.device("cuda", local), "nccl"
        else:
            device, backend = torch.device("cpu"), "gloo"
        if not dist.is_initialized():
            # A restarted attempt (torchrun --max-restarts) can meet the dead attempt's addresses in the store
            # (gloo then fails with "connection refused"): each attempt keeps its keys apart.
            store, rank, world = next(dist.rendezvous("env://", timeout=COLLECTIVE_TIMEOUT))
            store = dist.PrefixStore(f"magnified/attempt_{restart_count()}", store)
            dist.init_process_group(backend, store=store, rank=rank, world_size=world, timeout=COLLECTIVE_TIMEOUT)
        return cls(rank=dist.get_rank(), world=dist.get_world_size(), device=device)

    def close(self) -> None:
        """Leave the process group, once every rank is done with it (a torn-down peer can abort gloo)."""
        if self.world > 1 and dist.is_initialized():
            dist.barrier()
            dist.destroy_process_group()

    def summary_writer(self, log_dir: str | Path, **kwargs):
        """TensorBoard's SummaryWriter on rank 0; one that writes nothing on the others."""
        if not self.is_main:
            return NullWriter()
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(str(log_dir), **kwargs)

    # ------------------------------------------------------------------ gradients and scalars

    def wrap(self, module: nn.Module, find_unused: bool = True) -> nn.Module:
        """DDP around `module` (averaged gradients, rank 0's weights at the start); the module itself on one rank.
        find_unused: parameters the forward may not reach (SFT never reaches the value head)."""
        if self.world == 1:
            return module
        ids = [self.device.index] if self.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(module, device_ids=ids, find_unused_parameters=find_unused)

    def token_share(self, mask: torch.Tensor) -> torch.Tensor | float:
        """world * this rank's valid tokens / all ranks' valid tokens: a per-rank token mean times this, averaged
        over the ranks (as DDP averages gradients), is the mean over the whole batch's tokens."""
        if self.world == 1:
            return 1.0
        mine = mask.sum().to(torch.float64)
        total = mine.clone()
        dist.all_reduce(total)
        return (self.world * mine / total.clamp(min=1)).to(torch.float32)

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """The mean of a tensor over the ranks."""
        if self.world == 1:
            return x
        x = x.detach().clone()
        dist.all_reduce(x)
        return x / self.world

    def mean_scalars(self, stats: dict[str, float]) -> dict[str, float]:
        """Every value of a stats dict averaged over the ranks (the same keys on each)."""
        if self.world == 1:
            return stats
        keys = sorted(stats)
        values = self.mean(torch.tensor([float(stats[k]) for k in keys], dtype=torch.float64, device=self.device))
        return dict(zip(keys, values.tolist()))

    # ------------------------------------------------------------------ RLFT: rows of rank 0's batch

    def whole(self, x: torch.Tensor | None) -> torch.Tensor | None:
        """(b, ...) this rank's rows -> (world * b, ...) every rank's, in rank order."""
        if self.world == 1 or x is None:
            return x
        sent = x.detach().to(torch.uint8 if x.dtype == torch.bool else x.dtype).contiguous()
        parts = [torch.empty_like(sent) for _ in range(self.world)]
        dist.all_gather(parts, sent)
        return torch.cat(parts).to(x.dtype)

    def mine(self, x: torch.Tensor) -> torch.Tensor:
        """(B, ...) the whole batch -> (B / world, ...) this rank's rows."""
        if self.world == 1:
            return x
        share = x.shape[0] // self.world
        return x[self.rank * share:(self.rank + 1) * share]

    def scatter_batch(self, batch: RLBatch | None) -> RLBatch | None:
        """Rank 0 passes the whole batch (None: stop); every rank gets back its rows, or None when rank 0 stopped.

        A header tensor (dtype code, ndim, shape per field; all zero to stop) is broadcast, then each field is
        scattered in equal row shares."""
        if self.world == 1:
            return batch
        names = [f.name for f in dataclasses.fields(RLBatch)]
        header = torch.zeros(len(names), 2 + MAX_DIMS, dtype=torch.int64)
        if self.is_main and batch is not None:
            for i, name in enumerate(names):
                x = getattr(batch, name)
                header[i, :2 + x.dim()] = torch.tensor([DTYPES.index(x.dtype), x.dim(), *x.shape])
        header = header.to(self.device)
        dist.broadcast(header, src=0)
        header = header.cpu()
        if int(header[0, 1]) == 0:
            return None
        fields = {}
        for i, name in enumerate(names):
            dtype, ndim = DTYPES[int(header[i, 0])], int(header[i, 1])
            shape = [int(d) for d in header[i, 2:2 + ndim]]
            wire = torch.uint8 if dtype == torch.bool else dtype
            local = torch.empty([shape[0] // self.world, *shape[1:]], dtype=wire, device=self.device)
            parts = None
            if self.is_main:
                parts = list(getattr(batch, name).to(self.device, wire).contiguous().chunk(self.world))
            dist.scatter(local, parts, src=0)
            fields[name] = local.to(dtype)
        return RLBatch(**fields)

    def update(self, learner, batch: RLBatch | None) -> dict[str, float] | None:
        """One RLFTLearner step on this rank's rows of rank 0's `batch` (others pass None); the stats are the
        ranks' means. None (on every rank) once rank 0 passed None to stop."""
        local = self.scatter_batch(batch)
        if local is None:
            return None
        return self.mean_scalars(learner.step(local, rows=self if self.world > 1 else None))

    def wrap_learner(self, learner) -> None:
        """Make an RLFTLearner's training forward run through DDP."""
        learner.train_forward = self.wrap(learner.train_forward, find_unused=False)  # RLForward reaches every one

    def follow(self, learner) -> int:
        """Ranks > 0 of an RLFT job: train on their rows of each of rank 0's batches until it stops."""
        while self.update(learner, None) is not None:
            pass
        self.close()
        return 0

    def finish(self) -> None:
        """Rank 0 of an RLFT job: tell the other ranks to stop, then leave the process group."""
        if self.world > 1:
            self.scatter_batch(None)
        self.close()


SINGLE = DataParallel()  # a plain process
