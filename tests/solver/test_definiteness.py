"""The boundary's checks (solver.validation): the closed form of definiteness for 1×1 and 2×2
matrices agrees with LAPACK's eigvalsh to an error of order ε·‖M‖, and decides alike."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solver.errors import InvalidMarketError
from solver.validation import _smallest_eigenvalue, check_psd, check_spd, has_bool

entries = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=400, deadline=None)
@given(a=entries, b=entries, d=entries, n=st.sampled_from([1, 2]))
def test_the_closed_form_is_lapacks_smallest_eigenvalue(a: float, b: float, d: float, n: int) -> None:
    M = np.array([[a]]) if n == 1 else np.array([[a, b], [b, d]])
    lam, largest, asymmetry = _smallest_eigenvalue(M)
    reference = float(np.linalg.eigvalsh(M)[0])
    scale = max(1.0, float(np.max(np.abs(M))))
    assert abs(lam - reference) <= 8 * np.finfo(float).eps * scale
    assert largest == float(np.max(np.abs(M))) and asymmetry == 0.0


@pytest.mark.parametrize(
    ("M", "definite", "semidefinite"),
    [
        ([[2.0]], True, True),
        ([[0.0]], False, True),
        ([[-1e-3]], False, False),
        ([[1.0, 1.0], [1.0, 1.0]], False, True),  # singular: λ = 0, 2
        ([[1.0, 2.0], [2.0, 1.0]], False, False),  # λ = −1, 3
        ([[1e-8, 0.0], [0.0, 1e8]], True, True),  # badly scaled, still definite
        ([[-3.0, 0.5], [0.5, -2.0]], False, False),  # negative definite
    ],
)
def test_definite_and_semidefinite_are_decided_as_by_their_eigenvalues(
    M: list[list[float]], definite: bool, semidefinite: bool
) -> None:
    A = np.array(M)
    for check, expected in ((check_spd, definite), (check_psd, semidefinite)):
        if expected:
            check(A, agent="b1", name="H")
        else:
            with pytest.raises(InvalidMarketError, match="agent 'b1': H must be symmetric positive"):
                check(A, agent="b1", name="H")


def test_an_asymmetric_matrix_is_refused_by_its_asymmetry() -> None:
    with pytest.raises(InvalidMarketError, match=r"must be symmetric \(max \|M - Mᵀ\| = 0.5\)"):
        check_spd(np.array([[1.0, 0.5], [0.0, 1.0]]), agent="b1", name="R")


def _holds_bool(value: object) -> bool:
    """The reference: a walk of every entry, however deep."""
    if isinstance(value, (list, tuple)):
        return any(_holds_bool(v) for v in value)
    return isinstance(value, (bool, np.bool_))


_leaves = st.one_of(st.floats(allow_nan=False), st.integers(), st.booleans(), st.just(np.bool_(True)))


@settings(max_examples=400, deadline=None)
@given(value=st.recursive(_leaves, lambda inner: st.lists(inner, max_size=4) | st.tuples(inner, inner), max_leaves=12))
def test_a_boolean_is_found_at_any_depth_of_a_nested_list(value: object) -> None:
    """has_bool, which the boundary refuses booleans with (``numeric``), finds one wherever it is."""
    assert has_bool(value) == _holds_bool(value)
