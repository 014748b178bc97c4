"""`python -m sim.scenes info|render|prompt GLOB`: the scene tool (see sim/scenes/cli.py)."""
import sys

from magnified.errors import run_command
from sim.scenes.cli import main

sys.exit(run_command(main))
