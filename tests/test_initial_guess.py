"""The iterative solves' initial guess (ImplicitEuler initial_guess, kernels/fem.py extrapolate_guess).

Independent truths: polynomial extrapolation is exact on polynomials of its degree; the guess
must not change the solution beyond the solve's tolerance; on smooth motion a better guess
cannot need more iterations than starting from zero."""
import numpy as np
import pytest
import warp as wp

import warpsoft as ws
from warpsoft.integrator import INITIAL_GUESSES

from test_preconditioner import beam


@pytest.mark.parametrize("guess", ["zero", "previous", "linear", "quadratic"])
def test_extrapolation_is_exact_on_polynomials_of_its_degree_and_uses_only_the_history_it_has(device, guess):
    """s_k = a + b k + c k^2 per entry (c = 0 for linear, b = c = 0 for previous), s_k the solution
    of the k-th step since reset_history (s_0: the one left from before it): the guess for step
    k + 1 from s_k, s_{k-1}, s_{k-2} is s_{k+1}; with fewer than three solutions since the reset
    it takes the lower degrees (s_k alone, then the line)."""
    sim = ws.Simulator(beam(), dt=0.01, device=device, linear_solver="fused-cg", initial_guess=guess)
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
    assert int(s.step_counter.numpy()[1]) == 3


def test_guesses_reach_the_same_solution_and_better_ones_need_no_more_iterations(device):
    """A bending beam under a cable ramp, CG to 1e-8: every guess gives the same positions to the
    tolerance's scale, and the extrapolations need at most the iterations from zero."""
    runs, its = {}, {}
    for guess in ("zero", "previous", "linear", "quadratic"):
        sim = ws.Simulator(beam(), dt=0.01, device=device, linear_solver="fused-cg", tol=1e-8, initial_guess=guess)
        tr = sim.run(0.3, tensions=lambda t, state: [min(t, 0.2)])
        runs[guess], its[guess] = tr.positions, sim.solver.total_iterations
    d = np.abs(runs["zero"][-1] - runs["zero"][0]).max()
    for guess in ("previous", "linear", "quadratic"):
        assert np.abs(runs[guess] - runs["zero"]).max() <= 1e-6 * d, guess
    assert its["quadratic"] <= its["linear"] < its["zero"] and its["previous"] <= its["zero"], its
    with pytest.raises(ws.ModelError, match="initial_guess must be 'auto' or one of"):
        ws.Simulator(beam(), dt=0.01, initial_guess="cubic")
    assert ws.Simulator(beam(), dt=0.01).solver.initial_guess == "quadratic"
    assert ws.Simulator(beam(), dt=0.01, dtype="float32").solver.initial_guess == "linear"
