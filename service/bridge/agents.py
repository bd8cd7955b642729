"""Agents checked, and buildings' matrices derived, with the solver's own rules."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field

import solver
from service.bridge.errors import problem_from_solver_error
from service.bridge.inputs import COP_RATED_AT_C, Dynamics, Tracking, battery_over, ev_over, heat_pump_over


def validate_agent(fields: dict[str, Any], *, horizon: int) -> float:
    """Check an agent's matrices with the solver's rules (shape, symmetry, definiteness); ‖Q‖₂.

    ``fields`` has ``name, A, B, H, R, x0`` and one of ``q`` / ``Q``; a 422 names the field.
    """
    try:
        agent = solver.Agent(
            name=fields["name"],
            A=fields["A"],
            B=fields["B"],
            H=fields["H"],
            R=fields["R"],
            Q=fields["q"] if fields.get("q") is not None else fields["Q"],
            x0=fields["x0"],
            supply=np.ones(horizon),
        )
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None
    return agent.q_norm


class DerivedBuilding(Dynamics):
    """A building's matrices, comfort weight q and tracking terms, from ``solver.building_from_dict``."""

    q: float = Field(description="the comfort weight, Q = q·I (currency/°C²)")
    tracking: Tracking


def derive_building(name: str, spec: dict[str, Any], *, horizon: int, interval_minutes: int) -> DerivedBuilding:
    """A building's A, B, H, R, x(0), q and tracking terms (the first-order TCL of
    ``solver/microgrid.py``) over the community's N intervals of ``interval_minutes``.

    ``spec`` holds the ``BuildingSpec`` fields; ``supply_kwh`` is checked for its length
    and sign only (the matrices do not depend on it: it becomes a forecast).
    """
    description = {k: v for k, v in spec.items() if v is not None} | {"interval_minutes": interval_minutes}
    try:
        agent = solver.building_from_dict(name, description, horizon=horizon)
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None
    assert agent.x_ref is not None and agent.offset is not None and agent.q is not None
    return DerivedBuilding(
        A=agent.A.tolist(),
        B=agent.B.tolist(),
        H=agent.H.tolist(),
        R=agent.R.tolist(),
        x0=agent.x0.tolist(),
        q=float(agent.q),
        tracking=Tracking(x_ref=agent.x_ref.tolist(), offset=agent.offset.tolist()),
    )


class DerivedBattery(Dynamics):
    """A device's matrices and its weight q (Q = q·I): a battery's on its state of charge
    (currency/kWh² per interval), a heat pump's on its comfort (currency/°C² per interval)."""

    q: float = Field(description="the weight of the state around its target, Q = q·I")


def derive_heat_pump(name: str, spec: dict[str, Any], *, horizon: int, interval_minutes: int) -> DerivedBattery:
    """A heat pump's A, B, H, R, x(0) (the indoor temperature now) and q (its comfort weight), as stored
    for the agent; its ambient, COP, bounds and offset are derived again for each window
    (:func:`heat_pump_over`)."""
    agent = heat_pump_over(name, spec, horizon=horizon, interval_minutes=interval_minutes, ambient_c=COP_RATED_AT_C)
    return _as_stored(agent)


def derive_battery(name: str, spec: dict[str, Any], *, horizon: int, interval_minutes: int) -> DerivedBattery:
    """A battery's A, B, H, R, x(0) (its state of charge now) and q, as stored for the agent; its bounds and
    linear terms are derived again for each window it is cleared in (:func:`battery_over`)."""
    agent = battery_over(name, spec, horizon=horizon, interval_minutes=interval_minutes)
    return _as_stored(agent)


def derive_ev(name: str, spec: dict[str, Any], *, horizon: int, interval_minutes: int) -> DerivedBattery:
    """An EV's A, B, H, R, x(0) and q (its weight of the state of charge) as stored for the agent: one
    state, the car away; each window derives its matrices and bounds again from its sessions
    (:func:`ev_over`)."""
    agent = ev_over(name, spec, sessions=[], horizon=horizon, interval_minutes=interval_minutes)
    return _as_stored(agent)


def _as_stored(agent: solver.Agent) -> DerivedBattery:
    """A device agent's matrices, x(0) and q as an agent row stores them."""
    return DerivedBattery(
        A=agent.A.tolist(),
        B=agent.B.tolist(),
        H=agent.H.tolist(),
        R=agent.R.tolist(),
        x0=agent.x0.tolist(),
        q=agent.q_norm,
    )
