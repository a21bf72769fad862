"""``python -m robot_agent``: one robot process (see :mod:`robot_agent.process`)."""
import sys

from robot_agent.process import main

sys.exit(main())
