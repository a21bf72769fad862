"""``python -m recordings.live``: the live Foxglove view of a running fleet (:mod:`recordings.live.server`)."""
import sys

from recordings.live.server import main

sys.exit(main())
