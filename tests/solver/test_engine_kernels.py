"""The structure-of-arrays kernels and the time-blocked Hessian of solver.engine against today's
(issue 15) kernels kept in tests/solver/reference_kernels.py, and against finite differences."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solver import engine, kernels, warm_kernels
from solver.engine import dual
from solver.lq import Group, LQProblem, build
from tests.solver import reference_kernels as ref
from tests.solver.battery import battery_market
from tests.solver.markets import random_market


def _singular_q(problem: LQProblem) -> LQProblem:
    """The problem with a rank-one (singular, PSD) Q and Q_T for every agent (the kernels allow it)."""
    groups = []
    for g in problem.groups:
        v = np.ones((g.k, g.d))
        Q = 0.3 * np.einsum("ki,kj->kij", v, v)
        groups.append(replace(g, Q=Q, QT=Q.copy()))
    return replace(problem, groups=tuple(groups))


def _markets() -> list[tuple[str, LQProblem]]:
    shapes = ((3, 2), (2, 1), (1, 3), (4, 3), (2, 4), (5, 1))
    out: list[tuple[str, LQProblem]] = [
        ("mixed", build(random_market(0, n=9, N=11, shapes=shapes, supply_scale=0.3))),
        ("singular_q", _singular_q(build(random_market(1, n=6, N=9, shapes=shapes, supply_scale=0.3)))),
        ("one_interval", build(random_market(2, n=7, N=1, shapes=shapes, supply_scale=0.3))),
        ("tracking_mixed", build(battery_market("mixed", 3, n=10, N=20))),
        # a tracking agent's terminal cost-to-go has a linear term q_T ≠ 0 (p_T = q_T)
        ("tracking_cost_to_go", build(battery_market("mixed", 3, n=10, N=20).with_terminal_price(0.6))),
        ("long", build(battery_market("mixed", 4, n=5, N=288))),
    ]
    return out


MARKETS = _markets()


def _pairs(group: Group) -> tuple[engine._Data, ref.Data]:
    return engine._Data.of(group), ref.Data.of(group)


@pytest.mark.parametrize(("name", "problem"), MARKETS, ids=[n for n, _ in MARKETS])
def test_engine_kernels_match_the_reference_kernels(name: str, problem: LQProblem) -> None:
    """Backward sweep, rollout, resource use and Hessian agree with the reference to rounding."""
    T = problem.T
    lam = np.random.default_rng(7).uniform(0.0, 2.0, T)
    lam[::3] = 0.0
    for group in problem.groups:
        new, old = _pairs(group)
        G, Gr = engine._backward(new, lam), ref.backward(old, lam)
        np.testing.assert_allclose(G.value, Gr.value, rtol=1e-11, atol=1e-11 * float(np.max(np.abs(Gr.value))))
        np.testing.assert_allclose(np.moveaxis(G.K, -1, 1), Gr.K, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(np.moveaxis(G.Sinv, -1, 1), Gr.Sinv, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.moveaxis(G.Acl, -1, 1), Gr.Acl, rtol=1e-9, atol=1e-11)
        X, U = engine._rollout(new, G)
        Xr, Ur = ref.rollout(old, Gr)
        scale = max(1.0, float(np.max(np.abs(Xr))))
        np.testing.assert_allclose(np.moveaxis(X, -1, 1), Xr, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(np.moveaxis(U, -1, 1), Ur, rtol=0, atol=1e-10 * scale)
        h, W = engine._resource(new, U)
        hr, Wr = ref.resource(old, Ur)
        np.testing.assert_allclose(h, hr, rtol=1e-10, atol=1e-12)
        Mr = ref.hessian(old, Gr, Wr)
        for block in (1, 5, engine.HESSIAN_BLOCK, T):
            M = engine._hessian(new, G, W, block=block)
            np.testing.assert_allclose(M, Mr, rtol=0, atol=1e-11 * float(np.max(np.abs(Mr))))
            np.testing.assert_array_equal(M, M.T)


@pytest.mark.parametrize("N", [1, 5, 30])
def test_engine_blocked_hessian_matches_finite_differences(N: int) -> None:
    """∇²d = −2M with the time-blocked M, against central differences of ∇d = Σh − C."""
    market = battery_market("mixed", 11, n=6, N=N)
    dual = engine._Dual(build(market))
    lam = np.random.default_rng(N).uniform(0.1, 2.0, N)
    pt = dual.at(lam)
    dual.primal(pt)
    M = dual.hessian(pt)
    e = 1e-6
    eye = np.eye(N)
    fd = np.array(
        [(dual.primal(dual.at(lam + e * eye[s])) - dual.primal(dual.at(lam - e * eye[s]))) / (2 * e) for s in range(N)]
    )
    np.testing.assert_allclose(fd, -2.0 * M, atol=1e-6 * max(1.0, float(np.max(np.abs(M)))))


@pytest.mark.parametrize(("name", "problem"), MARKETS, ids=[n for n, _ in MARKETS])
def test_engine_compiled_kernels_match_the_numpy_kernels(name: str, problem: LQProblem) -> None:
    """The numba kernels (microclear[fast]) against the numpy ones, which stay the reference."""
    pytest.importorskip("numba")
    lam = np.random.default_rng(3).uniform(0.0, 2.0, problem.T)
    lam[1::4] = 0.0
    for group in problem.groups:
        D = engine._Data.of(group)
        G, Gc = engine._backward(D, lam), engine._backward_compiled(D, lam)
        np.testing.assert_allclose(Gc.value, G.value, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(G.value))))
        for a, b in ((Gc.K, G.K), (Gc.kff, G.kff), (Gc.Sinv, G.Sinv), (Gc.Acl, G.Acl)):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12 * max(1.0, float(np.max(np.abs(b)))))
        X, U = engine._rollout(D, G)
        Xc, Uc = engine._rollout_compiled(D, G)
        np.testing.assert_allclose(Xc, X, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(X)))))
        np.testing.assert_allclose(Uc, U, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(X)))))
        _, W = engine._resource(D, U)
        for block in (1, 5, engine.HESSIAN_BLOCK, problem.T):
            M = engine._hessian(D, G, W, block=block)
            Mc = engine._hessian_compiled(D, G, W, block=block)
            np.testing.assert_allclose(Mc, M, rtol=0, atol=1e-12 * float(np.max(np.abs(M))))


@pytest.mark.parametrize("kind", ["slack", "slack_stiff", "mixed"])
def test_engine_compiled_and_numpy_kernels_give_the_same_prices(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """solve_dual with either kernels: the same iterations and prices to 1e-12 (issue 15, point 7)."""
    pytest.importorskip("numba")
    monkeypatch.setattr(kernels, "KERNELS", "compiled")
    assert warm_kernels() is True
    problem = build(battery_market(kind, 5, n=12, N=30))
    monkeypatch.setattr(kernels, "KERNELS", "numpy")
    ref_sol = engine.solve_dual(problem)
    monkeypatch.setattr(kernels, "KERNELS", "compiled")
    sol = engine.solve_dual(problem)
    assert sol.iterations == ref_sol.iterations
    np.testing.assert_allclose(sol.prices, ref_sol.prices, rtol=0, atol=1e-12 * float(np.max(ref_sol.prices)))


def _assert_same_solution(
    got: engine.NewtonSolution, want: engine.NewtonSolution, *, prices: float, schedules: float
) -> None:
    """The same prices (to ``prices`` of the largest) and every agent's states and inputs, shape and
    values (to ``schedules`` of its largest state, or 1)."""
    np.testing.assert_allclose(got.prices, want.prices, rtol=0, atol=prices * float(np.max(want.prices)))
    for X, U, X1, U1 in zip(got.states, got.inputs, want.states, want.inputs, strict=True):
        assert X.shape == X1.shape and U.shape == U1.shape
        scale = max(1.0, float(np.max(np.abs(X1))))
        np.testing.assert_allclose(X, X1, rtol=0, atol=schedules * scale)
        np.testing.assert_allclose(U, U1, rtol=0, atol=schedules * scale)


def test_the_numpy_engine_pads_small_groups_together_and_the_answer_does_not_change(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """On the numpy kernels, small groups of different shapes are solved as one zero-padded batch
    (numpy's cost is per call there); prices and every agent's schedule, cut back to its own
    (d, m), are those of solving each group on its own."""
    monkeypatch.setattr(kernels, "KERNELS", "numpy")
    shapes = ((3, 2), (2, 1), (1, 1), (4, 3), (3, 3), (2, 4))
    problem = build(random_market(5, n=18, N=20, shapes=shapes, supply_scale=0.3))
    batches = engine._merged(problem.groups)
    assert len(batches) < len(problem.groups)
    assert sorted(g.k for _, members in batches for g in members) == sorted(g.k for g in problem.groups)
    padded = engine.solve_dual(problem)
    monkeypatch.setattr(dual, "_merged", lambda groups: [(g, [g]) for g in groups])
    alone = engine.solve_dual(problem)
    _assert_same_solution(padded, alone, prices=1e-10, schedules=1e-9)
    assert padded.stacked is not None
    for g, Xg, Ug in zip(problem.groups, *padded.stacked, strict=True):
        assert Xg.shape == (g.k, problem.T + 1, g.d) and Ug.shape == (g.k, problem.T, g.m)


def test_large_groups_are_not_padded_together() -> None:
    """Padding pays only where the per-call cost dominates: two groups of 400 agents stay apart."""
    problem = build(random_market(6, n=800, N=2, shapes=((6, 4), (1, 1))))
    assert [len(members) for _, members in engine._merged(problem.groups)] == [1, 1]


@pytest.mark.parametrize("shape", [(2, 1), (3, 2), (3, 3)])
def test_the_compiled_kernels_divide_by_zero_as_numpy_does(shape: tuple[int, int]) -> None:
    """A singular S_t (here R = H = 0 and B = 0) gives inf/nan in the gains on both paths, which the
    engine reports as ``non_finite``; numba's default error model raised ZeroDivisionError out of
    the kernel instead (the paper's market over N = 1500 reached it)."""
    pytest.importorskip("numba")
    (group,) = build(random_market(8, n=3, N=4, shapes=(shape,))).groups
    zero = replace(group, R=np.zeros_like(group.R), H=np.zeros_like(group.H), B=np.zeros_like(group.B))
    D = engine._Data.of(zero)
    lam = np.ones(4)
    with np.errstate(all="ignore"):
        compiled, reference = engine._backward_compiled(D, lam), engine._backward(D, lam)
    assert not np.all(np.isfinite(compiled.Sinv)) and not np.all(np.isfinite(reference.Sinv))


def test_compiled_blocks_padded_to_whole_lanes_change_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled kernels' blocks of 37 agents run as 40 (kernels.LANES): the 3 added agents have
    exactly zero gains, states, inputs, value and resource use, and the prices, iterations and every
    real agent's schedule are those of the unpadded blocks (to rounding: sums run in another order)."""
    pytest.importorskip("numba")
    monkeypatch.setattr(kernels, "KERNELS", "compiled")
    assert warm_kernels() is True
    problem = build(random_market(8, n=111, N=30, shapes=((6, 4), (3, 2), (2, 1)), supply_scale=0.3))
    assert [g.k for g in problem.groups] == [37, 37, 37]
    dual = engine._Dual(problem)
    assert [D.group.k for D in dual.data] == [40, 40, 40] and dual.agents == [37, 37, 37]
    padded = engine.solve_dual(problem)
    assert padded.stacked is not None  # what solver.equilibrium.assemble reads: the real agents only
    for g, Xg, Ug in zip(problem.groups, *padded.stacked, strict=True):
        assert Xg.shape == (g.k, problem.T + 1, g.d) and Ug.shape == (g.k, problem.T, g.m)
    pt = dual.at(padded.prices)
    dual.primal(pt)
    assert pt.X is not None and pt.U is not None and pt.W is not None
    for G, X, U, W in zip(pt.gains, pt.X, pt.U, pt.W, strict=True):
        for part in (G.K, G.kff, G.value, X, U, W):
            assert not np.any(part[..., 37:])
    monkeypatch.setattr(kernels, "LANES", 1)
    assert [D.group.k for D in engine._Dual(problem).data] == [37, 37, 37]
    alone = engine.solve_dual(problem)
    assert padded.iterations == alone.iterations
    _assert_same_solution(padded, alone, prices=1e-12, schedules=1e-12)


@pytest.mark.parametrize(("k", "padded"), [(1, 1), (7, 7), (8, 8), (15, 16), (33, 33), (37, 40), (300, 304)])
def test_blocks_are_padded_only_where_that_adds_at_most_an_eighth(k: int, padded: int) -> None:
    """A block of k agents grows to a multiple of 8 only if that adds at most k/8 agents (a small
    block would multiply its work); the added agents come last, with index −1 and R = I."""
    group = build(random_market(3, n=k, N=4)).groups[0]
    grown = engine._with_lanes(group, 8)
    assert grown.k == padded
    np.testing.assert_array_equal(grown.index[:k], group.index)
    assert np.all(grown.index[k:] == -1)
    np.testing.assert_array_equal(grown.R[k:], np.broadcast_to(np.eye(group.m), (padded - k, group.m, group.m)))
    for name in ("A", "B", "Q", "QT", "H", "x0", "g", "ubar", "c0"):
        assert not np.any(getattr(grown, name)[k:])


def _compiled_signatures() -> dict[str, int]:
    """How many signatures each numba dispatcher of the engine's and the certificate's kernels holds."""
    from solver import _compiled, _compiled_certificate

    return {
        f"{module.__name__}.{name}": len(fn.signatures)
        for module in (_compiled, _compiled_certificate)
        for name, fn in vars(module).items()
        if hasattr(fn, "signatures") and hasattr(fn, "py_func")
    }


def test_no_clearing_compiles_a_kernel_signature_the_warm_up_did_not(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled kernels are warmed when a worker starts and never compiled on a request's clock
    (issue 15, point 7).  numba types a read-only array apart from a writeable one: δ_max on a
    market with a one-agent group passed its Q_i = δ·I as a read-only broadcast view, and each
    fresh install compiled backward and respond anew (~25 s) inside the first δ_max.  Every path
    here (clear, both δ_max searches, certify with frozen prices; one-agent groups, m ≤ 2 and m ≥ 3)
    runs on the warmed signatures."""
    import solver
    from solver.shaping import _uniform_q_price
    from tests.solver.markets import ill_conditioned_agent

    pytest.importorskip("numba")
    monkeypatch.setattr(kernels, "KERNELS", "auto")
    assert warm_kernels()
    warmed = _compiled_signatures()
    single = ill_conditioned_agent(0)  # one agent, m = 3
    mixed = random_market(2, n=3, N=8, shapes=((3, 2), (2, 1), (4, 3)))  # three one-agent groups
    for market in (single, mixed):
        result = solver.clear(market)
        frozen = np.array(result.prices)
        frozen.setflags(write=False)
        assert solver.certify(market, frozen).certified
        lam_bar = _uniform_q_price(market, None)
        for delta in (0.3, 0.6):
            assert lam_bar(delta) >= 0.0
        capped = replace(market, price_threshold=0.5 * result.max_price)
        for method in ("bisection", "regula-falsi"):
            solver.delta_max(capped, method=method)
    assert _compiled_signatures() == warmed


@pytest.mark.parametrize(
    "subscripts, shapes",
    [
        ("jik,jlk->ilk", ((3, 2, 37), (3, 3, 37))),  # B'P
        ("ijk,jlk->ilk", ((4, 4, 5), (4, 6, 5))),
        ("ijk,jk->ik", ((2, 2, 113), (2, 113))),
        ("ik,ik->k", ((6, 40), (6, 40))),
        ("tjik,tjk->tik", ((7, 2, 3, 9), (7, 2, 9))),
        ("ik,ijk,jk->k", ((3, 11), (3, 3, 11), (3, 11))),
    ],
)
def test_the_kernels_einsum_is_numpys_bit_for_bit(subscripts: str, shapes: tuple[tuple[int, ...], ...]) -> None:
    """engine.einsum (numpy's C einsum, without np.einsum's wrapper) gives np.einsum's results exactly,
    into a fresh array and into ``out=`` (a strided view included), on the kernels' subscripts."""
    rng = np.random.default_rng(len(subscripts))
    operands = [rng.standard_normal(s) for s in shapes]
    expected = np.einsum(subscripts, *operands)
    assert np.array_equal(engine.einsum(subscripts, *operands), expected)
    out = np.empty((*expected.shape, 2))[..., 0]  # a strided, non-contiguous target
    engine.einsum(subscripts, *operands, out=out)
    assert np.array_equal(out, expected)
