"""Which terminal cost carries a day-ahead window's future best: the closed loop of
bench/closed_loop.py replayed offline (no service, no disturbances), one terminal at a time.

    .venv/bin/python bench/terminal_variants.py [--seeds 0,1,2]
    .venv/bin/python bench/terminal_variants.py --lambda-rules --seeds 0,1,2,3 --lookahead PT12H

``--lambda-rules`` keeps the exact cost-to-go and varies how its price λ̄ is chosen (:data:`RULES`),
on community (b) only, with an oracle (the optimum's own mean price) for scale.

Each community of bench/closed_loop.py (its scenario, seeded) is cleared day by day as the
service's day-ahead schedule does without disturbances: a window of the delivery day plus a
lookahead, from the state the previous window left, its delivery committed.  The window ends in

* ``stage`` — φ_i = Q_i, no lookahead (the paper's finite horizon: the `before` case);
* ``quadratic`` — x_eᵀP_i(λ̄)x_e, the priced DARE alone (before the linear term);
* ``exact`` — x_eᵀP_i(λ̄)x_e + 2q_iᵀx_e, the cost-to-go at λ̄ with its linear term (what the
  service does, docs/terminal-cost.md);
* ``periodic`` — the cost-to-go of the previous delivery's prices repeated day after day (a
  periodic Riccati recursion to convergence, aligned to the time of day at the window's end),

with λ̄ the previous delivery's mean price (the first window's own price, ``solver.window_price``,
for the first window, as the service does: docs/terminal-cost.md).  Printed: the rms price
difference to the perfect-foresight optimum (relative to its rms), the ratio stage / variant,
and the max price against the optimum's.  With the ``exact`` terminal the numbers are the
service's own (bench/closed_loop.py) to the printed digits.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

import closed_loop as cl
import numpy as np

import solver
from solver.clearing import solve_lq
from solver.lq import LQProblem, build
from solver.riccati import backward
from solver.terminal import cost_to_go, linear_term

PER_DAY = 96
VARIANTS = ("quadratic", "exact", "periodic")


def with_terminal(
    problem: LQProblem, variant: str, previous: np.ndarray | None, end: int, first: float = 0.0
) -> LQProblem:
    """The problem with each agent's terminal cost of ``variant`` (module docstring); ``first`` is
    λ̄ where there is no previous delivery."""
    if variant == "stage":
        return problem
    lam = first if previous is None else float(np.mean(previous))
    groups = []
    for g in problem.groups:
        P = cost_to_go(g.A, g.B, g.Q, g.R, g.H, lam)
        q = np.zeros_like(g.qT)
        if variant == "exact" or (variant == "periodic" and previous is None):
            q = linear_term(g.A, g.B, g.R, g.H, P, g.g[:, -1], lam)
        elif variant == "periodic":
            assert previous is not None
            k = end % PER_DAY
            prices = np.concatenate([previous[k:], previous[:k]])
            steady = replace(
                g,
                g=np.repeat(g.g[:, -1:, :], PER_DAY, axis=1),
                ubar=np.repeat(g.ubar[:, -1:, :], PER_DAY, axis=1),
                c0=np.zeros((g.k, PER_DAY)),
            )
            for _ in range(200):
                gains = backward(replace(steady, QT=P, qT=q), prices)
                P_next, q_next = gains.P[:, 0], gains.p[:, 0]
                moved = max(
                    float(np.max(np.abs(P_next - P))) / float(np.max(np.abs(P_next))),
                    float(np.max(np.abs(q_next - q))) / max(float(np.max(np.abs(q_next))), 1e-300),
                )
                P, q = P_next, q_next
                if moved <= 1e-11:
                    break
        groups.append(replace(g, QT=P, qT=q))
    return replace(problem, groups=tuple(groups))


def loop(s: cl.Scenario, variant: str, lookahead: int) -> np.ndarray:
    """The firm prices of the 7 days, each window cleared with ``variant`` and ``lookahead`` intervals."""
    x = np.array([b.initial for b in s.buildings], dtype=float)
    firm, previous = [], None
    for day in range(1, s.days + 1):
        lo = s.index(s.starts[day - 1])
        D = s.index(s.starts[day]) - lo
        market = cl.true_market(s, x, lo, lo + D + lookahead, forecast=True)  # = the truth: no disturbances
        first = solver.window_price(market).price if previous is None and variant != "stage" else 0.0
        problem = with_terminal(build(market), variant, previous, D + lookahead, first)
        r = solve_lq(problem, price_threshold=cl.LAMBDA_DAGGER)
        assert r.certificate.certified, f"day {day}: not certified"
        previous = np.asarray(r.prices[:D])
        firm.append(previous)
        x = np.array([o.states[D, 0] for o in r.agents])
    return np.concatenate(firm)


#: how λ̄ of the exact cost-to-go is chosen, for ``--lambda-rules`` (the first window: its own price)
RULES = ("previous", "expanding", "window", "tail", "stationary", "stationary_day", "oracle")


def stationary_price(s: cl.Scenario, lo: int, hi: int) -> float:
    """λ̄ where the buildings' priced steady inputs ū_i(λ̄) = W_i ū_i/(W_i + λ̄H_i), W_i = q_i b_i²/(1 − a_i)²
    + R_i, at the mean forecast ambient of lo … hi − 1, use the mean forecast supply: Σ_i H_i ū_i(λ̄)² = C̄
    (0 where the supply covers them at no price)."""
    theta = float(np.mean(s.ambient_forecast[lo:hi]))
    supply = float(np.mean(np.sum(s.pv_forecast[:, lo:hi], axis=0)))

    def demand(lam: float) -> float:
        total = 0.0
        for p in s.plants:
            ubar = (1 - p.a) * (p.setpoint - theta) / p.b
            w = p.q * p.b**2 / (1 - p.a) ** 2 + p.R
            total += p.H * (w * ubar / (w + lam * p.H)) ** 2
        return total

    if demand(0.0) <= supply:
        return 0.0
    low, high = 0.0, 1.0
    while demand(high) > supply:
        high *= 2
    for _ in range(100):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if demand(mid) > supply else (low, mid)
    return 0.5 * (low + high)


def rule_loop(s: cl.Scenario, rule: str, lookahead: int, oracle: float) -> tuple[np.ndarray, float]:
    """The firm prices of the day-ahead loop with the exact cost-to-go at λ̄ chosen by ``rule``
    (:data:`RULES`: the previous delivery's mean price, the mean of every firm price so far, the mean
    of the previous run's whole window, the fixed point λ̄ = the mean of the window's own lookahead
    prices at λ̄ (from the previous window's λ̄), the stationary market of the window or of the
    previous day, ``oracle`` every time), and the mean λ̄ used."""
    x = np.array([b.initial for b in s.buildings], dtype=float)
    firm: list[np.ndarray] = []
    window = np.zeros(0)
    used: list[float] = []
    for day in range(1, s.days + 1):
        lo = s.index(s.starts[day - 1])
        D = s.index(s.starts[day]) - lo
        market = cl.true_market(s, x, lo, lo + D + lookahead, forecast=True)
        if rule == "oracle":
            lam = oracle
        elif not firm:
            lam = solver.window_price(market).price
        elif rule == "previous":
            lam = float(np.mean(firm[-1]))
        elif rule == "expanding":
            lam = float(np.mean(np.concatenate(firm)))
        elif rule == "window":
            lam = float(np.mean(window))
        elif rule == "tail":
            lam = used[-1]
            for _ in range(30):
                at = with_terminal(build(market), "exact", np.array([lam]), D + lookahead)
                tail = solve_lq(at, price_threshold=cl.LAMBDA_DAGGER)
                moved, lam = lam, float(np.mean(np.asarray(tail.prices)[D:]))
                if abs(lam - moved) <= 1e-6 * max(1.0, moved):
                    break
        elif rule == "stationary":
            lam = stationary_price(s, lo, lo + D + lookahead)
        else:
            lam = stationary_price(s, lo - D, lo)
        used.append(lam)
        problem = with_terminal(build(market), "exact", np.array([lam]), D + lookahead)
        r = solve_lq(problem, price_threshold=cl.LAMBDA_DAGGER)
        assert r.certificate.certified, f"day {day}: not certified"
        window = np.asarray(r.prices)
        firm.append(window[:D])
        x = np.array([o.states[D, 0] for o in r.agents])
    return np.concatenate(firm), float(np.mean(used))


def lambda_rules(seeds: list[int], lookahead: str) -> None:
    """Community (b): stage / rule rms price difference for each λ̄ rule, PT12H by default."""
    L = cl.lookahead_intervals(lookahead)
    for seed in seeds:
        s = cl.make_scenario("b", 6, 7, seed, disturbed=False)
        opt = cl.optimum(s).prices[: s.compared]

        def rms(p: np.ndarray, opt: np.ndarray = opt) -> float:
            return math.sqrt(float(np.mean((p - opt) ** 2))) / math.sqrt(float(np.mean(opt**2)))

        stage = rms(loop(s, "stage", 0))
        cells = []
        for rule in RULES:
            p, lam = rule_loop(s, rule, L, float(np.mean(opt)))
            cells.append(f"{rule} {stage / rms(p):.2f}× (λ̄ {lam:.2f})")
        print(f"seed {seed}, community (b), {lookahead}: " + "; ".join(cells), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--lookahead", default="PT12H,PT24H")
    parser.add_argument(
        "--lambda-rules", action="store_true", help="community (b): λ̄ chosen by each of RULES (the first lookahead)"
    )
    args = parser.parse_args()
    if args.lambda_rules:
        lambda_rules([int(v) for v in args.seeds.split(",")], args.lookahead.split(",")[0])
        return
    lookaheads = [(t, cl.lookahead_intervals(t)) for t in args.lookahead.split(",")]
    for seed in (int(v) for v in args.seeds.split(",")):
        for com, n in (("a", 20), ("b", 6)):
            s = cl.make_scenario(com, n, 7, seed, disturbed=False)
            opt = cl.optimum(s).prices[: s.compared]

            def rms(p: np.ndarray, opt: np.ndarray = opt) -> float:
                return math.sqrt(float(np.mean((p - opt) ** 2))) / math.sqrt(float(np.mean(opt**2)))

            stage = rms(loop(s, "stage", 0))
            print(f"seed {seed}, community ({com}): stage {stage:.3f}")
            for text, L in lookaheads:
                cells = []
                for v in VARIANTS:
                    p = loop(s, v, L)
                    peak = 100 * (p.max() / opt.max() - 1)
                    cells.append(f"{v} {rms(p):.3f} ({stage / rms(p):.2f}×, max {peak:+.1f} %)")
                print(f"  {text}: " + "; ".join(cells), flush=True)


if __name__ == "__main__":
    main()
