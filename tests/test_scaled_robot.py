"""`SoftRobot.scaled`: a member of a material box as a robot. Checked against a robot built from
scratch with the scaled material (same fingerprint: same M, K, D, H) and, without gravity (the rest
shape is then the equilibrium), against the affine model the robust certificate assumes
(`warpsoft.control.robust.scaled_model`: M = r M0, K = e K0, D = f_a a0 r M0 + f_b b0 e K0)."""
import numpy as np
import pytest

import _systems
from warpsoft.control.robust import scaled_model
from warpsoft.errors import ModelError

FACTORS = dict(young=1.3, density=0.8, rayleigh_mass=0.6, rayleigh_stiffness=1.7)


def beam(young=3e5, density=1000.0, a=0.4, b=0.02, gravity=(0.0, 0.0, 0.0)):
    """tests/_systems.beam (one cable) with a tip marker."""
    robot = _systems.beam(young, cells=(6, 2, 2), poisson=0.4, rayleigh=(a, b), density=density, gravity=gravity)
    robot.add_marker("tip", [0.05, 0.005, 0.005])
    return robot


def test_scaled_equals_a_robot_built_with_the_scaled_material():
    base = beam(gravity=(0.0, -9.81, 0.0))
    f = FACTORS
    direct = beam(3e5 * f["young"], 1000.0 * f["density"], 0.4 * f["rayleigh_mass"], 0.02 * f["rayleigh_stiffness"],
                  gravity=(0.0, -9.81, 0.0))
    s = base.scaled(**f)
    assert s.fingerprint() == direct.fingerprint() != base.fingerprint()
    assert s.sensor_signature() == direct.sensor_signature()
    assert np.array_equal(s.fixed_mask, base.fixed_mask) and s.num_cables == base.num_cables
    assert np.isclose(s.total_mass_kg, f["density"] * base.total_mass_kg, rtol=1e-12)
    free = int(np.flatnonzero(~base.fixed_mask)[0])
    s.fix_nodes([free])                    # a new robot: building it further leaves the original alone
    assert s.fixed_mask[free] and not base.fixed_mask[free]


def test_scaled_linearisation_is_the_robust_certificates_affine_model():
    base = beam()
    lin0 = base.linearize(np.zeros(1))
    lin = base.scaled(**FACTORS).linearize(np.zeros(1))
    ref = scaled_model(lin0, FACTORS)
    for name in ("M", "K", "D"):
        A, B = getattr(lin, name).toarray(), getattr(ref, name).toarray()
        assert np.abs(A - B).max() <= 1e-9 * np.abs(B).max(), name
    assert np.allclose(lin.H.toarray() if hasattr(lin.H, "toarray") else lin.H,
                       lin0.H.toarray() if hasattr(lin0.H, "toarray") else lin0.H, rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad", [dict(young=0.0), dict(density=-1.0), dict(rayleigh_mass=float("nan"))])
def test_scaled_refuses_non_positive_factors(bad):
    with pytest.raises(ModelError, match=list(bad)[0]):
        beam().scaled(**bad)
