"""The RLFT learner process: intake rollouts over Zenoh, train, publish weights, checkpoint, archive."""
from __future__ import annotations

import contextlib
import json
import logging
import signal
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np
import torch

from magnified.rl.batch import rollouts_to_batch, shuffle_rewards
from magnified.rl.diagnostics import VersionCosts
from magnified.rl.update import RLFTLearner, frozen_copy, reset_value_head
from magnified.io.archive import ArchiveWriter
from magnified.io.checkpoint import (checkpoint_dir, latest_checkpoint, load_optimizer_state, load_train_weights, read_state,
                                     save_checkpoint)
from magnified.policy.base import configure_threads, pick_device
from magnified.policy.loading import load_checkpoint
from magnified.config import Config, rlft_config, to_dict
from magnified.io.rollout import RolloutData
from magnified.io.weights import pack_weights
from magnified.io.rollout import RolloutLimits
from magnified.transport.endpoints import LearnerEndpoint
from magnified.transport.session import open_session
from learner.averaging import WeightAverage
from learner.serial import SerialEndpoint
from learner.distributed import SINGLE, DataParallel, resuming
from sim.scenes.womd import SceneDataset

log = logging.getLogger("learner")
PROGRESS_FILE = "progress.jsonl"  # RUN/progress.jsonl: one JSON line per training step
STOP_GRACE_S = 10.0  # after the stop flag, wait at most this long for live actors to leave [s]


class NoCheckpoint(SystemExit):
    pass


def find_init(init: str | None, sft_dir: str = "runs/sft") -> Path:
    if init:
        return Path(init)
    found = latest_checkpoint(sft_dir)
    if found is None:
        raise NoCheckpoint(f"no SFT checkpoint under {sft_dir}/checkpoints. Make one first:\n"
                           f"  python -m sim.make_scenes\n  python -m learner --stage sft --out {sft_dir}\n"
                           f"or pass --init CKPT.")
    return found


def resume_version(checkpointed: int, progress_path: Path) -> int:
    """The version a resumed run serves its checkpoint's weights as. A crashed run may have published versions
    past its last checkpoint (each is in progress.jsonl before it goes out); reusing one of those numbers for
    other weights would let an actor that holds them keep them as current, so go on above them."""
    published = checkpointed
    if progress_path.is_file():
        for line in progress_path.read_text().splitlines():
            try:
                published = max(published, int(json.loads(line)["policy_version"]))
            except (ValueError, KeyError, TypeError):
                continue  # not a progress line
    return checkpointed if published == checkpointed else published + 1


class StalenessFilter:
    """Drops rollouts more than `max_lag` versions behind the learner, counting them and their lags."""

    def __init__(self, max_lag: int):
        self.max_lag = max_lag
        self.dropped = 0
        self.lags: deque[int] = deque(maxlen=4096)

    def keep(self, rollouts: list[RolloutData], version: int) -> list[RolloutData]:
        kept = []
        for r in rollouts:
            lag = version - r.policy_version
            if lag > self.max_lag or lag < 0:
                self.dropped += 1
            else:
                self.lags.append(lag)
                kept.append(r)
        return kept


class RLFTWorker:
    """Event loop around RLFTLearner: intake, staleness, update, weight sync, logs, checkpoints."""

    def __init__(self, cfg: Config, init: Path, out: Path, resume: bool, max_steps: int | None,
                 dp: DataParallel = SINGLE):
        self.out = out
        self.run = cfg.transport.run or out.name
        resume_from = latest_checkpoint(out) if resume else None
        loaded = load_checkpoint(resume_from or init)
        policy, self.tokenizer, ckpt_cfg = loaded.policy, loaded.tokenizer, loaded.cfg
        self.cfg = rlft_config(ckpt_cfg, cfg)
        self.init = init
        if resume_from is not None:
            state = read_state(resume_from)
            self.init = Path(state.get("init", str(init)))
            step = int(state["step"])
            self.version = resume_version(int(state["policy_version"]), out / PROGRESS_FILE)
            log.info("resuming from %s: step %d, policy version %d", resume_from, step, self.version)
        else:
            reset_value_head(policy)
            step, self.version = 0, 0
        # rl.ema_decay: model.safetensors holds the weight average, train_weights.safetensors the raw weights
        self.average = WeightAverage(policy, self.cfg.rl.ema_decay) if self.cfg.rl.ema_decay > 0 else None
        if resume_from is not None and self.average is not None and not load_train_weights(resume_from, policy):
            log.warning("%s has no raw weights: training goes on from its weight average", resume_from)
        reference = load_checkpoint(self.init, device=policy.device).policy
        self.learner = RLFTLearner(policy, frozen_copy(reference), self.cfg, step=step, tokenizer=self.tokenizer)
        if resume_from is not None and (Path(resume_from) / "optimizer.safetensors").exists():
            load_optimizer_state(resume_from, self.learner.optimizer)
        self.dp = dp  # under torchrun, rank 0's batches are split over every rank's DDP replica
        dp.wrap_learner(self.learner)
        self.max_steps = max_steps or self.cfg.rl.steps + self.cfg.rl.value_warmup_steps  # warm-up steps come first
        self.staleness = StalenessFilter(self.cfg.rl.max_policy_lag)
        self.version_costs = VersionCosts(self.cfg.rl.max_policy_lag)
        self.stop_requested = False
        self.rollouts_seen = 0
        self.actors_seen: Counter[str] = Counter()
        self.progress_path = out / PROGRESS_FILE
        self.shuffle_rng = np.random.default_rng([self.cfg.rl.seed, 0x5EED])  # the shuffled-reward control's permutations

    @property
    def step(self) -> int:
        return self.learner.step_count

    @property
    def sampling_policy(self) -> torch.nn.Module:
        """What the actors sample: the raw weights the optimizer steps, or their average (rl.sample_average)."""
        return self.average.model if self.average is not None and self.cfg.rl.sample_average else self.learner.policy

    def weights(self) -> bytes:
        return pack_weights(self.sampling_policy, self.tokenizer, self.cfg, self.version)

    def save(self) -> Path:
        path = checkpoint_dir(self.out, self.step)
        state = {"step": self.step, "policy_version": self.version, "init": str(self.init), "stage": "rlft",
                 "rollouts_seen": self.rollouts_seen}
        raw = self.learner.policy
        save_checkpoint(path, raw if self.average is None else self.average.model, self.tokenizer, self.cfg, state,
                        optimizer=self.learner.optimizer, train_weights=None if self.average is None else raw)
        log.info("checkpoint %s", path)
        return path

    def gather(self, endpoint, timeout_s: float = 1.0) -> list[RolloutData]:
        """Block until a batch of fresh rollouts is in (or a stop is requested)."""
        need, got = self.cfg.rl.batch_size, []
        while len(got) < need and not self.stop_requested:
            fresh = endpoint.take(need - len(got), timeout_s=timeout_s)
            got += self.staleness.keep(fresh, self.version)
        return got

    def train(self, endpoint, archive, writer) -> None:
        from tqdm import tqdm

        endpoint.publish_weights(self.weights(), self.version)
        self.wait_for_actors(endpoint)
        bar = tqdm(total=self.max_steps, initial=self.step, desc="rlft", unit="step", dynamic_ncols=True)
        started, last = time.monotonic(), time.monotonic()
        while self.step < self.max_steps and not self.stop_requested:
            rollouts = self.gather(endpoint)
            if self.stop_requested:
                break
            archive.write(rollouts)
            archive.flush()  # a crash loses at most the rollouts of this step
            self.rollouts_seen += len(rollouts)
            self.actors_seen.update(r.actor_id for r in rollouts)
            lags = [self.version - r.policy_version for r in rollouts]
            trained = shuffle_rewards(rollouts, self.shuffle_rng) if self.cfg.reward.shuffle else rollouts
            stats = self.dp.update(self.learner, rollouts_to_batch(trained, self.tokenizer.pad_id))
            if self.average is not None:
                self.average.update(self.learner.policy, self.step)
            synced = self.step % self.cfg.rl.sync_every == 0
            if synced:
                self.version += 1
            self.write_progress(endpoint)  # before the weights go out: every version served is on record
            if synced:
                endpoint.publish_weights(self.weights(), self.version)
            now = time.monotonic()
            self.log_step(writer, stats, rollouts, lags, endpoint, len(rollouts) / max(now - last, 1e-9))
            last = now
            if self.step % self.cfg.rl.ckpt_every == 0:
                self.save()
            endpoint.publish_status(self.status(endpoint, stop=False))
            bar.update(1)
            bar.set_postfix(loss=f"{stats['total']:.3f}", kl=f"{stats['kl_per_token']:.4f}", v=self.version,
                            actors=len(self.actors_seen))
        bar.close()
        self.log_versions(writer, self.version_costs.close_all())
        if self.step % self.cfg.rl.ckpt_every:  # the last step's checkpoint is not written yet
            self.save()
        log.info("trained %d steps in %.0f s on %d rollouts from %d actors", self.step, time.monotonic() - started,
                 self.rollouts_seen, len(self.actors_seen))
        self.dp.finish()  # the other ranks stop too

    def wait_for_actors(self, endpoint) -> None:
        """Hold the first step until rl.min_actors actors are live (their rollouts queue up meanwhile)."""
        need, last_log = self.cfg.rl.min_actors, 0.0
        while len(endpoint.live_actors()) < need and not self.stop_requested:
            if time.monotonic() - last_log > 10:
                log.info("waiting for %d live actors (have %d)", need, len(endpoint.live_actors()))
                last_log = time.monotonic()
            endpoint.publish_status(self.status(endpoint, stop=False))
            time.sleep(0.2)

    def status(self, endpoint, stop: bool) -> dict:
        return {"run": self.run, "step": self.step, "policy_version": self.version, "stop": stop,
                "queue_depth": endpoint.queue_depth(), "max_steps": self.max_steps}

    def progress(self, endpoint) -> dict:
        """Where training stands and what the intake let in or kept out so far (one RUN/progress.jsonl line)."""
        intake = endpoint.stats()
        return {"unix_s": time.time(), "step": self.step, "policy_version": self.version,
                "rollouts_trained": self.rollouts_seen, "rollouts_accepted": intake.accepted,
                "live_actors": len(endpoint.live_actors()), "queue_depth": endpoint.queue_depth(),
                "dropped": {"stale": self.staleness.dropped, "queue_full": intake.dropped_full},
                "rejected": dict(endpoint.rejected())}

    def write_progress(self, endpoint) -> None:
        """Append this step's progress line; a resumed run appends to the same file."""
        with open(self.progress_path, "a") as f:
            f.write(json.dumps(self.progress(endpoint)) + "\n")

    def log_step(self, writer, stats: dict, rollouts: list[RolloutData], lags: list[int], endpoint,
                 rate: float) -> None:
        s = self.step
        for k, v in stats.items():
            tag = f"time/{k}" if k.startswith("time_") else f"diag/{k[5:]}" if k.startswith("diag_") else f"loss/{k}"
            writer.add_scalar(tag, v, s)
        sampled = [r for r in rollouts if r.decoding == ""]
        median = [r for r in rollouts if r.decoding == "median"]  # actor.median_plans: what evaluation scores
        self.log_versions(writer, self.version_costs.add(sampled, self.version))
        terms: Counter[str] = Counter()
        for r in sampled:
            terms.update(r.reward_terms)
        for k, v in terms.items():
            writer.add_scalar(f"reward/{k}", v / len(sampled), s)
        for prefix, rows in (("plans", sampled), ("median_plans", median)):
            if rows:
                writer.add_scalar(f"{prefix}/overlap_rate", float(np.mean([(r.overlap_counts > 0).any() for r in rows])), s)
                writer.add_scalar(f"{prefix}/offroad_rate", float(np.mean([r.offroad.any() for r in rows])), s)
                writer.add_scalar(f"{prefix}/parse_ok_rate", float(np.mean([r.parse_ok for r in rows])), s)
                writer.add_scalar(f"{prefix}/return", float(np.mean([r.token_rewards.sum() for r in rows])), s)
        writer.add_histogram("intake/policy_lag", np.asarray(lags), s)
        writer.add_scalar("intake/policy_lag_mean", float(np.mean(lags)) if lags else 0.0, s)
        writer.add_scalar("intake/rollouts_per_s", rate, s)
        writer.add_scalar("intake/dropped_stale", self.staleness.dropped, s)
        writer.add_scalar("intake/live_actors", len(endpoint.live_actors()), s)
        for reason, n in endpoint.rejected().items():
            writer.add_scalar(f"intake/rejected_{reason}", n, s)
        writer.add_scalar("policy_version", self.version, s)

    @staticmethod
    def log_versions(writer, closed: list[tuple[int, dict]]) -> None:
        """The sampled cost of each closed policy version, at step = version."""
        for version, costs in closed:
            for k, v in costs.items():
                writer.add_scalar(f"by_version/{k}", v, version)


def learner_threads(threads: int, serial: bool) -> int:
    """Set the learner's CPU threads: rl.threads (0: OMP_NUM_THREADS, else every core); the serial learner samples
    too, so it takes every core (or OMP_NUM_THREADS). Returns the count."""
    return configure_threads(0, 0 if serial else threads)


def main(args, cli_cfg: Config) -> int:
    """`python -m learner --stage rlft`: serve the actors and train."""
    from torch.utils.tensorboard import SummaryWriter


    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", datefmt="%H:%M:%S")
    out = Path(args.out or "runs/rlft")
    if pick_device().type == "cpu":
        learner_threads(cli_cfg.rl.threads, serial=getattr(args, "serial", False))
    torch.manual_seed(cli_cfg.rl.seed)  # the fresh value head's initialisation
    dp = DataParallel.start()
    worker = RLFTWorker(cli_cfg, find_init(getattr(args, "init", None)), out, resuming(bool(args.resume), out),
                        args.max_steps, dp=dp)
    torch.manual_seed(worker.cfg.rl.seed + worker.step)
    if not dp.is_main:  # rank 0 alone serves the actors; Ctrl-C reaches it, and it stops the others
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        return dp.follow(worker.learner)

    def _stop(signum, frame):
        log.info("signal %d: checkpointing and stopping", signum)
        worker.stop_requested = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(worker.cfg), indent=1))
    limits = RolloutLimits.from_config(worker.cfg, worker.tokenizer.vocab_size)
    with contextlib.ExitStack() as stack:
        if getattr(args, "serial", False):

            log.info("run %r: serial learner (actor in this process), init %s", worker.run, worker.init)
            endpoint = stack.enter_context(SerialEndpoint(worker, SceneDataset(args.scenes or worker.cfg.data.train_glob)))
        else:
            session = stack.enter_context(open_session(worker.cfg.transport, "learner"))
            endpoint = stack.enter_context(
                LearnerEndpoint(session, worker.run, limits=limits, queue_size=worker.cfg.rl.queue_size))
        archive = stack.enter_context(ArchiveWriter(out, to_dict(worker.cfg)))
        writer = stack.enter_context(SummaryWriter(str(out / "tb")))
        if not getattr(args, "serial", False):  # logged once every file of the run is open: tests wait for it
            log.info("run %r: learner listening on %s, init %s", worker.run, ", ".join(cli_cfg.transport.listen),
                     worker.init)
        try:
            worker.train(endpoint, archive, writer)
        finally:
            endpoint.publish_status(worker.status(endpoint, stop=True))
            if not getattr(args, "serial", False):  # let actors see the stop flag and leave before the session closes
                time.sleep(1.0)
                deadline = time.monotonic() + STOP_GRACE_S
                while endpoint.live_actors() and time.monotonic() < deadline:
                    time.sleep(0.1)
        log.info("rejected messages: %s; stale rollouts dropped: %d", dict(endpoint.rejected()),
                 worker.staleness.dropped)
    return 0
