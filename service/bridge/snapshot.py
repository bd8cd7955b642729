"""The shaping cap in force, and a clearing run's exact input (its snapshot)."""

from __future__ import annotations

import functools
import platform
from importlib import metadata
from typing import Any, Literal

import numpy as np
from pydantic import Field

import solver
from microclear_client.enums import ShapingMethod
from microclear_client.models.results import SCHEMA_VERSION, UNREACHABLE, Unreachable, sha256_of
from microclear_client.models.results import Frozen as _Frozen
from service.bridge._common import PACKAGES, Matrix, q_norm
from service.bridge.inputs import AgentInput, JobInputs


class ShapingCap(_Frozen):
    """The shaping cap δ_max in force: no agent is solved with ‖Q_i‖₂ above ``delta_max``
    (None: not needed — the grid's unlimited import at π_t ≤ λ† bounds every price)."""

    delta_max: float | None = Field(description="δ_max, the cap on ‖Q_i‖₂ (the units of q); None: not needed")
    method: ShapingMethod
    fingerprint: str = Field(description="JobInputs.fingerprint() of the inputs δ_max was computed from")
    recomputed: bool = Field(default=False, description="the worker recomputed it for this run (inputs changed)")
    unreachable: Unreachable = Field(default="refuse", description=UNREACHABLE)

    def is_stale_for(self, inputs: JobInputs) -> bool:
        return self.fingerprint != inputs.fingerprint()


class SolvedPreference(_Frozen):
    """The preference an agent is solved with: its own, or scaled down to the cap δ_max."""

    agent_id: int
    name: str
    q_norm_submitted: float = Field(description="‖Q_i‖₂ as submitted")
    q_norm_solved: float = Field(description="‖Q_i‖₂ solved with: min(submitted, δ_max)")
    capped_by_shaping: bool = Field(description="q_norm_submitted > δ_max")
    q: float | None = Field(description="Q = q·I solved with, or None for a matrix")
    Q: Matrix | None = Field(description="Q solved with (scaled to ‖Q‖₂ = δ_max when capped)")

    @classmethod
    def of(cls, agent: AgentInput, cap: ShapingCap | None) -> SolvedPreference:
        submitted = agent.q_norm
        q, Q, capped = agent.q, agent.Q, False
        if cap is not None and cap.delta_max is not None and not solver.check_cap(cap.delta_max, q=submitted).accepted:
            capped = True
            if q is not None:
                q = cap.delta_max
            else:
                scaled = np.asarray(Q, dtype=float) * (cap.delta_max / submitted)
                # rounding can leave ‖Q‖₂ an ulp or two above δ_max: step the scale down until it is not
                factor = 1.0
                for _ in range(64):
                    if q_norm(None, (scaled * factor).tolist()) <= cap.delta_max:
                        break
                    factor *= 1.0 - 2.0**-52
                Q = (scaled * factor).tolist()
        return cls(
            agent_id=agent.id,
            name=agent.name,
            q_norm_submitted=submitted,
            q_norm_solved=q_norm(q, Q),
            capped_by_shaping=capped,
            q=q,
            Q=Q if q is None else None,
        )


@functools.cache
def _installed_versions() -> tuple[tuple[str, str], ...]:
    # importlib.metadata scans sys.path on every call; the versions do not change while the process runs
    out = [("python", platform.python_version())]
    for name in PACKAGES:
        try:
            out.append((name, metadata.version(name)))
        except metadata.PackageNotFoundError:
            out.append((name, "unknown"))
    return tuple(out)


def package_versions() -> dict[str, str]:
    """The Python and package versions a snapshot records (read once per process)."""
    return dict(_installed_versions())


class Snapshot(_Frozen):
    """The exact input of a clearing run: re-solving it alone reproduces the run's prices."""

    schema_version: Literal[3] = Field(default=SCHEMA_VERSION, description="the stored schema's version")
    inputs: JobInputs
    shaping_cap: ShapingCap | None = Field(description="the cap δ_max in force, None without one")
    preferences: list[SolvedPreference] = Field(description="per agent, in the order of inputs.agents")
    engine: str = Field(description="the solver engine (solver.ENGINES)")
    packages: dict[str, str]

    @classmethod
    def build(cls, inputs: JobInputs, cap: ShapingCap | None, *, engine: str | None) -> Snapshot:
        """``inputs`` with ``cap`` applied: an agent above δ_max is solved at it (q = δ_max,
        or Q scaled to ‖Q‖₂ = δ_max)."""
        return cls(
            inputs=inputs,
            shaping_cap=cap,
            preferences=[SolvedPreference.of(a, cap) for a in inputs.agents],
            # a device's bounds need the interior engine; the paper's markets the Newton engine
            engine=inputs.engine_for(engine) or solver.ENGINES[0],
            packages=package_versions(),
        )

    def same_clearing(self) -> str:
        """SHA-256 of what the clearing solves, without when it was asked (``inputs.as_of``): two
        requests with equal keys would clear to the same prices, so the second joins the first."""
        return self.same_clearing_of(self.model_dump(mode="json"))

    @staticmethod
    def same_clearing_of(document: dict[str, Any]) -> str:
        """:meth:`same_clearing` of a snapshot's JSON document (``model_dump(mode="json")``), which it
        leaves unchanged."""
        inputs = {k: v for k, v in document["inputs"].items() if k not in ("as_of", "initial_prices")}
        return sha256_of({**document, "inputs": inputs})

    def with_cap(self, cap: ShapingCap) -> Snapshot:
        """The same inputs under another cap (a recomputed δ_max)."""
        return Snapshot.build(self.inputs, cap, engine=self.engine)

    def to_market(self) -> solver.Market:
        """The market with the preferences solved with."""
        c = self.inputs.community
        agents = tuple(
            a.to_solver(p.q if p.q is not None else p.Q, interval_minutes=c.interval_minutes, horizon=c.horizon)
            for a, p in zip(self.inputs.agents, self.preferences, strict=True)
        )
        grid = self.inputs.grid
        return solver.Market(
            agents=agents,
            horizon=self.inputs.community.horizon,
            price_threshold=self.inputs.community.price_threshold,
            grid=None if grid is None else grid.to_solver(),
            terminal_price=self.inputs.community.solver_terminal_price,
        )

    def solve(self, *, time_limit: float | None = None) -> solver.ClearingResult:
        """Clear the market this snapshot describes, within ``time_limit`` seconds of wall time.

        Over the limit, or not optimal: ``solver.NumericalError`` with the status
        (``time_limit``, ``iteration_limit``, …); nothing non-optimal becomes a price.  A window
        whose λ̄ is its own mean price and not found yet finds it first (:meth:`JobInputs.with_window_price`).
        """
        hint = self.inputs.initial_prices
        market = self.to_market()
        if self.inputs.community.own_window_price and self.inputs.community.terminal_price is None:
            priced = self.inputs.with_window_price(engine=self.engine, time_limit=time_limit)
            market = market.with_terminal_price(priced.community.terminal_price)
        return require_optimal(solver.clear(market, engine=self.engine, time_limit=time_limit, initial_prices=hint))


def require_optimal(result: solver.ClearingResult) -> solver.ClearingResult:
    """``result`` if the solver reported an optimal, finite result; else ``NumericalError``."""
    status = result.solver.status
    if status != "optimal":
        raise solver.NumericalError(f"the solver ended with status '{status}', not 'optimal'", status=status)
    if not np.all(np.isfinite(np.asarray(result.prices, dtype=float))):
        raise solver.NumericalError("the solver returned non-finite prices", status="non_finite")
    return result
