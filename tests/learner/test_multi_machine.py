"""docs/multi-machine.md's router recipe on loopback: a TLS + password + ACL router, the learner and 2 actors as
its clients, and an actor with a wrong password that the router refuses."""
from __future__ import annotations

import socket
import sys


from magnified.io.archive import iter_archive
from tests.processes import (
    TINY,
    Drained,
    finish,
    free_port,
    make_pki,
    read_progress,
    stop,
    wait_for,
)


def listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_learner_and_actors_meet_only_through_a_secured_router(tiny_run, tmp_path):
    root, init = tiny_run
    pki = make_pki(tmp_path)
    port = free_port()
    endpoint = f'["tls/localhost:{port}"]'  # the certificate names localhost and 127.0.0.1
    tls = ["--set", f"transport.tls_root_ca={pki['ca']}", "--set", f"transport.tls_cert={pki['cert']}",
           "--set", f"transport.tls_key={pki['key']}"]
    client = ["--config", TINY, "--set", "transport.mode=client", "--set", f"transport.connect={endpoint}", *tls]

    def login(user: str, password: str) -> list[str]:
        return ["--set", f"transport.user={user}", "--set", f"transport.password={password}"]

    out = tmp_path / "rlft"
    router = Drained([sys.executable, "-m", "magnified.transport", "router", "--config", TINY,
                      "--set", f"transport.listen={endpoint}", *tls, "--set", f"transport.credentials_file={pki['users']}",
                      "--set", 'transport.actor_users=["actor-a", "actor-b"]'])
    procs = [router]
    try:
        wait_for(lambda: listening(port), 60, "the router")  # a client that finds no router gives up at once
        learner = Drained([sys.executable, "-m", "learner", "--stage", "rlft", *client, *login("learner", "lpw"),
                           "--init", str(init), "--out", str(out), "--max-steps", "3", "--set", "rl.min_actors=2"])
        actors = Drained([sys.executable, "-m", "actors", "--n", "2", *client, *login("actor-a", "apw"),
                          "--scenes", str(root / "train" / "*")])
        intruder = Drained([sys.executable, "-m", "actors", "--n", "1", *client, *login("actor-b", "wrong"),
                            "--scenes", str(root / "train" / "*"), "--set", "actor.connect_timeout_s=10"])
        procs += [learner, actors, intruder]
        learner_log = finish(learner, 240)
        assert learner.returncode == 0, learner_log[-3000:]
        actors_log, intruder_log = finish(actors, 60), finish(intruder, 60)
    finally:
        for proc in procs:
            stop(proc)
    assert actors.returncode == 0 and actors_log.count("the learner says stop") == 2, actors_log[-3000:]
    assert intruder.returncode != 0 and "Unable to connect" in intruder_log, intruder_log[-3000:]
    progress = read_progress(out)
    assert [p["policy_version"] for p in progress] == [1, 2, 3], "training proceeded"
    assert progress[-1]["rollouts_accepted"] >= 12 and not progress[-1]["rejected"]
    rollouts = list(iter_archive(out / "rollouts"))
    assert len(rollouts) == 3 * 4 and len({r.actor_id for r in rollouts}) == 2, "both actors, and nobody else"
