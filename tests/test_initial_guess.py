"""The iterative solves' initial guess (ImplicitEuler initial_guess, kernels/corotated.py extrapolate_guess,
warpsoft.solvers.initial_guess / kernels/guess_projection.py for "projection").

Independent truths: polynomial extrapolation is exact on polynomials of its degree; the
projection reproduces any combination of the solutions it keeps and equals the Galerkin
solution computed in numpy from them (a second formulation); the guess must not change the
solution beyond the solve's tolerance; on smooth motion a better guess cannot need more
iterations than starting from zero."""
import math

import numpy as np
import pytest
import warp as wp

import warpsoft as ws
from warpsoft.solvers import FusedCG, ProjectionGuess, ScipyCG
from warpsoft.solvers.initial_guess import INITIAL_GUESSES

from _systems import beam


@pytest.mark.parametrize("guess", ["zero", "previous", "linear", "quadratic"])
def test_extrapolation_is_exact_on_polynomials_of_its_degree_and_uses_only_the_history_it_has(device, guess):
    """s_k = a + b k + c k^2 per entry (c = 0 for linear, b = c = 0 for previous), s_k the solution
    of the k-th step since reset_history (s_0: the one left from before it): the guess for step
    k + 1 from s_k, s_{k-1}, s_{k-2} is s_{k+1}; with fewer than three solutions since the reset
    it takes the lower degrees (s_k alone, then the line)."""
    sim = ws.Simulator(beam(), dt=0.01, device=device, linear_solver=FusedCG(guess=guess))
    s, m = sim.solver, sim.model
    order = INITIAL_GUESSES[guess]
    rng = np.random.default_rng(7)
    a, b, c = (rng.standard_normal((m.num_nodes, 3)) for _ in range(3))
    b, c = (b if order >= 2 else 0 * b), (c if order >= 3 else 0 * c)
    seq = lambda k: a + b * k + c * k * k
    s.reset_history()
    s.dv.assign(seq(0).astype(m.np_dtype))
    for k in range(5):  # k steps since the reset; dv holds s_k
        wp.launch(m.kernels["extrapolate_guess"], m.num_nodes, device=m.device,
                  inputs=[s.dv, s.dv_1, s.dv_2, order, s.step_counter])
        degree = max(min(order, k, 3), 1) - 1  # the solutions of this trajectory it may use
        expect = {0: seq(k), 1: 2 * seq(k) - seq(k - 1), 2: 3 * seq(k) - 3 * seq(k - 1) + seq(k - 2)}[degree]
        if order == 0:
            expect = np.zeros_like(a)
        np.testing.assert_allclose(s.dv.numpy(), expect, rtol=1e-12, atol=1e-12 * np.abs(expect).max())
        if k >= 3 or order == 0:
            np.testing.assert_allclose(s.dv.numpy(), seq(k + 1) if order else 0 * a, rtol=1e-10, atol=1e-10)
        s.dv.assign(seq(k + 1).astype(m.np_dtype))  # the step's solve overwrites the guess with s_{k+1}
        wp.launch(m.kernels["advance_step"], 1, device=m.device, inputs=[s.step_counter])
    assert int(s.step_counter.numpy()[1]) == 5  # counted on (the extrapolation reads at most 3)


def test_guesses_reach_the_same_solution_and_better_ones_need_no_more_iterations(device):
    """A bending beam under a cable ramp, CG to 1e-8: every guess gives the same positions to the
    tolerance's scale, and the extrapolations need at most the iterations from zero."""
    runs, its = {}, {}
    for guess in ("zero", "previous", "linear", "quadratic"):
        sim = ws.Simulator(beam(), dt=0.01, device=device, linear_solver=FusedCG(tol=1e-8, guess=guess))
        tr = sim.run(0.3, tensions=lambda t, state: [min(t, 0.2)])
        runs[guess], its[guess] = tr.positions, sim.solver.total_iterations
    d = np.abs(runs["zero"][-1] - runs["zero"][0]).max()
    for guess in ("previous", "linear", "quadratic"):
        assert np.abs(runs[guess] - runs["zero"]).max() <= 1e-6 * d, guess
    assert its["quadratic"] <= its["linear"] < its["zero"] and its["previous"] <= its["zero"], its
    with pytest.raises(ws.ModelError, match="initial_guess must be 'auto', 'projection' or one of"):
        ws.Simulator(beam(), dt=0.01, linear_solver=ScipyCG(guess="cubic"))
    assert ws.Simulator(beam(), dt=0.01, linear_solver="scipy-cg").solver.initial_guess == "projection"
    assert ws.Simulator(beam(), dt=0.01, dtype="float32", linear_solver="scipy-cg").solver.initial_guess == "linear"


def _assembled(device, dtype="float64", robots=1, history=4):
    """A simulator of `robots` beams after a few bent steps (its step matrix assembled there)."""
    from warpsoft.sim.batch import batch

    robot = beam() if robots == 1 else batch([beam(E) for E in np.linspace(2e5, 6e5, robots)])[0]
    sim = ws.Simulator(robot, dt=0.01, device=device, dtype=dtype, 
                       linear_solver=FusedCG(guess=ProjectionGuess(history)))
    sim.run(0.03, tensions=[0.2] * robot.num_cables)
    return sim


def _record(sim, xs):
    s, m = sim.solver, sim.model
    s.reset_history()
    for x in xs:
        s.dv.assign(x.astype(m.np_dtype))
        s.guess.record(s.dv)
        wp.launch(m.kernels["advance_step"], 1, device=m.device, inputs=[s.step_counter])


@pytest.mark.parametrize("k", [4, 16])
def test_projection_reproduces_combinations_of_its_solutions_and_matches_numpy_galerkin(device, k):
    """With solutions x_1..x_k recorded (as differences) and b = A sum a_j x_j, the guess is
    sum a_j x_j; with a random b it is S (S^T A S)^{-1} S^T b, S a basis of span(x_1 .. x_k) (numpy); with
    more solutions than kept, only the last k count; with none since the reset, zero. k = 16 is
    the most guess_history allows."""
    sim = _assembled(device, history=k)
    s, m = sim.solver, sim.model
    A = s.step_matrix().toarray()
    n = m.num_nodes
    rng = np.random.default_rng(11)
    # the last k solutions made from k random backward differences d_i (newest first: x_{-j} =
    # sum_i (-1)^i C(j, i) d_i), after two older random ones that must not count: the differences
    # the guess keeps are then well conditioned at any k (those of k random solutions grow like
    # C(k, k/2), 1e4 times their size at k = 16, too ill-conditioned a basis to test against)
    d = rng.standard_normal((k, n, 3))
    newest_first = [sum((-1) ** i * math.comb(j, i) * d[i] for i in range(j + 1)) for j in range(k)]
    xs = [rng.standard_normal((n, 3)) for _ in range(2)] + newest_first[::-1]
    _record(sim, xs)
    # the span of the last k as their backward differences (newest first), columns scaled to one
    diffs, D = [x.ravel() for x in xs[::-1][:k]], []
    while diffs:
        D.append(diffs[0])
        diffs = [diffs[j] - diffs[j + 1] for j in range(len(diffs) - 1)]
    S = np.array(D).T / np.linalg.norm(D, axis=1)
    for b in (A @ (S @ rng.uniform(-2.0, 2.0, k)), rng.standard_normal(3 * n)):
        s.rhs.assign(b.reshape(n, 3).astype(m.np_dtype))
        s.guess.project(s.A, s.rhs, s.dv)
        ref = S @ np.linalg.solve(S.T @ A @ S, S.T @ b)
        np.testing.assert_allclose(s.dv.numpy().ravel(), ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    s.reset_history()
    s.guess.project(s.A, s.rhs, s.dv)
    assert not np.any(s.dv.numpy())


def test_projection_drops_dependent_solutions(device):
    """The same solution recorded twice, then a third: the zero difference is dropped and the
    guess is the projection on the two distinct ones (no NaN)."""
    sim = _assembled(device)
    s, m = sim.solver, sim.model
    A = s.step_matrix().toarray()
    rng = np.random.default_rng(12)
    x1, x2 = (rng.standard_normal((m.num_nodes, 3)) for _ in range(2))
    _record(sim, [x1, x1, x2])
    b = rng.standard_normal(3 * m.num_nodes)
    s.rhs.assign(b.reshape(-1, 3))
    s.guess.project(s.A, s.rhs, s.dv)
    S = np.array([x1.ravel(), x2.ravel()]).T
    ref = S @ np.linalg.solve(S.T @ A @ S, S.T @ b)
    np.testing.assert_allclose(s.dv.numpy().ravel(), ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())


def test_projection_is_per_robot_in_a_batch(device):
    """Three beams of different stiffness as one batch: robot k's guess is the numpy Galerkin
    solution of its own block, from its own solutions."""
    sim = _assembled(device, robots=3)
    s, m = sim.solver, sim.model
    A = s.step_matrix().toarray()
    offs = np.asarray(m.batch_dof_offsets)
    rng = np.random.default_rng(13)
    xs = [rng.standard_normal((m.num_nodes, 3)) for _ in range(3)]
    _record(sim, xs)
    b = rng.standard_normal(3 * m.num_nodes)
    s.rhs.assign(b.reshape(-1, 3))
    s.guess.project(s.A, s.rhs, s.dv)
    got = s.dv.numpy().ravel()
    for k in range(3):
        sl = slice(offs[k], offs[k + 1])
        S = np.array([x.ravel()[sl] for x in xs]).T
        Ak = A[sl, sl]
        ref = S @ np.linalg.solve(S.T @ Ak @ S, S.T @ b[sl])
        np.testing.assert_allclose(got[sl], ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_projection_reaches_the_same_solution_in_fewer_iterations(device, dtype):
    """The beam under a cable ramp: the projected guess gives the positions of the quadratic
    (float32: linear) one to the tolerance's scale, in fewer CG iterations."""
    tol = 1e-8 if dtype == "float64" else 1e-5
    runs, its = {}, {}
    poly = "quadratic" if dtype == "float64" else "linear"
    for guess in (poly, "projection"):
        sim = ws.Simulator(beam(), dt=0.01, device=device, dtype=dtype, 
                           linear_solver=FusedCG(tol=tol, guess=guess))
        tr = sim.run(0.3, tensions=lambda t, state: [min(t, 0.2)])
        runs[guess], its[guess] = tr.positions, sim.solver.total_iterations
    d = np.abs(runs[poly][-1] - runs[poly][0]).max()
    assert np.abs(runs["projection"] - runs[poly]).max() <= (1e-6 if dtype == "float64" else 1e-3) * d
    assert its["projection"] < its[poly], its
    with pytest.raises(ws.ModelError, match="guess_history must be between 1 and 16"):
        ws.Simulator(beam(), dt=0.01, linear_solver=FusedCG(guess=ProjectionGuess(0)))
