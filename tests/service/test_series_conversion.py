"""Putting an upload at another resolution on the community's grid (service.domain.series.to_grid,
issue 35): an amount is split or summed, a level held or averaged, and either way the energy (the
sum of amounts, the time integral of a level) is what was uploaded."""

from __future__ import annotations

from datetime import timedelta

import pytest
from hypothesis import given
from hypothesis import strategies as st

import service.timegrid as timegrid
from service.domain import series
from service.problems import ProblemError

Q = timedelta(minutes=15)
values = st.lists(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False), min_size=1, max_size=24)


@given(values, st.sampled_from([2, 3, 4, 8]))
def test_a_coarser_amount_is_split_and_a_coarser_level_held_keeping_the_energy(v: list[float], k: int) -> None:
    split, conv = series.to_grid(v, kind="energy", own=k * Q, step=Q)
    assert conv == {"resolution": timegrid.format_resolution(k * Q), "values": len(v), "rule": "split"}
    assert len(split) == k * len(v) and sum(split) == pytest.approx(sum(v), abs=1e-9 * (1 + sum(map(abs, v))))
    held, conv = series.to_grid(v, kind="level", own=k * Q, step=Q)
    assert conv is not None and conv["rule"] == "hold"
    assert held == [x for x in v for _ in range(k)]


@given(values, st.sampled_from([3, 5]))
def test_finer_amounts_are_summed_and_finer_levels_averaged(v: list[float], k: int) -> None:
    v = v * k  # a multiple of k values
    fine = Q // k
    summed, conv = series.to_grid(v, kind="energy", own=fine, step=Q)
    assert conv is not None and conv["rule"] == "sum" and len(summed) == len(v) // k
    assert sum(summed) == pytest.approx(sum(v), abs=1e-9 * (1 + sum(map(abs, v))))
    averaged, conv = series.to_grid(v, kind="level", own=fine, step=Q)
    assert conv is not None and conv["rule"] == "average"
    for j, a in enumerate(averaged):
        group = v[j * k : (j + 1) * k]
        assert min(group) - 1e-9 <= a <= max(group) + 1e-9


def test_the_same_resolution_is_no_conversion_and_an_incomplete_interval_is_refused() -> None:
    assert series.to_grid([1.0, 2.0], kind="energy", own=Q, step=Q) == ([1.0, 2.0], None)
    with pytest.raises(ProblemError) as info:
        series.to_grid([1.0] * 4, kind="level", own=Q // 3, step=Q)
    assert info.value.status == 422 and info.value.extra["rule"] == "incomplete-interval"
    assert series.kind_of("Wh") == "energy" and series.kind_of("kW") == "level" and series.kind_of("°C") == "level"
