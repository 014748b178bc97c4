"""The learner process: SFT from logs, and RLFT fed by actors over Zenoh (intake, staleness, updates, weight
publishing, checkpoints, archives), or serial with the actor in-process; one process, or data-parallel under
`torchrun --nproc-per-node N -m learner` (learner/distributed.py). `python -m learner`."""
