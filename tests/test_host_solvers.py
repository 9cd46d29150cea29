"""The CPU linear solvers (LaggedCholesky, the default, Cholesky and their factorisation backends,
LaggedLU, ScipyCG) reproduce the direct solve's trajectory; the refresh policies, the batch, the
float32 and the several-right-hand-side paths, the fallbacks where a library does not import."""
import logging

import numpy as np
import pytest

import warpsoft as ws
from warpsoft.sim.batch import batch
from warpsoft.solvers import Cholesky, Direct, LaggedCholesky, LaggedLU, ScipyCG, make
from warpsoft.solvers import factorizations

from _systems import batch_robots

L, H = 0.05, 0.01


def _have(name):
    try:
        __import__(name)
        return True
    except ImportError:
        return False


def soft_beam():
    """A soft cantilever (99 nodes) with a cable along its top: under gravity it bends and turns."""
    mesh = ws.mesh.beam(size=(L, H, H), cells=(10, 2, 2))
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.4, 1000.0), rayleigh_mass=0.5, rayleigh_stiffness=0.01,
                         gravity=(0.0, -9.81, 0.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[0.2 * L, 0.8 * H, 0.5 * H], [L, 0.8 * H, 0.5 * H]], name="top")
    return robot


def final_positions(robot, solver, q0, u, steps=100, dtype="float64"):
    sim = ws.Simulator(robot, dt=0.01, linear_solver=solver, initial_positions=q0, dtype=dtype)
    for _ in range(steps):
        sim.step(u)
    return sim


OPTIONS = {
    "lagged-cholesky": lambda: LaggedCholesky(),
    "lagged-cholesky:qdldl": lambda: LaggedCholesky(backend="qdldl"),
    "lagged-cholesky:cholespy": lambda: LaggedCholesky(backend="cholespy"),
    "lagged-cholesky:superlu": lambda: LaggedCholesky(backend="superlu"),
    "lagged-cholesky:unrotated": lambda: LaggedCholesky(rotate=False),
    "lagged-cholesky:never": lambda: LaggedCholesky(refresh="never"),
    "lagged-cholesky:refresh=5": lambda: LaggedCholesky(refresh=5),
    "lagged-cholesky:costly": lambda: LaggedCholesky(refactor_cost=200.0),
    "cholesky": lambda: Cholesky(),
    "cholesky:qdldl": lambda: Cholesky(backend="qdldl"),
    "cholesky:cholespy": lambda: Cholesky(backend="cholespy"),
    "cholesky:superlu": lambda: Cholesky(backend="superlu"),
    "scipy-lagged-lu": lambda: LaggedLU(),
    "scipy-cg": lambda: ScipyCG(),
}


def trajectory(robot, solver, q0, u):
    """The positions of 100 steps (101 samples) and the simulator."""
    sim = ws.Simulator(robot, dt=0.01, linear_solver=solver, initial_positions=q0)
    return sim.run(1.0, tensions=u).positions, sim


@pytest.fixture(scope="module")
def references():
    """The direct solve's positions after 100 steps in both regimes: (robot, {regime: (q0, u,
    q_start, q_ref)}), and its whole trajectories {regime: positions}."""
    robot = soft_beam()
    q_eq = robot.equilibrium().positions
    cases = {"rest": (None, [0.05], robot.mesh.nodes), "equilibrium": (q_eq, [0.3], q_eq)}
    out, trajectories = {}, {}
    for regime, (q0, u, q_start) in cases.items():
        trajectories[regime] = trajectory(robot, Direct(), q0, u)[0]
        out[regime] = (q0, u, q_start, trajectories[regime][-1])
    return robot, out, trajectories


@pytest.mark.parametrize("regime", ["rest", "equilibrium"])
@pytest.mark.parametrize("option", list(OPTIONS))
def test_solver_option_reproduces_the_direct_trajectory(references, option, regime):
    """Positions within 1e-6 of the direct solve's (relative to the largest displacement) after
    100 steps and at every step before (the beam has nearly settled by step 100), at the default
    tolerance, released from rest under gravity and from the equilibrium."""
    if "cholespy" in option and not _have("cholespy"):
        pytest.skip("cholespy not installed (an optional backend)")
    robot, refs, trajectories = references
    q0, u, q_start, q_ref = refs[regime]
    ref = trajectories[regime]
    positions, sim = trajectory(robot, OPTIONS[option](), q0, u)
    scale = np.abs(ref - q_start).max()
    assert np.abs(positions[-1] - q_ref).max() < 1e-6 * scale
    dev = np.abs(positions - ref).max() / scale
    assert dev < 1e-6, dev
    assert sim.solver.unconverged_solves == 0
    if option.startswith("cholesky"):
        assert sim.solver.total_iterations == 0 and sim.solver.factorizations == 100
    if option in ("lagged-cholesky:never", "lagged-cholesky:costly", "lagged-cholesky:refresh=5"):
        assert sim.solver.factorizations < 100 and sim.solver.total_iterations > 0


def test_default_cpu_solver_is_lagged_cholesky():
    sim = ws.Simulator(soft_beam(), dt=0.01)
    assert isinstance(sim.solver.linear, LaggedCholesky) and sim.solver.linear_solver == "lagged-cholesky"
    assert sim.solver.linear.step_factor.backend == "warp"


def test_refresh_policies_count_factorisations(references):
    """never: one factorisation; a threshold K: a refresh after every solve above K iterations;
    auto with a costly factorisation: few refreshes, CG between them."""
    robot, refs, _ = references
    q0, u, _, _ = refs["rest"]
    never = final_positions(robot, LaggedCholesky(refresh="never"), q0, u, steps=30).solver
    assert never.factorizations == 1 and never.total_iterations > 0
    costly = final_positions(robot, LaggedCholesky(refactor_cost=1e3), q0, u, steps=30).solver
    cheap = final_positions(robot, LaggedCholesky(refactor_cost=1.0), q0, u, steps=30).solver
    assert costly.factorizations < cheap.factorizations
    assert cheap.factorizations >= 20  # a refresh cheaper than one iteration: nearly every step


@pytest.mark.parametrize("solver", [LaggedCholesky, LaggedLU])
def test_a_run_after_reset_repeats_the_first(references, solver):
    """Simulator.reset makes the lagged solvers forget their factor: the second run's solves
    are the first run's."""
    robot, refs, _ = references
    q0, u, _, _ = refs["rest"]
    sim = ws.Simulator(robot, dt=0.01, linear_solver=solver(), initial_positions=q0)
    first = sim.run(0.2, tensions=u)
    sim.reset(q0)
    again = sim.run(0.2, tensions=u)
    np.testing.assert_array_equal(again.positions, first.positions)


def test_rotation_cuts_the_iterations_of_a_lagged_factor(references):
    robot, refs, _ = references
    q0, u, _, _ = refs["rest"]
    rotated = final_positions(robot, LaggedCholesky(refresh="never"), q0, u, steps=40).solver
    plain = final_positions(robot, LaggedCholesky(refresh="never", rotate=False, max_iterations=1000), q0, u,
                            steps=40).solver
    assert rotated.total_iterations < plain.total_iterations


@pytest.mark.parametrize("solver", [LaggedCholesky, Cholesky])
def test_float32_state(solver):
    robot = soft_beam()
    ref = final_positions(robot, Direct(), None, [0.2], steps=20).positions()
    sim = final_positions(robot, solver(), None, [0.2], steps=20, dtype="float32")
    d = ref - robot.mesh.nodes
    assert np.linalg.norm(sim.positions() - ref) < 1e-3 * np.linalg.norm(d)


@pytest.mark.parametrize("solver", ["lagged-cholesky", "cholesky"])
def test_batched_robots_match_their_runs_alone(solver):
    rs = batch_robots()
    tensions = [[0.2], [0.1], [0.3]]
    alone = [ws.Simulator(r, dt=0.01, linear_solver=make(solver, tol=1e-12)).run(0.3, tensions=u)
             for r, u in zip(rs, tensions)]
    joined, layout = batch(batch_robots())
    tr = ws.Simulator(joined, dt=0.01, linear_solver=make(solver, tol=1e-12)).run(0.3, tensions=layout.join(tensions))
    for a, b in zip(alone, layout.split(tr, rs)):
        err = np.abs(b.positions - a.positions).max() / np.abs(a.positions - a.positions[0]).max()
        assert err < 1e-7, err


@pytest.mark.parametrize("solver", [LaggedCholesky, Cholesky])
def test_solve_many_solves_the_step_matrix(solver, rng):
    """Several right-hand sides at once (the implicit feedback's Woodbury solves), fresh or lagged."""
    sim = ws.Simulator(soft_beam(), dt=0.01, linear_solver=solver())
    for _ in range(3):
        sim.step([0.2])
    integ = sim.solver
    A = integ.step_matrix().toarray()
    for m in (1, 3):
        B = [rng.standard_normal(A.shape[0]) for _ in range(m)]
        xs, _ = integ.solve_many(B)
        for x, b in zip(xs, B):
            assert np.linalg.norm(A @ x - b) <= 1e-7 * np.linalg.norm(b)


def test_missing_libraries_fall_back_with_one_warning(monkeypatch, caplog, references):
    """Where qdldl (or cholespy) does not import, the backend is scipy's SuperLU and the block
    Cholesky's ordering reverse Cuthill-McKee, each said once in a warning; the trajectory stays."""
    robot, refs, _ = references
    q0, u, q_start, q_ref = refs["rest"]
    monkeypatch.setattr(factorizations, "_importable", lambda name: False)
    monkeypatch.setattr(factorizations, "_warned", set())
    with caplog.at_level(logging.WARNING, logger="warpsoft"):
        assert factorizations.resolve_backend("qdldl") == "superlu"
        assert factorizations.resolve_backend("qdldl") == "superlu"
        assert factorizations.resolve_backend("cholespy") == "superlu"
        sim = final_positions(robot, LaggedCholesky(), q0, u)
    text = [r.getMessage() for r in caplog.records]
    assert sum("qdldl does not import" in t and "SuperLU" in t for t in text) == 1
    assert sum("cholespy does not import" in t for t in text) == 1
    assert sum("Cuthill-McKee" in t for t in text) == 1
    assert np.linalg.norm(sim.positions() - q_ref) < 1e-6 * np.linalg.norm(q_ref - q_start)


def test_options_are_checked():
    for bad in (lambda: LaggedCholesky(refresh="sometimes"), lambda: LaggedCholesky(refresh=0),
                lambda: LaggedCholesky(refactor_cost=-1.0), lambda: LaggedCholesky(backend="mkl"),
                lambda: LaggedCholesky(tol=2.0), lambda: Cholesky(backend="umfpack")):
        with pytest.raises(ws.ModelError):
            bad()
    assert make("cholesky", tol=1e-6).options() == {"backend": "auto"}  # exact: the tolerance is moot


def test_not_positive_definite_is_a_model_error():
    """A step matrix that is not SPD (here the negated one) stops the block factorisation with a ModelError."""
    robot = soft_beam()
    sim = ws.Simulator(robot, dt=0.01, linear_solver=Cholesky())
    sim.step([0.0])
    A = sim.solver.A.values
    A.assign(-A.numpy())
    with pytest.raises(ws.ModelError, match="positive definite"):
        sim.solver.linear.refactor()
