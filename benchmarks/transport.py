"""Benchmark: rollout throughput and weight-pull latency over Zenoh against a raw loopback TCP socket."""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from magnified.config import TransportConfig  # noqa: E402
from magnified.io.rollout import RolloutLimits, decode_rollouts, encode_rollouts  # noqa: E402
from magnified.io.rollout_example import example_rollout  # noqa: E402
from magnified.transport.endpoints import ActorEndpoint, LearnerEndpoint  # noqa: E402
from magnified.transport.session import open_session
from magnified.config import load_config
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer
from magnified.io.weights import pack_weights

RUN = "bench"
_QOS = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)


def _cfg(port: int) -> TransportConfig:
    return TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], connect=[f"tcp/127.0.0.1:{port}"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _weights(mb: float) -> bytes:
    import numpy as np
    from safetensors.numpy import save

    return save({"w": np.zeros(int(mb * 1e6) // 4, np.float32)}, metadata={"policy_version": "1"})


def _recv_exact(conn: socket.socket, n: int) -> bytearray:
    buf, view, got = bytearray(n), None, 0
    view = memoryview(buf)
    while got < n:
        k = conn.recv_into(view[got:], n - got)
        if k == 0:
            raise ConnectionError("peer closed")
        got += k
    return buf


# ----------------------------------------------------------------------------- server processes


def serve(role: str, port: int, arg: float) -> None:
    """Runs in a child process; prints 'ready' once it can be used."""
    if role == "zenoh-sink":  # count `arg` messages on rollouts/**, then answer on bench/done
        with open_session(_cfg(port), "learner") as s:
            done, count = threading.Event(), [0]

            def on_sample(sample):
                sample.payload.to_bytes()  # the copy the learner makes
                count[0] += 1
                if count[0] == int(arg):
                    done.set()

            sub = s.declare_subscriber(f"magnified/{RUN}/rollouts/**", on_sample)
            pub = s.declare_publisher(f"magnified/{RUN}/done", **_QOS)
            print("ready", flush=True)
            done.wait(120)
            pub.put(b"done")
            time.sleep(0.5)
            sub.undeclare()
    elif role == "tcp-sink":  # read `arg` length-prefixed frames, then answer one byte
        with socket.create_server(("127.0.0.1", port)) as srv:
            print("ready", flush=True)
            conn, _ = srv.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for _ in range(int(arg)):
                (n,) = struct.unpack("<I", _recv_exact(conn, 4))
                bytes(_recv_exact(conn, n))  # the same copy into bytes a zenoh subscriber makes
            conn.sendall(b"k")
            conn.close()
    elif role == "zenoh-weights":  # serve an `arg`-MB blob from the learner's queryable
        with open_session(_cfg(port), "learner") as s, LearnerEndpoint(s, RUN, RolloutLimits()) as ep:
            ep.publish_weights(_weights(arg), 1)
            while ep.weights_version is None:
                time.sleep(0.01)
            print("ready", flush=True)
            sys.stdin.readline()
    elif role == "tcp-weights":  # send the blob on each request byte
        blob = _weights(arg)
        with socket.create_server(("127.0.0.1", port)) as srv:
            print("ready", flush=True)
            conn, _ = srv.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while conn.recv(1):
                conn.sendall(struct.pack("<Q", len(blob)) + blob)


class Server:
    def __init__(self, role: str, port: int, arg: float):
        self.proc = subprocess.Popen([sys.executable, __file__, "--serve", role, str(port), str(arg)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"{role} server did not start")

    def close(self) -> None:
        try:
            self.proc.stdin.close()
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


# ----------------------------------------------------------------------------- measurements


def zenoh_throughput(payload: bytes, count: int, warmup: int) -> float:
    """Seconds to deliver `count` puts of `payload` to a subscriber in another process."""
    port = _free_port()
    server = Server("zenoh-sink", port, count + warmup)
    try:
        with open_session(_cfg(port), "actor") as s:
            done = threading.Event()
            sub = s.declare_subscriber(f"magnified/{RUN}/done", lambda _s: done.set())
            pub = s.declare_publisher(f"magnified/{RUN}/rollouts/a0", **_QOS)
            while not pub.matching_status.matching:
                time.sleep(0.01)
            time.sleep(0.2)  # let the done route settle
            for _ in range(warmup):
                pub.put(payload)
            t0 = time.perf_counter()
            for _ in range(count):
                pub.put(payload)
            if not done.wait(120):
                raise RuntimeError("the zenoh sink did not get every message")
            elapsed = time.perf_counter() - t0
            sub.undeclare()
            pub.undeclare()
    finally:
        server.close()
    return elapsed


def tcp_throughput(payload: bytes, count: int, warmup: int) -> float:
    port = _free_port()
    server = Server("tcp-sink", port, count + warmup)
    try:
        with socket.create_connection(("127.0.0.1", port)) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            frame = struct.pack("<I", len(payload)) + payload
            for _ in range(warmup):
                c.sendall(frame)
            t0 = time.perf_counter()
            for _ in range(count):
                c.sendall(frame)
            if c.recv(1) != b"k":
                raise RuntimeError("the tcp sink did not answer")
            elapsed = time.perf_counter() - t0
    finally:
        server.close()
    return elapsed


def zenoh_pull(mb: float, repeats: int) -> list[float]:
    """Seconds per ActorEndpoint.pull_weights (get, sha256 and safetensors checks included)."""
    port = _free_port()
    server = Server("zenoh-weights", port, mb)
    times = []
    try:
        with open_session(_cfg(port), "actor") as s, ActorEndpoint(s, RUN, "bench") as ep:
            ep.wait_for_learner(30)
            ep.pull_weights()  # warm-up
            for _ in range(repeats):
                t0 = time.perf_counter()
                ep.pull_weights()
                times.append(time.perf_counter() - t0)
    finally:
        server.close()
    return times


def tcp_pull(mb: float, repeats: int) -> list[float]:
    """Seconds per request/response of the same blob over a raw socket, with the same sha256."""
    port = _free_port()
    server = Server("tcp-weights", port, mb)
    times = []
    try:
        with socket.create_connection(("127.0.0.1", port)) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for i in range(repeats + 1):
                t0 = time.perf_counter()
                c.sendall(b"?")
                (n,) = struct.unpack("<Q", _recv_exact(c, 8))
                hashlib.sha256(bytes(_recv_exact(c, n))).hexdigest()
                if i:
                    times.append(time.perf_counter() - t0)
    finally:
        server.close()
    return times


def default_model_mb() -> float:
    """Size of the default config's policy as pack_weights bytes [MB]."""

    cfg = load_config()
    tokenizer = build_tokenizer(cfg.tokenizer)
    return len(pack_weights(build_policy(cfg, tokenizer), tokenizer, cfg, 0)) / 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--serve", nargs=3, metavar=("ROLE", "PORT", "ARG"), help=argparse.SUPPRESS)
    p.add_argument("--single", type=int, default=10000, help="messages of one rollout each")
    p.add_argument("--batched", type=int, default=1000, help="messages of a 16-rollout batch each")
    p.add_argument("--trials", type=int, default=3, help="throughput runs per transport (median reported)")
    p.add_argument("--sizes-mb", default="2,default,100",
                   help="weights blob sizes [MB]; 'default' = the packed weights of configs/default.toml's policy")
    p.add_argument("--repeats", type=int, default=5, help="pulls timed per blob")
    args = p.parse_args()
    if args.serve:
        serve(args.serve[0], int(args.serve[1]), float(args.serve[2]))
        return

    one = encode_rollouts([example_rollout(0)])
    batch = encode_rollouts([example_rollout(i) for i in range(16)])
    print(f"payloads: 1 rollout = {len(one)} B, 16-rollout batch = {len(batch)} B (128 px raster, 60 tokens)")
    rows, result = [], None
    for name, payload, count in (("1 rollout/msg", one, args.single), ("16 rollouts/msg", batch, args.batched)):
        tz, tt = [], []
        for _ in range(args.trials):  # interleaved, so both see the same machine load
            tz.append(zenoh_throughput(payload, count, warmup=count // 10))
            tt.append(tcp_throughput(payload, count, warmup=count // 10))
        tz, tt = statistics.median(tz), statistics.median(tt)
        mb = len(payload) * count / 1e6
        rows.append((name, count / tz, mb / tz, count / tt, mb / tt))
        print(f"{name:16s} zenoh {count / tz:8.0f} msg/s {mb / tz:7.1f} MB/s | raw TCP {count / tt:8.0f} msg/s "
              f"{mb / tt:7.1f} MB/s | ratio {tt / tz:.2f}")
        result = (mb / tz, mb / tt)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < 1.0:
        decoded, _ = decode_rollouts(batch, 512, 128)
        n += len(decoded)
    print(f"validating decode (decode_rollouts, PNG included): {n / (time.perf_counter() - t0):.0f} rollouts/s "
          f"on one core")
    for size in args.sizes_mb.split(","):
        mb = default_model_mb() if size == "default" else float(size)
        repeats = args.repeats if mb <= 10 else max(2, args.repeats // 2)
        z, t = statistics.median(zenoh_pull(mb, repeats)), statistics.median(tcp_pull(mb, repeats))
        print(f"weights pull {mb:6.1f} MB: zenoh {z * 1e3:7.1f} ms | raw TCP + sha256 {t * 1e3:7.1f} ms | "
              f"ratio {t / z:.2f}")
    zenoh_mbps, tcp_mbps = result
    print(json.dumps({"name": "rollout_throughput_zenoh_batched", "value": round(zenoh_mbps, 2), "unit": "MB/s",
                      "baseline": "raw loopback TCP socket, same bytes", "baseline_value": round(tcp_mbps, 2),
                      "ratio": round(zenoh_mbps / tcp_mbps, 4)}))


if __name__ == "__main__":
    main()
