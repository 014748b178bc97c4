"""Zenoh sessions: TransportConfig to zenoh.Config (TLS, passwords, access control), key expressions, discovery."""
from __future__ import annotations

import contextlib
import json
import logging
import re
import time
from typing import Iterator

import zenoh
from magnified.errors import MagnifiedError

log = logging.getLogger(__name__)

ROLES = ("learner", "actor", "router")
_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")

# Several machines, in the [transport] section of a config:
# - Learner as the hub: the learner host sets listen = ["tcp/0.0.0.0:7447"] (or its routable address); every
#   actor host sets connect = ["tcp/LEARNER_HOST:7447"].
# - Through a router: run `python -m magnified.transport router --set transport.listen='["tcp/0.0.0.0:7447"]'`
#   on one host; the learner and the actors set mode = "client" and connect = ["tcp/ROUTER_HOST:7447"].
# - Secured (either layout): tls/ endpoints, and tls_root_ca, tls_cert, tls_key on every host (TLS is then
#   mutual); user and password on every connecting process; credentials_file (user:password lines) on the
#   listening one (the learner or the router), which then also applies the access control of
#   access_control(): only the learner serves weights, only actors publish rollouts.


class TransportError(MagnifiedError, RuntimeError):
    """A session cannot be opened, or the network is not in the state the caller needs."""


class LearnerNotFound(TransportError, TimeoutError):
    """No live learner token appeared in time."""


# ----------------------------------------------------------------------------- key expressions


def check_name(name: str, what: str = "name") -> str:
    """A run or actor id usable as one key chunk: letters, digits, '_', '-', '.'; up to 128 characters."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must be 1-128 characters of letters, digits, '_', '-' or '.'")
    return name


def rollouts_key(run: str, actor_id: str) -> str:
    return f"magnified/{run}/rollouts/{actor_id}"


def weights_key(run: str) -> str:
    return f"magnified/{run}/weights"


def weights_version_key(run: str) -> str:
    return f"magnified/{run}/weights/version"


def actor_key(run: str, actor_id: str) -> str:
    return f"magnified/{run}/actors/{actor_id}"


def learner_key(run: str) -> str:
    return f"magnified/{run}/learner"


# ----------------------------------------------------------------------------- sessions


def _endpoints(role: str, cfg) -> tuple[list[str], list[str]]:
    """(listen, connect) for a role. A learner listens unless it is a client of a router; actors connect."""
    if role == "router":
        return list(cfg.listen), []
    if role == "learner" and cfg.mode != "client":
        return list(cfg.listen), []
    return [], list(cfg.connect)


def zenoh_config(cfg, role: str) -> zenoh.Config:
    """A zenoh.Config for `role` from a magnified.config.TransportConfig; raises TransportError if inconsistent."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, not {role!r}")
    mode = "router" if role == "router" else cfg.mode
    if mode not in ("peer", "client", "router"):
        raise TransportError(f"transport.mode must be peer, client or router, not {mode!r}")
    listen, connect = _endpoints(role, cfg)
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    c.insert_json5("transport/link/rx/max_message_size", json.dumps(int(cfg.max_message_mb) * 2**20))
    if role == "actor":
        # Zenoh copies any put/query/reply over 3 KB into the sender's shared-memory pool (16 MiB) when the peer
        # is on the same host, and the receiver maps that pool and its 1.25 MiB metadata segment for the rest
        # of its life, long after the sender exits (eclipse-zenoh/zenoh#2787, #1700). Actors come and go, so
        # the learner grew ~18 MiB per restarted actor (benchmarks/RESULTS.md, Soak): actors send over the link.
        c.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")
    c.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 2000,
                                                "period_increase_factor": 2}))  # quick rejoin of a restarted learner
    if cfg.tls_root_ca or cfg.tls_cert or cfg.tls_key:
        plain = [e for e in listen + connect if not e.startswith("tls/")]
        if plain:
            raise TransportError(f"transport.tls_* is set but these endpoints are not tls/: {plain}")
        if not cfg.tls_root_ca:
            raise TransportError("transport.tls_root_ca is required when TLS is used")
        if listen and not (cfg.tls_cert and cfg.tls_key):
            raise TransportError(f"the {role} listens on {listen}: it needs transport.tls_cert and tls_key")
        tls = {"root_ca_certificate": cfg.tls_root_ca}
        if cfg.tls_cert and cfg.tls_key:  # a certificate on every side makes TLS mutual
            tls.update(listen_certificate=cfg.tls_cert, listen_private_key=cfg.tls_key,
                       connect_certificate=cfg.tls_cert, connect_private_key=cfg.tls_key, enable_mtls=True)
        for k, v in tls.items():
            c.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    if cfg.user or cfg.password:
        if not (cfg.user and cfg.password):
            raise TransportError("transport.user and transport.password must be set together")
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(cfg.user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(cfg.password))
    if cfg.credentials_file:
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(cfg.credentials_file))
    if cfg.tls_root_ca or cfg.user or cfg.credentials_file:
        # Secured: never auto-connect to peers learnt by gossip, only to the configured endpoints.
        c.insert_json5("scouting/gossip/enabled", "false")
    acl = access_control(cfg) if listen else None
    if acl is not None:
        c.insert_json5("access_control", json.dumps(acl))
    return c


def _usernames(credentials_file: str) -> list[str]:
    try:
        lines = open(credentials_file, encoding="utf-8").read().splitlines()
    except OSError as e:
        raise TransportError(f"cannot read transport.credentials_file {credentials_file}: {e}") from e
    return [line.split(":", 1)[0].strip() for line in lines if ":" in line and not line.startswith("#")]


def access_control(cfg) -> dict | None:
    """Zenoh ACL for a listening session that authenticates users (credentials_file set), else None.

    Only `learner_user` may serve or announce weights or hold the learner token; only `actor_users` (default:
    every other user in the file) may put rollouts. Sessions without valid credentials cannot connect at all.
    """
    if not cfg.credentials_file or not cfg.access_control:
        return None
    users = _usernames(cfg.credentials_file)
    learner = cfg.learner_user or "learner"
    actors = list(cfg.actor_users or [u for u in users if u != learner])
    not_learner = [u for u in users if u != learner]
    not_actor = [u for u in not_learner if u not in actors]
    rules = [{"id": "learner-only", "permission": "deny", "flows": ["ingress"],
              "messages": ["declare_queryable", "reply", "put", "delete", "liveliness_token"],
              "key_exprs": ["magnified/*/weights", "magnified/*/weights/**", "magnified/*/learner"]},
             {"id": "actors-only", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
              "key_exprs": ["magnified/*/rollouts/**"]}]
    subjects, policies = [], []
    for rule, names in (("learner-only", not_learner), ("actors-only", not_actor)):
        if names:
            subjects.append({"id": f"{rule}-subjects", "usernames": names})
            policies.append({"rules": [rule], "subjects": [f"{rule}-subjects"]})
    if not policies:
        return None  # the learner is the only user: nothing to restrict
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}


@contextlib.contextmanager
def open_session(cfg, role: str) -> Iterator[zenoh.Session]:
    """A zenoh session for `role` ("learner", "actor" or "router") built from cfg; always closed on exit."""
    conf = zenoh_config(cfg, role)
    listen, connect = _endpoints(role, cfg)
    try:
        session = zenoh.open(conf)
    except Exception as e:
        mode = "router" if role == "router" else cfg.mode
        raise TransportError(f"cannot open a zenoh session as {role} (mode {mode}, listen {listen}, "
                             f"connect {connect}): {e}") from e
    try:
        yield session
    finally:
        session.close()


def find_learner_runs(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """Runs whose learner liveliness token is alive, sorted."""
    runs = set()
    for reply in session.liveliness().get("magnified/*/learner", timeout=timeout_s):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 3 and _NAME.match(parts[1]):
                runs.add(parts[1])
    return sorted(runs)


def resolve_run(session: zenoh.Session, run: str | None, timeout_s: float = 60.0) -> str:
    """`run` itself, or else the single live learner's run (waiting up to timeout_s); several is an error."""
    if run:
        return check_name(run, "run")
    deadline, delay = time.monotonic() + timeout_s, 0.25
    while True:
        runs = find_learner_runs(session, timeout_s=min(2.0, max(0.1, deadline - time.monotonic())))
        if len(runs) == 1:
            return runs[0]
        if len(runs) > 1:
            raise TransportError(f"several learners are running ({', '.join(runs)}); choose one with --run")
        if time.monotonic() >= deadline:
            raise LearnerNotFound(f"no learner found on magnified/*/learner within {timeout_s:.0f} s")
        log.info("no learner yet on magnified/*/learner; retrying in %.1f s", delay)
        time.sleep(delay)
        delay = min(delay * 2, 5.0)
