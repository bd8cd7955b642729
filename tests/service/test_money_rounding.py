"""One rounding: a run's payments in integers are the Decimal products rounded once, to the digit."""

from __future__ import annotations

from decimal import ROUND_HALF_EVEN, Context, Decimal

from hypothesis import given, settings
from hypothesis import strategies as st

from service.domain.money import RunMoney, amount, minor_payments, payments_of, price_ratio, scaled_amount

#: an independent reference: Decimal's own product of the two floats, exact, then quantized once
WIDE = Context(prec=800, Emax=999_999, Emin=-999_999)

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e12, max_value=1e12)
# the cases where rounding decides: halves of the minor unit, signed zeros, tiny products
edges = st.sampled_from([0.0, -0.0, 0.5, -0.5, 0.005, -0.005, 0.015, 0.025, 1e-300, -1e-300, 5e-324, 3.0])


@settings(max_examples=1000, deadline=None)
@given(price=st.one_of(finite, edges), energy=st.one_of(finite, edges), digits=st.sampled_from([0, 2, 3]))
def test_scaled_amount_is_the_exact_product_rounded_once_half_to_even(price: float, energy: float, digits: int) -> None:
    unit = Decimal(1).scaleb(-digits)
    expected = WIDE.multiply(Decimal(price), Decimal(energy)).quantize(unit, rounding=ROUND_HALF_EVEN, context=WIDE)
    got = scaled_amount(price_ratio(price), energy, digits)
    assert str(got) == str(expected)  # the value, its exponent and the sign of a zero
    assert str(amount(price, energy, unit)) == str(expected)  # the statements' rounding is the same one


@settings(max_examples=300, deadline=None)
@given(
    prices=st.lists(st.one_of(finite, edges), min_size=1, max_size=6),
    rows=st.integers(min_value=1, max_value=4),
    data=st.data(),
    digits=st.sampled_from([0, 2, 3]),
)
def test_a_runs_payments_are_each_the_exact_product_rounded_once(
    prices: list[float], rows: int, data: st.DataObject, digits: int
) -> None:
    """payments_of rounds in floating point where it cannot be in doubt: every entry is the one
    scaled_amount (and Decimal's own product) gives, to the digit and the sign of a zero."""
    trades = [
        data.draw(st.lists(st.one_of(finite, edges), min_size=len(prices), max_size=len(prices))) for _ in range(rows)
    ]
    got = payments_of(prices, trades, digits)
    unit = Decimal(1).scaleb(-digits)
    for line, energies in zip(got, trades, strict=True):
        for value, price, energy in zip(line, prices, energies, strict=True):
            expected = WIDE.multiply(Decimal(price), Decimal(energy)).quantize(
                unit, rounding=ROUND_HALF_EVEN, context=WIDE
            )
            assert str(value) == str(expected)


def test_a_product_whose_float_lands_just_past_a_half_is_rounded_exactly() -> None:
    """0.275 × 4.6 is 1.26500… exactly (as the two binary floats multiply) but 1.2649999… in
    floating point, and so on: the cents are those of the exact product, not the float's."""
    prices, trades = [0.275, 0.498, 0.249, 0.251], [[4.6, -2.5, -5.0, 5.0]]
    assert [str(v) for v in payments_of(prices, trades, 2)[0]] == ["1.27", "-1.24", "-1.24", "1.26"]


@settings(max_examples=200, deadline=None)
@given(
    prices=st.lists(st.one_of(finite, edges), min_size=1, max_size=5),
    rows=st.integers(min_value=0, max_value=4),
    data=st.data(),
    digits=st.sampled_from([0, 2, 3]),
    firm=st.one_of(st.none(), st.integers(min_value=0, max_value=5)),
)
def test_a_runs_totals_are_the_sums_of_its_rounded_payments(
    prices: list[float], rows: int, data: st.DataObject, digits: int, firm: int | None
) -> None:
    """RunMoney sums in minor units: each total is the Decimal sum of the rows it covers, to the
    digit and the exponent (Σ_i payment_i(t), the agents' totals over the delivery)."""
    trades = [
        data.draw(st.lists(st.one_of(finite, edges), min_size=len(prices), max_size=len(prices))) for _ in range(rows)
    ]
    zero = Decimal(0).scaleb(-digits)
    money = RunMoney(minor_payments(prices, trades, digits), None, zero, firm)
    rows_paid = payments_of(prices, trades, digits)
    k = len(prices) if firm is None else min(firm, len(prices))
    for i, line in enumerate(rows_paid):
        assert [str(v) for v in money.payments(i)] == [str(v) for v in line]
        assert str(money.agent_total(i)) == str(sum(line[:k], zero))
    for t in range(len(prices)):
        assert str(money.members(t)) == str(sum((line[t] for line in rows_paid), zero))
    assert str(money.members_total) == str(sum((v for line in rows_paid for v in line[:k]), zero))
