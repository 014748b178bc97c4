"""`python -m actors --n N`: start N actor processes against the learner."""
from __future__ import annotations

import argparse
import multiprocessing as mp
import signal
import sys

from magnified.config import add_config_args, config_from_args
from magnified.errors import add_debug_flag, run_command
from actors.actor import actor_main
from sim.scenes.womd import resolve_paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m actors", description=__doc__)
    p.add_argument("--n", type=int, default=None, help="actor processes to start (default: actor.num_actors)")
    p.add_argument("--scenes", default=None, nargs="+", metavar="GLOB",
                   help="scene shards to sample: globs or paths, several allowed (default: data.train_glob)")
    p.add_argument("--run", default="", help="run name to join (default: the single learner that is alive)")
    add_config_args(p)
    add_debug_flag(p)
    args = p.parse_args(argv)
    reward_sets = [s for s in args.overrides if s.strip().startswith("reward.")]
    if reward_sets:  # an actor scores with the reward config that comes with the learner's weights
        print(f"error: --set {reward_sets[0]}: the learner's reward config wins (actors score with the one sent with "
              f"its weights), set reward.* on python -m learner instead, actors command line", file=sys.stderr)
        return 2
    cfg = config_from_args(args)
    n = cfg.actor.num_actors if args.n is None else args.n
    if n < 1:
        print(f"error: --n {n}: at least one actor is needed, actors command line", file=sys.stderr)
        return 2
    scenes = [str(path) for path in resolve_paths(args.scenes or cfg.data.train_glob)]  # a bad glob fails here, once
    run = args.run or cfg.transport.run

    ctx = mp.get_context("spawn")  # torch and zenoh do not survive fork
    pipes = [ctx.Pipe(duplex=False) for _ in range(n)]  # each child's one-line failure, as UTF-8 bytes
    procs = [ctx.Process(target=actor_main, args=(i, n, cfg, scenes, run, pipes[i][1]), name=f"actor{i}")
             for i in range(n)]
    for proc in procs:
        proc.start()

    def _forward(signum, frame):
        for proc in procs:
            if proc.is_alive():
                proc.terminate()

    signal.signal(signal.SIGTERM, _forward)
    signal.signal(signal.SIGINT, _forward)
    for proc in procs:
        proc.join()
    codes = [proc.exitcode for proc in procs]
    failures: dict[str, list[int]] = {}  # one line per distinct failure, naming the actors that had it
    for i, (reader, _) in enumerate(pipes):
        if reader.poll():
            failures.setdefault(reader.recv_bytes().decode("utf-8", "replace"), []).append(i)
    for line, which in failures.items():
        print(f"{line} (actor{'s' if len(which) > 1 else ''} {', '.join(map(str, which))})", file=sys.stderr)
    if failures:
        return 2
    print(f"actors finished with exit codes {codes}", file=sys.stderr)
    return 0 if all(c in (0, -signal.SIGTERM) for c in codes) else 1


if __name__ == "__main__":
    sys.exit(run_command(main))
