"""The seam between the service and the solver: frozen, versioned values, never hand-spelled dicts.

Everything a job needs crosses this module as one of these models, and only here do
service values become ``solver`` objects (and solver errors become HTTP problems):

* :class:`JobInputs` — what both job kinds solve: the community's horizon N and threshold
  λ†, and each agent's A, B, H, R, x(0), submitted preference (q or Q) and forecast a_i(t).
  ``to_market()`` is the market with the submitted preferences; ``fingerprint()`` hashes
  what δ_max depends on (everything but the preferences).
* :class:`ShapingCap` — the shaping cap δ_max in force for a clearing.
* :class:`Snapshot` — the exact input of a clearing run: the inputs, the cap, the
  preference each agent is solved with (at most δ_max), the engine and package versions.
  A run stores one from submission on (queued, running, failed or succeeded alike), so
  ``GET /clearings/{id}/snapshot`` has one schema; ``to_market()`` / ``solve()`` replay it.
* :class:`ClearingOutcome` / :class:`ShapingOutcome` — what a job records, built from the
  solver's ``ClearingResult`` / ``ShapingResult`` by ``ClearingOutcome.from_result`` and
  :func:`shaping_outcome`.  The models a client reads back (``AgentResult``,
  ``ShapingOutcome`` and its parts) are the client's own (``microclear_client.models.results``),
  so the wire models load without numpy.

Names: ``price_threshold`` is λ† (currency/kWh); ``delta_max`` and ``shaping_cap`` are
about δ_max (the units of q); ``q_norm_*`` is always ‖Q_i‖₂ (= q for Q = q·I).

Prices: ``ClearingOutcome.prices[t]`` is λ*_t ≥ 0, the multiplier of Σ_i h_i(u_i(t)) ≤ C(t),
in currency per kWh (the solver's sign convention, unchanged).
"""

from microclear_client.models.results import (
    SCHEMA_VERSION,
    UNREACHABLE,
    AgentResult,
    BisectionOptions,
    ShapingOutcome,
    ShapingVerification,
    Unreachable,
    VerifiedPoints,
    canonical_json,
    sha256_of,
)
from service.bridge._common import PACKAGES, Matrix, ProgressFn, q_norm
from service.bridge.agents import (
    DerivedBuilding,
    derive_battery,
    derive_building,
    derive_ev,
    derive_heat_pump,
    validate_agent,
)
from service.bridge.budgets import Budget
from service.bridge.errors import JobCancelledError, problem_from_solver_error
from service.bridge.inputs import (
    AgentInput,
    CommunityInput,
    Dynamics,
    ForecastUsed,
    GridInput,
    JobInputs,
    Tracking,
    battery_over,
    heat_pump_over,
    heat_pump_tracking,
)
from service.bridge.outcomes import (
    CertificateVerdict,
    ClearingOutcome,
    GridOutcome,
    OverThresholdInterval,
    SolverReport,
    problem_uncertified,
    shaping_outcome,
)
from service.bridge.payloads import ClearPayload, DeltaMaxPayload
from service.bridge.snapshot import ShapingCap, Snapshot, SolvedPreference, package_versions, require_optimal

__all__ = [
    "PACKAGES",
    "SCHEMA_VERSION",
    "UNREACHABLE",
    "AgentInput",
    "AgentResult",
    "BisectionOptions",
    "Budget",
    "CertificateVerdict",
    "ClearPayload",
    "ClearingOutcome",
    "CommunityInput",
    "DeltaMaxPayload",
    "DerivedBuilding",
    "Dynamics",
    "ForecastUsed",
    "GridInput",
    "GridOutcome",
    "JobCancelledError",
    "JobInputs",
    "Matrix",
    "OverThresholdInterval",
    "ProgressFn",
    "ShapingCap",
    "ShapingOutcome",
    "ShapingVerification",
    "Snapshot",
    "SolvedPreference",
    "SolverReport",
    "Tracking",
    "Unreachable",
    "VerifiedPoints",
    "battery_over",
    "canonical_json",
    "derive_battery",
    "derive_building",
    "derive_ev",
    "derive_heat_pump",
    "heat_pump_over",
    "heat_pump_tracking",
    "package_versions",
    "problem_from_solver_error",
    "problem_uncertified",
    "q_norm",
    "require_optimal",
    "sha256_of",
    "shaping_outcome",
    "validate_agent",
]
