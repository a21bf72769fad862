"""``fleet bench``: the benchmarks and the conventional composed baseline they compare with."""
