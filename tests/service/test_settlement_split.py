"""The surplus split (service.domain.settlement.split): exact to the unit, proportional within a
unit, and — with equal weights — fair over time: the odd cent goes round the members."""

from __future__ import annotations

from decimal import Decimal

from hypothesis import given
from hypothesis import strategies as st

from service.domain.settlement import split

CENT = Decimal("0.01")


@given(
    cents=st.integers(-10_000, 10_000),
    weights=st.lists(st.floats(0.0, 10.0, allow_nan=False), min_size=1, max_size=8),
    first=st.integers(0, 20),
)
def test_split_sums_exactly_and_each_share_is_within_a_cent_of_its_exact_share(
    cents: int, weights: list[float], first: int
) -> None:
    total = CENT * cents
    shares, moved = split(total, weights, CENT, first=first % len(weights))
    assert sum(shares, Decimal(0)) == total and all(s % CENT == 0 for s in shares)
    w = weights if sum(weights) > 0 else [1.0] * len(weights)
    exact = [total * Decimal(x) / Decimal(sum(w)) for x in w]
    assert all(abs(s - e) < CENT for s, e in zip(shares, exact, strict=True))
    assert moved >= 0


def test_equal_members_get_the_odd_cent_in_turn() -> None:
    """Two identical buildings and a 1-cent balance each interval: with ties always to the first,
    the first got every cent (docs/operating.md's Banksia Lane: 0.97 against 0.17 AUD over two days)."""
    totals = [Decimal(0), Decimal(0), Decimal(0)]
    for k in range(300):
        shares, _ = split(CENT, [1.0, 1.0, 1.0], CENT, first=k % 3)
        totals = [t + s for t, s in zip(totals, shares, strict=True)]
    assert totals == [CENT * 100] * 3
