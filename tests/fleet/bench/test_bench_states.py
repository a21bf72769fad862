"""Fig. 10 counts: the closed forms of fleet.bench.states against brute-force enumeration."""
from __future__ import annotations

from itertools import permutations, product

from fleet.bench.states import fig10_rows
from robot_agent.abstraction import INPUTS, successors
from robot_agent.grid import GridMap

SMALL = GridMap.from_rows(["...", ".@.", "..."])


def test_composed_counts_equal_enumeration_for_n_up_to_3() -> None:
    free = SMALL.free_cells()
    rows = fig10_rows(SMALL, 3)
    for n, row in zip((1, 2, 3), rows):
        states = pairs = 0
        for cells in permutations(free, n):
            for heads in product(range(4), repeat=n):
                states += 1
                k = 1
                for c, h in zip(cells, heads):
                    k *= sum(1 for u in INPUTS if successors(SMALL, (c, h), u))
                pairs += k
        assert row["composed_states"] == states
        assert row["composed_transitions"] == pairs
        assert row["paper_states"] == len(list(permutations(free, n)))
        assert row["paper_transitions"] == 5 ** n * row["paper_states"]
