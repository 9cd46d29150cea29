"""The generated trunk has the linear dynamics of the SOFA SoftRobots trunk mesh (issue 23).

Both robots are built as the trunk scene builds them (`ws.trunk_robot`: the scene's silicone,
lumped mass, Rayleigh 0.1/0.1, the base box z in [0, 20] mm, gravity along -y; the SOFA mesh
from ../shared as `scenes/trunk.py --mesh ... --cables ...` loads it) and linearised at their
gravity equilibrium. The eigenfrequencies are computed here, independently of the library's
modal or LMI code: shift-invert Lanczos (scipy.sparse.linalg.eigsh) on the pencil (K, M) of the
linear model's tangent stiffness and mass. The open loop's settling time and oscillations (also
matched, within 15%) take 10 s runs: scripts/compare_trunks.py and BENCHMARKS.md.
"""
import numpy as np
import pytest
import scipy.sparse.linalg as spla

from _systems import shared_trunk_robot

import warpsoft as ws

N_MODES = 6


def first_frequencies(lin, k=N_MODES):
    """The k lowest f = sqrt(w2) / (2 pi) [Hz] of K x = w2 M x."""
    w2 = spla.eigsh(lin.K.tocsc(), k=k, M=lin.M.tocsc(), sigma=0.0, which="LM", return_eigenvectors=False)
    assert np.all(w2 > 0)
    return np.sort(np.sqrt(w2)) / (2 * np.pi)


@pytest.fixture(scope="module")
def sofa():
    robot = shared_trunk_robot(mass="lumped")  # the scene's --mesh/--cables robot: lumped mass
    lin = robot.linearize()
    return robot, lin, first_frequencies(lin)


@pytest.fixture(scope="module")
def generated():
    robot = ws.trunk_robot(preset="softrobots")
    lin = robot.linearize()
    return robot, lin, first_frequencies(lin)


def tip_sag(robot, lin):
    """Equilibrium displacement [m] of the tip (the node farthest along +z at rest)."""
    tip = int(np.argmax(robot.mesh.nodes[:, 2]))
    return lin.q0.reshape(-1, 3)[tip] - robot.mesh.nodes[tip]


def test_softrobots_preset_has_the_sofa_meshs_first_six_eigenfrequencies(sofa, generated):
    f_sofa, f_gen = sofa[2], generated[2]
    # the SOFA mesh today: 1.67, 1.82, 4.87, 5.01, 10.7, 11.9 Hz (the earlier generated trunk:
    # 2.35, 2.43, 8.08, 8.35, 18.5, 19.3 Hz, 40 to 70% stiffer from the fourth mode on)
    np.testing.assert_allclose(f_sofa, [1.672, 1.816, 4.874, 5.015, 10.70, 11.86], rtol=0.01)
    rel = f_gen / f_sofa - 1
    assert np.all(np.abs(rel) < 0.05), np.round(rel, 3)


def test_softrobots_preset_hangs_like_the_sofa_mesh(sofa, generated):
    """Same mass within 2%, same static sag under gravity within 5%, and no sideways sag: the
    generated mesh has no handedness (its tetrahedra alternate mirror images layer by layer)."""
    (r_sofa, lin_sofa, _), (r_gen, lin_gen, _) = sofa, generated
    assert r_gen.total_mass_kg == pytest.approx(r_sofa.total_mass_kg, rel=0.02)
    s_sofa, s_gen = tip_sag(r_sofa, lin_sofa), tip_sag(r_gen, lin_gen)
    assert s_sofa[1] < -0.1  # the tip hangs about 150 mm under the 195 mm trunk's axis
    np.testing.assert_allclose(s_gen[1:], s_sofa[1:], rtol=0.05)
    assert abs(s_gen[0]) < 0.01 * abs(s_gen[1])


@pytest.mark.slow
def test_paper_preset_is_the_same_trunk_finer(sofa):
    robot = ws.trunk_robot(preset="paper")
    assert abs(robot.num_nodes - 1557) <= 0.05 * 1557  # the paper's 1557 nodes, 9342 = 6 x 1557 states
    rel = first_frequencies(robot.linearize()) / sofa[2] - 1
    assert np.all(np.abs(rel) < 0.05), np.round(rel, 3)
