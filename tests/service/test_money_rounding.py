"""One rounding: a run's payments in integers are the Decimal products rounded once, to the digit."""

from __future__ import annotations

from decimal import ROUND_HALF_EVEN, Context, Decimal

from hypothesis import given, settings
from hypothesis import strategies as st

from service.domain.money import amount, price_ratio, scaled_amount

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
