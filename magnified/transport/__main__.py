"""`python -m magnified.transport router`: a Zenoh router for actors and learners on several machines."""
from magnified.transport.endpoints import main

raise SystemExit(main())
