"""Loss models: rates, Gilbert-Elliott bursts, delay past the deadline, duplication, determinism."""
from __future__ import annotations

import pytest

from netem.loss import LinkSpec, LossNetwork


def rate(net: LossNetwork, n: int = 20000, link=(1, 2)) -> float:
    return sum(net.decide(*link).copies == 0 for _ in range(n)) / n


@pytest.mark.parametrize("p", [0.0, 0.1, 0.3, 0.9, 1.0])
def test_bernoulli_rate(p: float) -> None:
    assert rate(LossNetwork(1, LinkSpec(drop=p))) == pytest.approx(p, abs=0.015)


def test_gilbert_elliott_stationary_rate_and_burstiness() -> None:
    # netem gemodel p r 1-h 1-k: stationary P(bad) = p / (p + r)
    p, r, one_minus_h, one_minus_k = 0.05, 0.25, 0.9, 0.01
    net = LossNetwork(3, LinkSpec(ge=(p, r, one_minus_h, one_minus_k)))
    lost = [net.decide(1, 2).copies == 0 for _ in range(40000)]
    pb = p / (p + r)
    assert sum(lost) / len(lost) == pytest.approx(pb * one_minus_h + (1 - pb) * one_minus_k, abs=0.02)
    # bursts: P(loss | previous loss) far above the marginal rate
    after_loss = [b for a, b in zip(lost, lost[1:]) if a]
    assert sum(after_loss) / len(after_loss) > 2 * sum(lost) / len(lost)


def test_delay_past_deadline_is_lost_and_duplication() -> None:
    net = LossNetwork(0, LinkSpec(delay_s=0.05, jitter_s=0.1), deadline_s=0.1)
    fates = [net.decide(1, 2) for _ in range(5000)]
    late = [f for f in fates if f.reason == "late"]
    assert late and all(f.delay_s > 0.1 for f in late)
    assert all(f.copies == 1 for f in fates if f.delay_s <= 0.1)
    dup = LossNetwork(0, LinkSpec(duplicate=0.5))
    assert 0.45 < sum(dup.decide(1, 2).copies == 2 for _ in range(4000)) / 4000 < 0.55


def test_links_are_independent_and_seeded() -> None:
    a, b = LossNetwork(7, LinkSpec(drop=0.5)), LossNetwork(7, LinkSpec(drop=0.5))
    seq_a = [a.decide(1, 2).copies for _ in range(200)]
    # interleaving decisions on other links does not change link 1->2's stream
    seq_b = []
    for _ in range(200):
        b.decide(2, 1)
        seq_b.append(b.decide(1, 2).copies)
    assert seq_a == seq_b
    assert seq_a != [LossNetwork(8, LinkSpec(drop=0.5)).decide(1, 2).copies for _ in range(200)]


def test_per_link_override_and_live_change() -> None:
    net = LossNetwork(0, LinkSpec(drop=0.0))
    net.set_link(2, 1, LinkSpec(drop=1.0))
    assert all(net.decide(2, 1).copies == 0 for _ in range(100))
    assert all(net.decide(1, 2).copies == 1 for _ in range(100))
    net.set_link(2, 1, None)
    net.set_default(LinkSpec(drop=1.0))
    assert net.decide(1, 2).copies == 0 and net.decide(2, 1).copies == 0
    assert net.describe()["default"]["drop"] == 1.0


@pytest.mark.parametrize("kw, field", [({"drop": 1.5}, "drop"), ({"duplicate": -0.1}, "duplicate"),
                                       ({"delay_s": -1}, "delay_s"), ({"ge": (0.1, 0.2, 0.3)}, "ge")])
def test_bad_specs_name_the_field(kw, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        LinkSpec(**kw)
