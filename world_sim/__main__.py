"""``python -m world_sim``: the world process (see :mod:`world_sim.process`)."""
import sys

from world_sim.process import main

sys.exit(main())
