"""Simulation and evaluation: scene sources, the stateless simulator, ego dynamics, sim agents, the one re-plan
loop and its outputs, the Gymnasium env, and the paired comparison. Entry points: `python -m sim.make_scenes`,
`python -m sim.scenes`, `python -m sim.closed_loop_eval`, `python -m sim.compare`."""
