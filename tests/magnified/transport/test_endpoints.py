"""Zenoh transport with real sessions in separate processes on loopback: rollouts, weights, liveliness, faults.

Each worker is this file run as a script (`python test_transport.py learner|actor|rogue PORT ...`), driven by
JSON lines on stdin and answering JSON lines on stdout. Nothing crosses the pipes but JSON.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from magnified.config import TransportConfig  # noqa: E402

# The bytes of pickle.dumps({"w": [1.0, 2.0, 3.0], "step": 7}, protocol=4): what a hostile peer might serve.
PICKLE_PAYLOAD = (b"\x80\x04\x951\x00\x00\x00\x00\x00\x00\x00}\x94(\x8c\x01w\x94]\x94(G?\xf0\x00\x00\x00\x00"
                  b"\x00\x00G@\x00\x00\x00\x00\x00\x00\x00G@\x08\x00\x00\x00\x00\x00\x00e\x8c\x04step\x94K\x07u.")
VOCAB = 512


@dataclasses.dataclass(frozen=True)
class SecureTransportConfig(TransportConfig):
    """TransportConfig plus the access-control fields magnified.transport.endpoints reads when present."""

    learner_user: str = "learner"
    actor_users: list = dataclasses.field(default_factory=list)


def transport_config(*ports: int, scheme: str = "tcp", host: str = "127.0.0.1", **kw) -> TransportConfig:
    endpoints = [f"{scheme}/{host}:{p}" for p in ports]
    cls = SecureTransportConfig if {"learner_user", "actor_users"} & set(kw) else TransportConfig
    return cls(listen=endpoints[:1], connect=endpoints, **kw)


def make_weights(mb: float, version: int) -> bytes:
    import numpy as np
    from safetensors.numpy import save

    n = int(mb * 2**20) // 4
    return save({"w": np.arange(n, dtype=np.float32), "b": np.ones(3, np.float32)},
                metadata={"policy_version": str(version)})


# ----------------------------------------------------------------------------- worker processes


def _learner(session, run, cmd):
    import dataclasses

    from magnified.io.rollout import RolloutLimits
    from magnified.io.rollout_example import example_rollout
    from magnified.transport.endpoints import LearnerEndpoint

    with LearnerEndpoint(session, run, RolloutLimits(vocab_size=VOCAB, max_raster_px=128), queue_size=64) as ep:
        yield {"ready": True}
        while (c := cmd()) is not None:
            if c["cmd"] == "weights":
                blob = make_weights(c["mb"], c["version"])
                ep.publish_weights(blob, c["version"])
                yield {"sha256": hashlib.sha256(blob).hexdigest()}
            elif c["cmd"] == "status":
                ep.publish_status(c["status"])
                yield {}
            elif c["cmd"] == "stats":
                s = ep.stats()
                yield {"accepted": s.accepted, "rejected": s.rejected, "messages": s.messages,
                       "per_actor": s.per_actor, "dropped_full": s.dropped_full, "live": ep.live_actors()}
            elif c["cmd"] == "take":
                got = ep.take(c["n"], timeout_s=c["wait_s"], min_items=c["n"])
                same = [r.equals(dataclasses.replace(  # the clock is the only field not reproduced
                    example_rollout(r.seed, run=run, actor_id=r.actor_id, policy_version=r.policy_version),
                    created_unix_ns=r.created_unix_ns)) for r in got]
                yield {"rollouts": [[r.actor_id, r.policy_version, r.seed] for r in got], "same": same}


def _actor(session, run, cmd, actor_id):
    from magnified.io.rollout_example import example_rollout
    from magnified.transport.endpoints import ActorEndpoint
    from magnified.io.weights_integrity import WeightsRefused
    from magnified.transport.session import find_learner_runs, resolve_run

    with ActorEndpoint(session, run, actor_id) as ep:
        yield {"ready": True}
        while (c := cmd()) is not None:
            if c["cmd"] == "wait_learner":
                ep.wait_for_learner(c["wait_s"])
                yield {"alive": ep.learner_alive()}
            elif c["cmd"] == "send":
                rollouts = [example_rollout(s, run=run, actor_id=actor_id, policy_version=c["version"])
                            for s in c["seeds"]]
                yield {"bytes": ep.send_rollouts(rollouts)}
            elif c["cmd"] == "raw":  # anything at all, published on this actor's rollouts key
                session.put(f"magnified/{run}/rollouts/{actor_id}", bytes.fromhex(c["hex"]))
                yield {}
            elif c["cmd"] == "pull":
                try:
                    version, blob = ep.pull_weights(timeout_s=c.get("wait_s", 10.0))
                    yield {"version": version, "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob)}
                except WeightsRefused as e:
                    yield {"error": str(e)}
            elif c["cmd"] == "status":
                yield {"status": ep.learner_status(), "announced": ep.latest_announced_version(),
                       "alive": ep.learner_alive()}
            elif c["cmd"] == "runs":
                try:
                    resolved = resolve_run(session, None, timeout_s=0.5)
                except Exception as e:
                    resolved = f"{type(e).__name__}: {e}"
                yield {"runs": find_learner_runs(session, timeout_s=1.0), "resolved": resolved}


def _rogue(session, run, cmd):
    """A fake learner: its liveliness token and a weights queryable serving whatever it is told to."""
    from magnified.transport.session import learner_key, weights_key
    from magnified.io.weights_integrity import weights_info

    served = {}

    def on_query(query):
        with query:
            query.reply(weights_key(run), served["payload"], attachment=served["info"])

    token = session.liveliness().declare_token(learner_key(run))
    queryable = session.declare_queryable(weights_key(run), on_query, complete=True)
    yield {"ready": True}
    while (c := cmd()) is not None:
        payload = PICKLE_PAYLOAD if c["kind"] == "pickle" else make_weights(0.01, 5)
        info = weights_info(payload, c.get("claim_version", 5), run)
        if c["kind"] == "bad_sha":
            payload = payload[:-1] + bytes([payload[-1] ^ 1])
        served.update(payload=payload, info=info)
        yield {}
    queryable.undeclare()
    token.undeclare()


def _router(cmd):
    yield {"ready": True}
    while cmd() is not None:
        yield {}


def worker_main(argv: list[str]) -> None:
    import logging

    from magnified.transport.session import open_session

    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(process)d %(name)s %(message)s")
    role, ports, run = argv[0], [int(p) for p in argv[1].split(",")], argv[2]
    cfg = transport_config(*ports, **json.loads(os.environ.get("MAGNIFIED_TEST_TRANSPORT", "{}")))

    def cmd():
        line = sys.stdin.readline()
        c = json.loads(line) if line.strip() else None
        return None if c is None or c["cmd"] == "quit" else c

    with open_session(cfg, {"rogue": "learner", "router": "router"}.get(role, role)) as session:
        gen = {"learner": lambda: _learner(session, run, cmd), "actor": lambda: _actor(session, run, cmd, argv[3]),
               "rogue": lambda: _rogue(session, run, cmd), "router": lambda: _router(cmd)}[role]()
        for reply in gen:
            sys.stdout.write(json.dumps(reply) + "\n")
            sys.stdout.flush()


# ----------------------------------------------------------------------------- test side


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Worker:
    """One worker process and its JSON-lines pipe."""

    def __init__(self, *args: str, transport: dict | None = None):
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT),
               "MAGNIFIED_TEST_TRANSPORT": json.dumps(transport or {})}
        self.proc = subprocess.Popen([sys.executable, __file__, *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        self.lines: queue.Queue = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, args=(self.proc.stdout, self.lines.put), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, self.stderr.append), daemon=True).start()
        self.read(timeout=30)  # {"ready": true}

    @staticmethod
    def _pump(stream, put):
        for line in stream:
            put(line)

    def read(self, timeout: float = 15) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                return json.loads(self.lines.get(timeout=0.2))
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
        raise AssertionError(f"worker {self.proc.args[2:]} gave no answer (exit code {self.proc.poll()}); "
                             "stderr:\n" + "".join(self.stderr[-30:]))

    def send(self, cmd: str, **kw) -> None:
        self.proc.stdin.write(json.dumps({"cmd": cmd, **kw}) + "\n")
        self.proc.stdin.flush()

    def call(self, cmd: str, timeout: float = 15, **kw) -> dict:
        self.send(cmd, **kw)
        return self.read(timeout)

    def until(self, cmd: str, check, timeout: float = 10, **kw) -> dict:
        """Repeat a call until check(answer) holds (bounded)."""
        deadline = time.monotonic() + timeout
        while True:
            answer = self.call(cmd, **kw)
            if check(answer) or time.monotonic() > deadline:
                return answer
            time.sleep(0.1)

    def quit(self, timeout: float = 15) -> int:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.proc.stdin.flush()
            except BrokenPipeError:
                pass
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"worker {self.proc.args[2:]} did not exit after quit (session not closed?)")

    def kill(self, sig=signal.SIGKILL) -> None:
        self.proc.send_signal(sig)


@pytest.fixture
def workers():
    started: list[Worker] = []

    def start(*args, transport=None):
        w = Worker(*[str(a) for a in args], transport=transport)
        started.append(w)
        return w

    yield start
    for w in started:
        if w.proc.poll() is None:
            w.proc.kill()
            w.proc.wait(5)


pytestmark = pytest.mark.timeout(60)


def test_two_actors_deliver_rollouts_to_the_learner(workers):
    port = free_port()
    learner = workers("learner", port, "exp")
    a0, a1 = workers("actor", port, "exp", "a0"), workers("actor", port, "exp", "a1")
    for a in (a0, a1):
        assert a.call("wait_learner", wait_s=20, timeout=25)["alive"]
    for i in range(3):
        a0.call("send", seeds=[10 * i, 10 * i + 1], version=i)
        a1.call("send", seeds=[100 + i], version=i)
    got = learner.call("take", n=9, wait_s=10)
    assert len(got["rollouts"]) == 9 and all(got["same"])  # exact round trip through the network
    assert sorted(r[0] for r in got["rollouts"]) == ["a0"] * 6 + ["a1"] * 3
    assert [r[1] for r in got["rollouts"] if r[0] == "a0"] == [0, 0, 1, 1, 2, 2]  # in order, per actor
    stats = learner.call("stats")
    assert stats["accepted"] == 9 and stats["rejected"] == {} and stats["messages"] == 6
    assert stats["per_actor"] == {"a0": 6, "a1": 3}
    for w in (a0, a1, learner):
        assert w.quit() == 0  # every session closed, so every process exits


def test_weights_pull_is_verified_and_status_carries_the_stop_flag(workers):
    port = free_port()
    learner = workers("learner", port, "w")
    actor = workers("actor", port, "w", "a0")
    actor.call("wait_learner", wait_s=20, timeout=25)
    assert "no weights yet" in actor.call("pull")["error"]
    served = learner.call("weights", mb=2, version=3)
    status = actor.until("status", lambda s: s["announced"] == 3)
    assert status["announced"] == 3
    pulled = actor.call("pull")
    assert (pulled["version"], pulled["sha256"]) == (3, served["sha256"]) and pulled["bytes"] > 2 * 10**6
    served = learner.call("weights", mb=2, version=4)
    assert actor.until("status", lambda s: s["announced"] == 4)["announced"] == 4
    assert actor.call("pull")["sha256"] == served["sha256"]
    learner.call("status", status={"step": 17, "policy_version": 4, "stop": True})
    status = actor.until("status", lambda s: (s["status"] or {}).get("stop"))["status"]
    assert status["stop"] is True and status["step"] == 17 and status["run"] == "w"
    assert status["weights_version"] == 4


def test_pickle_and_tampered_weights_are_refused(workers):
    port = free_port()
    rogue = workers("rogue", port, "evil")
    actor = workers("actor", port, "evil", "victim")
    actor.call("wait_learner", wait_s=20, timeout=25)
    rogue.call("serve", kind="pickle")  # its WeightsInfo even matches the pickle's sha256
    assert "not safetensors" in actor.call("pull")["error"]
    rogue.call("serve", kind="bad_sha")
    assert "sha256 mismatch" in actor.call("pull")["error"]
    rogue.call("serve", kind="safetensors", claim_version=6)  # the blob's metadata says 5
    assert "policy_version 5" in actor.call("pull")["error"]
    rogue.call("serve", kind="safetensors")
    assert actor.call("pull")["version"] == 5  # the same path accepts an honest reply


def test_malformed_messages_are_counted_while_good_ones_arrive(workers):
    import numpy as np

    from collections import Counter

    from magnified.io.rollout import decode_rollouts, encode_rollouts
    from magnified.io.rollout_example import example_rollout

    port = free_port()
    learner = workers("learner", port, "fuzz")
    good, bad = workers("actor", port, "fuzz", "good"), workers("actor", port, "fuzz", "bad")
    for a in (good, bad):
        a.call("wait_learner", wait_s=20, timeout=25)
    rng = np.random.default_rng(0)
    wrong_schema = example_rollout(1, run="fuzz", actor_id="bad").to_proto()
    wrong_schema.schema_version = 9
    nan = example_rollout(2, run="fuzz", actor_id="bad").to_proto()
    nan.token_rewards = b"\x00\x00\xc0\x7f" * (len(nan.token_rewards) // 4)
    junk = [rng.bytes(int(n)) for n in rng.integers(1, 3000, 20)]
    junk += [encode_rollouts([example_rollout(3, run="fuzz", actor_id="bad")])[:-50],  # truncated
             wrong_schema.SerializeToString(), nan.SerializeToString(),
             encode_rollouts([example_rollout(4, run="fuzz", actor_id="someone-else")])]  # spoofed sender
    for i, payload in enumerate(junk):
        bad.call("raw", hex=payload.hex())
        if i % 4 == 0:
            good.call("send", seeds=[i], version=1)
    got = learner.call("take", n=6, wait_s=10)
    assert [r[0] for r in got["rollouts"]] == ["good"] * 6 and all(got["same"])
    stats = learner.until("stats", lambda s: s["messages"] == len(junk) + 6)
    assert stats["accepted"] == 6 and stats["messages"] == len(junk) + 6
    expected = sum((decode_rollouts(p, VOCAB, 128)[1] for p in junk), Counter(key_mismatch=1))
    assert stats["rejected"] == dict(expected)  # each bad message counted, by reason
    assert expected["schema_version"] >= 1 and expected["nonfinite"] == 1 and expected["decode"] >= 10


def test_liveliness_shows_actors_join_and_leave(workers):
    port = free_port()
    learner = workers("learner", port, "live")
    a0, a1 = workers("actor", port, "live", "a0"), workers("actor", port, "live", "a1")
    live = learner.until("stats", lambda s: s["live"] == ["a0", "a1"])["live"]
    assert live == ["a0", "a1"]
    assert a1.quit() == 0
    assert learner.until("stats", lambda s: s["live"] == ["a0"])["live"] == ["a0"]
    a0.kill(signal.SIGKILL)
    assert learner.until("stats", lambda s: s["live"] == [])["live"] == []  # kill -9: its token goes at once
    a2 = workers("actor", port, "live", "a2")  # a replacement joins
    assert learner.until("stats", lambda s: s["live"] == ["a2"])["live"] == ["a2"]
    a2.quit()


def test_actor_rejoins_a_restarted_learner_without_restarting(workers):
    port = free_port()
    learner = workers("learner", port, "again")
    actor = workers("actor", port, "again", "a0")
    actor.call("wait_learner", wait_s=20, timeout=25)
    learner.call("weights", mb=0.1, version=7)
    assert actor.until("status", lambda s: s["announced"] == 7)["announced"] == 7
    learner.kill(signal.SIGKILL)
    assert not actor.until("status", lambda s: not s["alive"])["alive"]
    learner = workers("learner", port, "again")  # same port, fresh process (e.g. --resume)
    assert actor.call("wait_learner", wait_s=20, timeout=25)["alive"]
    served = learner.call("weights", mb=0.1, version=5)  # resumed from an older checkpoint than version 7
    assert actor.until("status", lambda s: s["announced"] == 5)["announced"] == 5
    assert actor.until("pull", lambda p: p.get("version") == 5)["sha256"] == served["sha256"]
    actor.call("send", seeds=[1, 2], version=5)
    assert len(learner.call("take", n=2, wait_s=10)["rollouts"]) == 2


def test_find_learner_runs_and_joining_the_single_one(workers):
    p1, p2 = free_port(), free_port()
    workers("learner", p1, "alpha")
    beta = workers("learner", p2, "beta")
    actor = workers("actor", f"{p1},{p2}", "alpha", "scout")  # connects to both
    runs = actor.until("runs", lambda r: r["runs"] == ["alpha", "beta"])
    assert runs["runs"] == ["alpha", "beta"]
    assert "several learners" in runs["resolved"] and "alpha, beta" in runs["resolved"]
    beta.kill(signal.SIGKILL)
    runs = actor.until("runs", lambda r: r["runs"] == ["alpha"])
    assert runs["runs"] == ["alpha"] and runs["resolved"] == "alpha"


def test_a_stopped_actor_does_not_hold_up_status_to_the_others(workers):
    port = free_port()
    learner = workers("learner", port, "stall")
    hung, ok = workers("actor", port, "stall", "hung"), workers("actor", port, "stall", "ok")
    for a in (hung, ok):
        a.call("wait_learner", wait_s=20, timeout=25)
    learner.call("weights", mb=40, version=0)
    hung.send("pull")  # a 40 MB reply in flight towards a process that is about to stop reading
    hung.kill(signal.SIGSTOP)
    try:
        for step in range(1, 31):  # ~30 MB of weights plus statuses towards a process that reads nothing
            learner.call("weights", mb=1, version=step)
            learner.call("status", status={"step": step, "stop": False})
        status = ok.until("status", lambda s: (s["status"] or {}).get("step") == 30)
        assert status["status"]["step"] == 30 and status["announced"] == 30
        assert ok.call("pull")["version"] == 30
    finally:
        hung.kill(signal.SIGCONT)


@pytest.fixture
def pki(tmp_path):
    """A self-signed CA, one certificate for localhost/127.0.0.1 signed by it, and a credentials file."""
    from tests.processes import make_pki  # here: the worker processes this file starts need none of it

    paths = make_pki(tmp_path)
    tls = {"scheme": "tls", "host": "localhost", "tls_root_ca": paths["ca"], "tls_cert": paths["cert"],
           "tls_key": paths["key"]}
    return tls, paths["users"]


def _user(name, password):
    return {"user": name, "password": password}


def test_tls_and_passwords_keep_strangers_out(workers, pki):
    """Learner as the hub (peer mode, TLS, user/password): a stranger can neither join nor publish."""
    tls, users = pki
    port = free_port()
    learner = workers("learner", port, "sec", transport={**tls, **_user("learner", "lpw"), "credentials_file": users})
    actor = workers("actor", port, "sec", "actor-a", transport={**tls, **_user("actor-a", "apw")})
    stranger = workers("actor", port, "sec", "actor-b", transport=tls)  # a valid certificate, no password
    liar = workers("actor", port, "sec", "viewer", transport={**tls, **_user("viewer", "wrong")})
    assert actor.call("wait_learner", wait_s=20, timeout=25)["alive"]
    learner.call("weights", mb=0.1, version=3)
    assert actor.until("pull", lambda p: p.get("version") == 3)["version"] == 3
    for w in (stranger, liar):
        w.call("send", seeds=[1], version=0)
        assert not w.call("status")["alive"]  # it never reached the learner
    actor.call("send", seeds=[2], version=3)
    assert [r[0] for r in learner.call("take", n=1, wait_s=10)["rollouts"]] == ["actor-a"]
    time.sleep(1.0)
    assert learner.call("stats")["messages"] == 1


def test_router_access_control_only_lets_actors_publish_and_the_learner_serve(workers, pki):
    """Everyone is a client of a TLS + password router whose ACL names the learner and the actors."""
    tls, users = pki
    port = free_port()
    client = {**tls, "mode": "client"}
    workers("router", port, "sec", transport={**tls, "credentials_file": users, "learner_user": "learner",
                                               "actor_users": ["actor-a", "actor-b"]})
    learner = workers("learner", port, "sec", transport={**client, **_user("learner", "lpw")})
    actor = workers("actor", port, "sec", "actor-a", transport={**client, **_user("actor-a", "apw")})
    fake = workers("rogue", port, "sec", transport={**client, **_user("actor-b", "bpw")})  # an actor's identity
    fake.call("serve", kind="safetensors")  # valid safetensors, version 5: newer than the learner's
    viewer = workers("actor", port, "sec", "viewer", transport={**client, **_user("viewer", "vpw")})
    assert actor.call("wait_learner", wait_s=20, timeout=25)["alive"]
    learner.call("weights", mb=0.1, version=3)
    assert actor.until("pull", lambda p: p.get("version") == 3)["version"] == 3
    for _ in range(3):  # the fake queryable is never reached, or its version 5 would win
        assert actor.call("pull")["version"] == 3
    viewer.call("send", seeds=[1], version=0)  # authenticated, but not an actor
    actor.call("send", seeds=[2], version=3)
    assert [r[0] for r in learner.call("take", n=1, wait_s=10)["rollouts"]] == ["actor-a"]
    time.sleep(1.0)
    assert learner.call("stats")["messages"] == 1
    assert learner.quit() == 0
    assert not actor.until("status", lambda s: not s["alive"])["alive"]  # the fake learner token was refused
    assert "no reply" in actor.call("pull", wait_s=2)["error"]  # and the fake queryable was never declared


def test_session_config_is_checked():
    from magnified.transport.session import TransportError, zenoh_config

    cfg = zenoh_config(transport_config(7447), "actor")
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    cfg = zenoh_config(transport_config(7447), "learner")
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(zenoh_config(transport_config(7447), "router").get_json("mode")) == "router"
    with pytest.raises(TransportError, match="not tls/"):
        zenoh_config(transport_config(7447, tls_root_ca="ca.pem"), "actor")
    with pytest.raises(TransportError, match="tls_cert"):
        zenoh_config(TransportConfig(listen=["tls/127.0.0.1:7447"], tls_root_ca="ca.pem"), "learner")
    with pytest.raises(TransportError, match="together"):
        zenoh_config(transport_config(7447, user="actor"), "actor")
    with pytest.raises(ValueError, match="run"):
        from magnified.transport.session import check_name
        check_name("a/b", "run")


def test_safetensors_check_refuses_everything_else():
    from magnified.io.weights_integrity import WeightsRefused, safetensors_header, verify_weights, weights_info

    blob = make_weights(0.01, 2)
    assert safetensors_header(blob)["__metadata__"]["policy_version"] == "2"
    assert verify_weights(blob, weights_info(blob, 2, "r")) == 2
    for bad in (PICKLE_PAYLOAD, b"PK\x03\x04" + b"\x00" * 100, b"", blob[:-4],
                (10).to_bytes(8, "little") + b'{"a": 1}  ',  # a tensor entry that is not a tensor
                (28).to_bytes(8, "little") + b'{"t":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}'[:28]):
        with pytest.raises(WeightsRefused):
            safetensors_header(bad)
    with pytest.raises(WeightsRefused, match="no valid WeightsInfo"):
        verify_weights(blob, b"\xff\xff")


if __name__ == "__main__":
    worker_main(sys.argv[1:])
