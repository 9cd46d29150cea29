"""Bad input gets a clear error, and nothing is half-built."""
import numpy as np
import pytest

import warpsoft as ws

L, H = 0.05, 0.01


@pytest.fixture
def mesh():
    return ws.mesh.beam(size=(L, H, H), cells=(5, 1, 1))


@pytest.mark.parametrize("kw, match", [
    (dict(young=0.0), "Young"), (dict(young=-1.0), "Young"),
    (dict(density=0.0), "density"), (dict(poisson=0.5), "Poisson"), (dict(poisson=-1.0), "Poisson"),
    (dict(poisson=0.7), "Poisson"),
])
def test_bad_material(mesh, kw, match):
    params = dict(young=1e5, poisson=0.3, density=1000.0)
    params.update(kw)
    with pytest.raises(ws.ModelError, match=match):
        ws.SoftRobot(mesh, ws.Material(**params))


def test_per_element_material_errors_name_the_element(mesh):
    E = np.full(mesh.num_tets, 1e5)
    E[7] = -3.0
    with pytest.raises(ws.ModelError, match=r"tetrahedra \[7\]"):
        ws.SoftRobot(mesh, ws.Material(young=E))
    with pytest.raises(ws.ModelError, match="one value per tetrahedron"):
        ws.SoftRobot(mesh, ws.Material(young=np.ones(3)))


def test_bad_cables_leave_the_robot_unchanged(mesh):
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0))
    with pytest.raises(ws.ModelError, match="at least two routing points"):
        robot.add_cable([[0.01, 0.005, 0.005]])
    with pytest.raises(ws.ModelError, match=r"routing point 1 .* outside the mesh"):
        robot.add_cable([[0.01, 0.005, 0.005], [0.03, 0.05, 0.005]])
    with pytest.raises(ws.ModelError, match=r"routing point 0 .*pull_point=True"):
        robot.add_cable([[-0.05, 0.005, 0.005], [0.03, 0.005, 0.005]])
    with pytest.raises(ws.ModelError, match="coincide"):
        robot.add_cable([[0.01, 0.005, 0.005], [0.01, 0.005, 0.005]])
    with pytest.raises(ws.ModelError, match=r"\(k, 3\)"):
        robot.add_cable([[0.01, 0.005], [0.02, 0.005]])
    assert robot.num_cables == 0
    assert robot.add_cable([[-0.05, 0.005, 0.005], [0.03, 0.005, 0.005]], pull_point=True) == 0


def test_simulator_and_solver_errors(mesh):
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0))
    for dt in (0.0, -0.01, float("nan")):
        with pytest.raises(ws.ModelError, match="dt must be a positive"):
            ws.Simulator(robot, dt=dt)
    robot.fix_nodes([0])  # still mutable: the failed simulators built nothing
    with pytest.raises(ws.ModelError, match="out of range"):
        robot.fix_nodes([10 ** 6])
    with pytest.raises(ws.ModelError, match="no node lies in the box"):
        robot.fix_box((1, 1, 1), (2, 2, 2))
    with pytest.raises(ws.ModelError, match="linear_solver"):
        ws.Simulator(robot, dt=0.01, linear_solver="magic")


def test_solver_options_are_checked_before_any_work(mesh):
    """Each solver object checks its options where it is made; names with options name the bad ones."""
    from warpsoft.solvers import FusedCG, LaggedLU, RotatedRestInverse, WarpCG, make

    with pytest.raises(ws.ModelError, match=r"WarpCG takes .*; got \['tols'\]"):
        make("warp-cg", tols=1e-9)
    assert make("scipy-direct", tol=1e-12).name == "scipy-direct"  # exact: a tolerance is moot
    for bad in (lambda: WarpCG(tol=-1.0), lambda: FusedCG(tol=float("nan")), lambda: LaggedLU(tol=2.0)):
        with pytest.raises(ws.ModelError, match="tol must be a relative residual"):
            bad()
    with pytest.raises(ws.ModelError, match="max_iterations must be >= 1"):
        WarpCG(max_iterations=0)
    with pytest.raises(ws.ModelError, match="refactor_iterations must be >= 1"):
        LaggedLU(refactor_iterations=0)
    with pytest.raises(ws.ModelError, match="matvec must be one of"):
        FusedCG(matvec="upper")  # the experimental FusedCGUpper only
    with pytest.raises(ws.ModelError, match="storage must be 'float32' or 'float64'"):
        RotatedRestInverse(storage="float16")
    with pytest.raises(ws.ModelError, match="product must be one of"):
        RotatedRestInverse(product="hodlr")  # the experimental HODLRRestInverse only
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0))
    robot.fix_nodes([0])
    sim = ws.Simulator(robot, dt=0.01)
    with pytest.raises(ws.ModelError, match=r"configure_solver takes .*; got \['tol'\]"):
        sim.configure_solver(tol=1e-9)


def test_trunk_robot_mass_model_is_explicit():
    with pytest.raises(ws.ModelError, match="mass='uniform' needs total_mass"):
        ws.trunk_robot(resolution=(2, 8, 6), mass="uniform")
    lumped = ws.trunk_robot(resolution=(2, 8, 6))
    uniform = ws.trunk_robot(resolution=(2, 8, 6), mass="uniform", total_mass=0.042)
    # the lumped mass is the density times the volume; the uniform one the total asked for
    assert np.isclose(lumped.lumped_masses.sum(), 1080.0 * lumped.volumes.sum(), rtol=1e-12)
    assert np.isclose(uniform.lumped_masses.sum(), 0.042, rtol=1e-12)
    assert np.ptp(uniform.lumped_masses) == 0.0 and np.ptp(lumped.lumped_masses) > 0.0
    assert lumped.num_cables == 8 and lumped.fixed_mask.any()


def test_no_fixed_node_where_one_is_needed(mesh):
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0))
    with pytest.raises(ws.ModelError, match="no node is fixed"):
        robot.equilibrium()
    with pytest.raises(ws.ModelError, match="no node is fixed"):
        robot.linearize()


def test_tension_callbacks_are_checked(mesh):
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[0.01, 0.008, 0.005], [0.04, 0.008, 0.005]])
    sim = ws.Simulator(robot, dt=0.01)
    with pytest.raises(ws.ModelError, match=r"must return 1 finite tension"):
        sim.run(0.05, tensions=lambda t, s: [0.1, 0.2])
    with pytest.raises(ws.ModelError, match=r"must return 1 finite tension"):
        sim.run(0.05, tensions=lambda t, s: [np.nan])
    with pytest.raises(ws.ModelError, match="expected 1 tension"):
        sim.run(0.05, tensions=[1.0, 2.0])
    with pytest.raises(ws.ModelError, match="frozen"):
        robot.add_cable([[0.01, 0.008, 0.005], [0.04, 0.008, 0.005]])
    with pytest.raises(ws.ModelError, match="u0"):
        robot.equilibrium(u0=[1.0, 2.0])


def test_pull_only_clamps_and_counts(mesh):
    robot = ws.SoftRobot(mesh, ws.Material(1e5, 0.3, 1000.0), gravity=(0, 0, 0))
    robot.fix_nodes(np.flatnonzero(mesh.nodes[:, 0] < 1e-12))
    robot.add_cable([[0.01, 0.008, 0.005], [0.04, 0.008, 0.005]])
    tr = ws.Simulator(robot, dt=0.01, pull_only=True).run(0.1, tensions=lambda t, s: [-0.1])
    assert tr.info["negative_tension_steps"] == 10 and tr.info["clamped_steps"] == 10
    np.testing.assert_allclose(tr.positions[-1], mesh.nodes, atol=1e-15)  # a clamped cable does nothing
    tr = ws.Simulator(robot, dt=0.01).run(0.1, tensions=lambda t, s: [-0.1])
    assert tr.info["negative_tension_steps"] == 10 and tr.info["clamped_steps"] == 0
    assert np.abs(tr.positions[-1] - mesh.nodes).max() > 0
