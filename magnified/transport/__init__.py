"""The Zenoh transport: sessions from TransportConfig (TLS, passwords, ACL), key expressions, and the learner
and actor endpoints (rollouts in, weights out, status, liveliness). `python -m magnified.transport router|runs`."""
