"""Network emulation: per-link loss models (:mod:`netem.loss`) and the drop-injecting relay."""
