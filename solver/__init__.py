"""microclear's solver: competitive equilibrium and social shaping for dynamic multi-agent markets.

Pure numerics (numpy, scipy, cvxpy, Clarabel) after Salehi, Chen, Ratnam, Petersen and Shi,
"Competitive Equilibrium for Dynamic Multi-Agent Systems: Social Shaping and Price
Trajectories".  The public surface is exactly ``__all__``.

Prices: ``ClearingResult.prices[t]`` is λ*_t ≥ 0, the multiplier of the balance constraint
Σ_i e_i(t) = 0 (equivalently of Σ_i h_i(u_i(t)) ≤ C(t), or ≤ C(t) + g_t − y_t with a
:class:`GridConnection`), in currency per unit of resource.  Trades, payments and the grid
exchange follow the sign conventions written once in :mod:`solver.result`.
"""

from .affordability import CAUSES, OverThreshold
from .allocator import retain_freed_memory
from .certificate import certify, warm_kernels
from .clearing import ENGINES, aligned_prices
from .cost import CostEstimate, estimate_cost
from .devices import battery_agent, ev_agent, ev_session_agent, heat_pump_agent
from .dispatch import clear
from .errors import InfeasibleError, InvalidMarketError, NumericalError, SolverError, ThresholdUnreachableError
from .grid import GridConnection
from .microgrid import SyntheticDays, building_agent, building_from_dict, synthetic_days
from .model import Agent, Market
from .outcomes import CapCheck, RollingResult, ShapingResult, Verification, VerifiedOn
from .result import (
    CERT_TOL,
    AgentOutcome,
    Certificate,
    ClearingResult,
    EquilibriumCheck,
    GridExchange,
    KKTResiduals,
    SolverInfo,
)
from .riccati import best_response
from .rolling import simulate_rolling
from .scenario import ScenarioGrid, load_market, market_from_dict, resolve_series, scenario_grid
from .shaping import BOX_SAMPLES, METHODS, SCAN_POINTS, check_cap, corner_check, delta_max, planned_clearings
from .window_price import WindowPrice, window_price

__all__ = [
    "BOX_SAMPLES",
    "CAUSES",
    "CERT_TOL",
    "ENGINES",
    "METHODS",
    "SCAN_POINTS",
    "Agent",
    "AgentOutcome",
    "CapCheck",
    "Certificate",
    "ClearingResult",
    "CostEstimate",
    "EquilibriumCheck",
    "GridConnection",
    "GridExchange",
    "InfeasibleError",
    "InvalidMarketError",
    "KKTResiduals",
    "Market",
    "NumericalError",
    "OverThreshold",
    "RollingResult",
    "ScenarioGrid",
    "ShapingResult",
    "SolverError",
    "SolverInfo",
    "SyntheticDays",
    "ThresholdUnreachableError",
    "Verification",
    "VerifiedOn",
    "WindowPrice",
    "aligned_prices",
    "battery_agent",
    "best_response",
    "building_agent",
    "building_from_dict",
    "certify",
    "check_cap",
    "clear",
    "corner_check",
    "delta_max",
    "estimate_cost",
    "ev_agent",
    "ev_session_agent",
    "heat_pump_agent",
    "load_market",
    "market_from_dict",
    "planned_clearings",
    "resolve_series",
    "retain_freed_memory",
    "scenario_grid",
    "simulate_rolling",
    "synthetic_days",
    "warm_kernels",
    "window_price",
]
