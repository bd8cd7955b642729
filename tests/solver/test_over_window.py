"""An agent carried to another window (solver.Agent.over_window): the agent its window's data and
its own validated matrices make, as if built anew, with the window's data checked as Agent checks it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solver import Agent, InvalidMarketError

FIELDS: tuple[str, ...] = ("A", "B", "H", "R", "Q", "x0", "supply", "x_ref", "offset", "g", "input_cost")
FIELDS += ("u_min", "u_max", "x_min", "x_max", "q")


def _agent(**fields: Any) -> Agent:
    """An Agent from lists and numbers, as a researcher writes it."""
    return Agent(**fields)


def _same(a: Agent, b: Agent) -> None:
    """Every field equal (arrays to the bit, read-only alike), and the name."""
    assert a.name == b.name
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
            assert x.tobytes() == y.tobytes() and x.flags.writeable == y.flags.writeable
        else:
            assert x == y, f


finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    d=st.integers(1, 3),
    horizon=st.integers(1, 8),
    tracking=st.booleans(),
    scalar_q=st.booleans(),
    data=st.data(),
)
def test_an_agent_over_another_window_is_the_agent_built_anew(
    d: int, horizon: int, tracking: bool, scalar_q: bool, data: st.DataObject
) -> None:
    def vector(size: int) -> list[float]:
        return data.draw(st.lists(finite, min_size=size, max_size=size))

    matrices: dict[str, Any] = {
        "A": (0.5 * np.eye(d)).tolist(),
        "B": np.ones((d, 1)).tolist(),
        "H": [[1.0]],
        "R": [[0.3]],
        "Q": 0.7 if scalar_q else (1.5 * np.eye(d)).tolist(),
    }

    def window() -> dict[str, Any]:
        w: dict[str, Any] = {"x0": vector(d), "supply": vector(horizon)}
        if tracking:
            w["x_ref"] = vector(d)
            w["offset"] = [vector(d) for _ in range(horizon)]
        return w

    first, second = window(), window()
    agent = _agent(name="b", **matrices, **first)
    _same(agent.over_window(**second), _agent(name="b", **matrices, **second))
    _same(agent.over_window(**first), agent)  # the agent itself again, and itself unchanged


@pytest.mark.parametrize(
    "window,field,rule",
    [
        ({"x0": [1.0, 2.0], "supply": [1.0]}, "x0", "shape"),
        ({"x0": [1.0], "supply": [1.0, float("nan")]}, "supply", "finite"),
        ({"x0": [True], "supply": [1.0]}, "x0", "numeric"),
        ({"x0": [1.0], "supply": []}, "supply", "shape"),
        ({"x0": [1.0], "supply": [1.0], "x_ref": [1.0, 2.0]}, "x_ref", "shape"),
        ({"x0": [1.0], "supply": [1.0], "offset": [[1.0, 2.0]]}, "offset", "shape"),
    ],
)
def test_the_new_windows_data_is_checked_as_agent_checks_it(window: dict[str, Any], field: str, rule: str) -> None:
    agent = _agent(name="b", A=[[0.5]], B=[[1.0]], H=[[1.0]], R=[[0.3]], Q=0.7, x0=[0.0], supply=[1.0])
    with pytest.raises(InvalidMarketError) as carried:
        agent.over_window(**window)
    with pytest.raises(InvalidMarketError) as anew:
        _agent(name="b", A=[[0.5]], B=[[1.0]], H=[[1.0]], R=[[0.3]], Q=0.7, **window)
    assert (carried.value.field, carried.value.rule) == (anew.value.field, anew.value.rule) == (field, rule)
    assert str(carried.value) == str(anew.value)


def test_a_device_agent_is_built_anew_for_each_window() -> None:
    battery = _agent(name="bat", A=[[1.0]], B=[[1.0]], H=[[1.0]], R=[[0.1]], Q=0.1, x0=[1.0], supply=[0.0], u_max=[2.0])
    with pytest.raises(InvalidMarketError) as err:
        battery.over_window(x0=[2.0], supply=[0.0])
    assert (err.value.agent, err.value.rule) == ("bat", "device")
