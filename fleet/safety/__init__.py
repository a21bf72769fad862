"""Safety monitors: the online invariant check and the independent ledger of what every robot knew."""
