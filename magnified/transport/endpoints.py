"""Zenoh transport: the learner and actor endpoints (rollouts in, weights out, status, liveliness)."""
from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import zenoh

from magnified.io.rollout import RolloutData, RolloutLimits, decode_from_key, encode_rollouts, messages
from magnified.io.weights_integrity import WeightsRefused, safetensors_header, verify_weights, weights_info
from magnified.transport.session import (LearnerNotFound, actor_key,
                                     check_name, learner_key, rollouts_key, weights_key, weights_version_key)

log = logging.getLogger(__name__)

_MAX_STATUS_BYTES = 64 * 1024
_ANNOUNCE_EVERY_S = 1.0  # the latest version announcement and status are repeated this often [s]

# Data goes BLOCK + RELIABLE (DROP silently loses messages over ~20 MB). Control is small, repeated and
# latest-wins, so it goes DROP: a stalled actor can then never hold up the learner's status thread.
_DATA_QOS = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE,
                 priority=zenoh.Priority.DATA)
_STATUS_QOS = dict(congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE,
                   priority=zenoh.Priority.INTERACTIVE_HIGH)
_ANNOUNCE_QOS = dict(congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE,
                     priority=zenoh.Priority.INTERACTIVE_LOW)


def _status_json(status: dict) -> bytes:
    return json.dumps(status, default=lambda o: o.item() if hasattr(o, "item") else str(o)).encode()


def _parse_status(payload: bytes, run: str) -> dict | None:
    if len(payload) > _MAX_STATUS_BYTES:
        return None
    try:
        status = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    return status if isinstance(status, dict) and status.get("run") == run else None


# ----------------------------------------------------------------------------- learner


@dataclass(frozen=True)
class IntakeStats:
    """The learner's rollout intake since start. rejected: {reason: count}; per_actor: accepted per actor."""

    messages: int  # payloads received on rollouts/**
    bytes: int
    accepted: int  # rollouts that passed validation and entered the queue
    rejected: dict
    dropped_full: int  # accepted rollouts pushed out (oldest first) by a full queue
    queue_depth: int
    per_actor: dict


class LearnerEndpoint:
    """The learner's side: rollout intake into a bounded queue, the weights queryable, status and liveliness.

    Bad messages are counted, never raised. Weights and status are published from a background thread, so
    neither a stalled actor nor hashing a large blob ever blocks a training step.
    """

    def __init__(self, session: zenoh.Session, run: str, limits: RolloutLimits, queue_size: int = 256):
        self.session, self.run, self.limits = session, check_name(run, "run"), limits
        self.queue_size = int(queue_size)
        self._lock = threading.Condition()
        self._queue: deque[RolloutData] = deque()
        self._counts = Counter()
        self._rejected, self._per_actor = Counter(), Counter()
        self._actors: set[str] = set()
        self._served: tuple[int, bytes, bytes] | None = None  # (version, safetensors bytes, WeightsInfo bytes)
        self._pending_weights: tuple[bytes, int] | None = None
        self._pending_status: dict | None = None
        self._last_status: dict | None = None
        self._wake, self._stop = threading.Event(), threading.Event()
        self._replies = ThreadPoolExecutor(max_workers=2, thread_name_prefix="weights-reply")
        self._prefix = f"magnified/{self.run}/rollouts/"
        self._token = session.liveliness().declare_token(learner_key(self.run))
        self._sub = session.declare_subscriber(f"{self._prefix}**", self._on_rollouts)
        self._queryable = session.declare_queryable(weights_key(self.run), self._on_query, complete=True)
        self._status_pub = session.declare_publisher(learner_key(self.run), **_STATUS_QOS)
        self._version_pub = session.declare_publisher(weights_version_key(self.run), **_ANNOUNCE_QOS)
        self._actor_sub = session.liveliness().declare_subscriber(f"magnified/{self.run}/actors/*",
                                                                   self._on_actor, history=True)
        self._thread = threading.Thread(target=self._publish_loop, name="learner-publish", daemon=True)
        self._thread.start()

    # -- intake

    def _on_rollouts(self, sample: zenoh.Sample) -> None:
        try:
            actor = str(sample.key_expr)[len(self._prefix):]
            size = len(sample.payload)
            if size > self.limits.max_payload_bytes:
                kept, rejected = [], Counter(oversized=1)
            else:
                kept, rejected = decode_from_key(sample.payload.to_bytes(), self.limits, self.run, actor)
            with self._lock:
                self._counts.update(messages=1, bytes=size, accepted=len(kept))
                self._rejected.update({k: v for k, v in rejected.items() if v})
                for r in kept:
                    if len(self._queue) >= self.queue_size:
                        self._queue.popleft()
                        self._counts["dropped_full"] += 1
                    self._queue.append(r)
                    self._per_actor[r.actor_id] += 1
                self._lock.notify_all()
        except Exception:  # nothing a peer sends may raise into zenoh's thread
            log.exception("rollout intake failed on %s", getattr(sample, "key_expr", "?"))
            with self._lock:
                self._rejected["decode"] += 1

    def take(self, max_items: int, timeout_s: float = 0.0, min_items: int = 1) -> list[RolloutData]:
        """Up to max_items rollouts, oldest first, waiting up to timeout_s for at least min_items."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while len(self._queue) < min_items:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._lock.wait(remaining)
            n = min(max_items, len(self._queue))
            return [self._queue.popleft() for _ in range(n)]

    def queue_depth(self) -> int:
        with self._lock:
            return len(self._queue)

    def rejected(self) -> dict[str, int]:
        """Rejected rollouts by reason since start."""
        with self._lock:
            return dict(self._rejected)

    def stats(self) -> IntakeStats:
        with self._lock:
            c = self._counts
            return IntakeStats(messages=c["messages"], bytes=c["bytes"], accepted=c["accepted"],
                               rejected=dict(self._rejected), dropped_full=c["dropped_full"],
                               queue_depth=len(self._queue), per_actor=dict(self._per_actor))

    # -- liveliness

    def _on_actor(self, sample: zenoh.Sample) -> None:
        actor = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._actors.add(actor)
            else:
                self._actors.discard(actor)
        log.info("actor %s %s", actor, "joined" if sample.kind == zenoh.SampleKind.PUT else "left")

    def live_actors(self) -> list[str]:
        """Actors whose liveliness token is alive (a killed actor disappears at once, a hung one after the lease)."""
        with self._lock:
            return sorted(self._actors)

    # -- weights and status

    def publish_weights(self, state_bytes: bytes, version: int) -> None:
        """Serve these safetensors bytes as `version` and announce it. Returns at once (hashing is deferred)."""
        state_bytes = bytes(state_bytes)
        safetensors_header(state_bytes)  # raises WeightsRefused: the caller passed something else
        with self._lock:
            self._pending_weights = (state_bytes, int(version))
        self._wake.set()

    def publish_status(self, status: dict) -> None:
        """Publish a status dict (step, policy_version, stop, ...) at a higher priority than weights."""
        with self._lock:
            self._pending_status = dict(status)
        self._wake.set()

    @property
    def weights_version(self) -> int | None:
        """The version the queryable serves now (None before the first publish_weights has been hashed)."""
        served = self._served
        return served[0] if served else None

    def _publish_loop(self) -> None:
        last_repeat = 0.0
        while True:
            self._wake.wait(_ANNOUNCE_EVERY_S)
            self._wake.clear()
            stopping = self._stop.is_set()
            with self._lock:
                status, self._pending_status = self._pending_status, None
                weights, self._pending_weights = self._pending_weights, None
            try:
                if status is not None:
                    self._last_status = status
                    self._put_status()
                if weights is not None:
                    self._serve(*weights)
                if time.monotonic() - last_repeat >= _ANNOUNCE_EVERY_S:  # late joiners, dropped puts
                    last_repeat = time.monotonic()
                    if status is None and self._last_status is not None:
                        self._put_status()
                    if weights is None and self._served is not None:
                        self._version_pub.put(self._served[2])
                if stopping and self._last_status is not None:
                    self._put_status(final=True)
            except Exception:
                if not stopping:
                    log.exception("publishing status/weights failed")
            if stopping:
                return

    def _put_status(self, final: bool = False) -> None:
        status = {**self._last_status, "run": self.run, "weights_version": self.weights_version,
                  "queue_depth": self.queue_depth(), "unix_ns": time.time_ns()}
        if final:  # the last word (e.g. stop) must not be dropped: BLOCK, at the cost of waiting on a slow peer
            self.session.put(learner_key(self.run), _status_json(status), priority=zenoh.Priority.INTERACTIVE_HIGH,
                             congestion_control=zenoh.CongestionControl.BLOCK)
        else:
            self._status_pub.put(_status_json(status))

    def _serve(self, state_bytes: bytes, version: int) -> None:
        self._served = (version, state_bytes, weights_info(state_bytes, version, self.run))  # one atomic swap
        self._version_pub.put(self._served[2])
        log.info("serving weights version %d (%.1f MB)", version, len(state_bytes) / 1e6)

    def _on_query(self, query: zenoh.Query) -> None:
        served = self._served
        if served is None:
            with query:
                query.reply_err(b"the learner has no weights yet")
            return
        self._replies.submit(self._reply, query, served)

    def _reply(self, query: zenoh.Query, served: tuple[int, bytes, bytes]) -> None:
        try:
            with query:  # leaving the block sends the final response
                query.reply(weights_key(self.run), served[1], attachment=served[2],
                            encoding=zenoh.Encoding("application/octet-stream").with_schema("safetensors"))
        except Exception:
            log.exception("weights reply failed")

    def close(self) -> None:
        """Send what is pending (e.g. a stop status), then undeclare everything."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=10)
        self._replies.shutdown(wait=False, cancel_futures=True)
        for entity in (self._sub, self._queryable, self._status_pub, self._version_pub, self._actor_sub,
                       self._token):
            with contextlib.suppress(Exception):
                entity.undeclare()

    def __enter__(self) -> LearnerEndpoint:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- actor


class ActorEndpoint:
    """An actor's side: rollouts out, weights pulled and verified, learner status and liveliness in."""

    def __init__(self, session: zenoh.Session, run: str, actor_id: str):
        self.session, self.run = session, check_name(run, "run")
        self.actor_id = check_name(actor_id, "actor_id")
        self.sent_messages = self.sent_bytes = 0
        self._lock = threading.Lock()
        self._learner_alive = threading.Event()
        self._announced: int | None = None
        self._status: dict | None = None
        self._token = session.liveliness().declare_token(actor_key(self.run, self.actor_id))
        self._pub = session.declare_publisher(rollouts_key(self.run, self.actor_id), **_DATA_QOS)
        self._version_sub = session.declare_subscriber(weights_version_key(self.run), self._on_version)
        self._status_sub = session.declare_subscriber(learner_key(self.run), self._on_status)
        self._learner_sub = session.liveliness().declare_subscriber(learner_key(self.run), self._on_learner,
                                                                     history=True)

    def _on_learner(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._learner_alive.set()
            log.info("actor %s: learner of run %s is up", self.actor_id, self.run)
        else:
            self._learner_alive.clear()
            with self._lock:  # a restarted learner may serve an older version; keep its status (stop flag)
                self._announced = None
            log.warning("actor %s: learner of run %s went away", self.actor_id, self.run)

    def _on_version(self, sample: zenoh.Sample) -> None:
        try:
            info = messages()["magnified.WeightsInfo"].FromString(sample.payload.to_bytes())
        except Exception:
            return
        with self._lock:
            self._announced = int(info.version)

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = _parse_status(sample.payload.to_bytes(), self.run)
        if status is not None:
            with self._lock:
                self._status = status
                if isinstance(status.get("weights_version"), int):
                    self._announced = status["weights_version"]

    def learner_alive(self) -> bool:
        return self._learner_alive.is_set()

    def wait_for_learner(self, timeout_s: float = 120.0) -> None:
        """Block until the learner's liveliness token is seen; log each retry; raise LearnerNotFound on timeout."""
        deadline, delay, attempt = time.monotonic() + timeout_s, 0.25, 0
        while not self._learner_alive.wait(timeout=min(delay, max(0.0, deadline - time.monotonic()))):
            attempt += 1
            if time.monotonic() >= deadline:
                raise LearnerNotFound(f"actor {self.actor_id}: no learner on {learner_key(self.run)} after "
                                      f"{timeout_s:.0f} s; is it running, and does transport.connect reach it?")
            delay = min(delay * 2, 5.0)
            log.info("actor %s: waiting for the learner on %s (attempt %d, next check in %.1f s)",
                     self.actor_id, learner_key(self.run), attempt, delay)

    def latest_announced_version(self) -> int | None:
        """The version the live learner last announced or reported (None before any, or after it went away).

        It can go down when a learner restarts from an older checkpoint: pull when it differs from yours.
        """
        with self._lock:
            return self._announced

    def learner_status(self) -> dict | None:
        """The learner's latest status dict (step, policy_version, stop, queue_depth, ...), None before any."""
        with self._lock:
            return dict(self._status) if self._status is not None else None

    def stop_requested(self) -> bool:
        status = self.learner_status()
        return bool(status and status.get("stop"))

    def pull_weights(self, timeout_s: float = 60.0) -> tuple[int, bytes]:
        """(version, safetensors bytes) from the weights queryable, verified (sha256, size, version, format).

        Raises WeightsRefused when no reply passes the checks (each refusal is named in the message).
        """
        errors: list[str] = []
        best: tuple[int, bytes] | None = None
        replies = self.session.get(weights_key(self.run), timeout=timeout_s,
                                   congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA,
                                   consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE))
        for reply in replies:
            if reply.ok is None:
                errors.append(f"error reply: {reply.err.payload.to_bytes()[:200]!r}")
                continue
            sample = reply.ok
            payload = sample.payload.to_bytes()
            attachment = sample.attachment.to_bytes() if sample.attachment is not None else b""
            try:
                version = verify_weights(payload, attachment)
            except WeightsRefused as e:
                errors.append(str(e))
                log.warning("actor %s: refused weights: %s", self.actor_id, e)
                continue
            if best is None or version > best[0]:
                best = (version, payload)
        if best is None:
            raise WeightsRefused(f"no valid weights from {weights_key(self.run)}: " + ("; ".join(errors) or
                               f"no reply within {timeout_s:.0f} s"))
        return best

    def send_rollouts(self, rollouts: list[RolloutData]) -> int:
        """Publish rollouts as one RolloutBatch (BLOCK + RELIABLE); returns the bytes sent."""
        if not rollouts:
            return 0
        payload = encode_rollouts(rollouts)
        self._pub.put(payload)
        self.sent_messages += 1
        self.sent_bytes += len(payload)
        return len(payload)

    def close(self) -> None:
        for entity in (self._pub, self._version_sub, self._status_sub, self._learner_sub, self._token):
            with contextlib.suppress(Exception):
                entity.undeclare()

    def __enter__(self) -> ActorEndpoint:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

