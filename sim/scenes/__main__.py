"""`python -m sim.scenes info|render|prompt GLOB`: the scene tool (see sim/scenes/cli.py)."""
import sys

from sim.scenes.cli import main

sys.exit(main())
