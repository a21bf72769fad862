"""``python -m netem``: the drop-injecting relay (see :mod:`netem.relay`)."""
import sys

from netem.relay import main

sys.exit(main())
