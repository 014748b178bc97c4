"""The only code that spawns the project's commands: the paper's grid (`python -m experiments.reproduce`),
the demo and grid reports (`python -m experiments.report`), and helpers to launch commands on one machine."""
