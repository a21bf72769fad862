"""``fleet check``: the exhaustive model check of the real core."""
