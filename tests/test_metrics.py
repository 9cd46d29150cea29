"""Metrics against analytic damped-oscillator signals."""
import json
import math

import numpy as np
import pytest

from warpsoft.io.metrics import norms, oscillations, overshoot, projection, settling_time, summary, trajectory_summary, decay_rate
from warpsoft.sim.trajectory import Trajectory

ZETA, W = 0.1, 2 * np.pi  # damping ratio, natural frequency [rad/s]
SIGMA = ZETA * W
WD = W * np.sqrt(1 - ZETA**2)
HALF = np.pi / WD  # half a damped period [s]
M = 200  # samples per half period: the extrema t_k = k pi / w_d are samples
DT = HALF / M


def direction(n=12, seed=0):
    e = np.random.default_rng(seed).standard_normal(n)
    return e / np.linalg.norm(e)


def along(x, e=None, amp=0.03):
    """A (T, n) history moving along a fixed direction with scalar profile x(t)."""
    e = direction() if e is None else e
    return amp * x[:, None] * e[None, :]


def free_response(t):
    """x'' + 2 zeta w x' + w^2 x = 0, x(0) = 1, x'(0) = 0: extrema at k pi / w_d of value (-1)^k exp(-sigma k pi / w_d)."""
    return np.exp(-SIGMA * t) * (np.cos(WD * t) + SIGMA / WD * np.sin(WD * t))


def times_for(half_periods):
    return np.arange(half_periods * M + 1) * DT


def test_overshoot_free_response_exact():
    t = times_for(10)
    d = along(free_response(t))
    assert overshoot(d) == pytest.approx(np.exp(-ZETA * W * np.pi / WD), rel=1e-12)
    assert overshoot(d) == pytest.approx(np.exp(-np.pi * ZETA / np.sqrt(1 - ZETA**2)), rel=1e-12)


def test_overshoot_damped_cosine():
    """x = exp(-sigma t) cos(w_d t): its first minimum is at (pi - atan(sigma/w_d)) / w_d."""
    t = np.arange(0, 3.0, 1e-3)
    d = along(np.exp(-SIGMA * t) * np.cos(WD * t))
    t_star = (np.pi - np.arctan(SIGMA / WD)) / WD
    expected = np.exp(-SIGMA * t_star) * WD / np.hypot(SIGMA, WD)
    assert overshoot(d) == pytest.approx(expected, rel=1e-5)  # sampled max: O(dt^2) below


def test_oscillations_count_zero_crossings():
    # damped cosine: zero crossings at (j + 1/2) pi / w_d
    t = np.arange(0, 7.3, 1e-3)
    d = along(np.exp(-SIGMA * t) * np.cos(WD * t))
    assert oscillations(d, tol=0.0) == int(np.floor(t[-1] * WD / np.pi + 0.5))
    # free response over 30 half periods: 30 crossings
    t = times_for(30)
    d = along(free_response(t))
    assert oscillations(d, tol=0.0) == 30
    # with a tolerance, a lobe counts iff its extremum exp(-sigma k pi/w_d) exceeds it
    for tol in (1e-3, 0.05, 0.5):
        expected = sum(1 for k in range(1, 31) if np.exp(-SIGMA * k * HALF) > tol)
        assert oscillations(d, tol=tol) == expected, tol
    assert oscillations(d) == 21  # default tol 1e-3 (ln(1000) / (sigma pi / w_d) = 21.9)


def test_settling_time_envelope_within_one_sample():
    """A decaying rotation has ||d(t)|| = A exp(-sigma t) exactly: settling = envelope crossing."""
    e1, e2 = np.eye(6)[0], np.eye(6)[3]
    for dt in (1e-3, 0.01, 0.037):
        t = np.arange(0, 40.0, dt)
        d = 0.02 * np.exp(-SIGMA * t)[:, None] * (np.cos(WD * t)[:, None] * e1 + np.sin(WD * t)[:, None] * e2)
        for fraction in (0.02, 0.05):
            t_env = np.log(1 / fraction) / SIGMA
            ts = settling_time(t, d, fraction)
            assert 0.0 <= t_env - ts < dt + 1e-12, (dt, fraction, ts, t_env)
        # its projection on d(0) is A^2 exp(-sigma t) cos(w_d t): cos's crossings again
        assert oscillations(d, tol=0.0) == int(np.floor(t[-1] * WD / np.pi + 0.5))


def _bisect(f, a, b, n=200):
    fa = f(a)
    for _ in range(n):
        m = 0.5 * (a + b)
        if (f(m) > 0) == (fa > 0):
            a, fa = m, f(m)
        else:
            b = m
    return 0.5 * (a + b)


def test_settling_time_oscillator():
    t = times_for(40)
    x = free_response(t)
    d = along(x)
    ts = settling_time(t, d)
    # envelope of |x|: exp(-sigma t) / cos(phi), tan(phi) = sigma / w_d
    t_env = np.log(np.hypot(1, SIGMA / WD) / 0.02) / SIGMA
    assert t_env - HALF - DT <= ts <= t_env
    # the exact last crossing of |x| = 0.02: on the falling side of the last lobe above it
    k = max(k for k in range(1, 41) if np.exp(-SIGMA * k * HALF) > 0.02)
    t_exact = _bisect(lambda s: abs(free_response(np.array([s]))[0]) - 0.02, k * HALF, k * HALF + HALF / 2)
    assert 0.0 <= t_exact - ts < DT


def test_settling_relative_to_start_and_edge_cases():
    t = np.arange(0, 5, 0.01)
    d = along(np.exp(-2.0 * t))
    ts = settling_time(t, d)
    assert settling_time(t + 100.0, d) == pytest.approx(ts)  # measured from times[0]
    assert overshoot(d) == 0.0 and oscillations(d) == 0  # monotone decay
    # zero initial displacement: nothing to settle
    z = np.zeros((len(t), 4))
    assert settling_time(t, z) == 0.0 and overshoot(z) == 0.0 and oscillations(z) == 0
    assert np.all(projection(z) == 0)
    # never settles within the record: the duration, and summary says so
    grow = along(np.ones_like(t))
    assert settling_time(t, grow) == pytest.approx(t[-1])
    assert summary(t, grow)["settled"] is False
    assert summary(t, d)["settled"] is True


def test_noise_below_tolerance_ignored():
    t = np.arange(0, 5, 0.01)
    e = direction()
    x = np.exp(-3 * t) + 1e-5 * np.sin(97 * t)  # crosses zero many times at the 1e-5 level
    d = along(x, e)
    assert oscillations(d, tol=0.0) > 10
    assert oscillations(d, tol=1e-3) == 0
    assert overshoot(d) < 2e-5


def test_shapes_and_summary():
    t = times_for(20)
    x = free_response(t)
    rng = np.random.default_rng(1)
    e = rng.standard_normal((5, 3))
    e /= np.linalg.norm(e)
    d3 = 0.01 * x[:, None, None] * e[None]  # (T, N, 3)
    xdot = np.gradient(x, t)
    v3 = 0.01 * xdot[:, None, None] * e[None]
    u0 = np.array([1.0, 2.0])
    u = u0 + np.stack([0.3 * x, -0.1 * x], axis=1)
    s = summary(t, d3, v3, u, u0=u0, histories=True)
    d2 = d3.reshape(len(t), -1)
    assert s["settling_time_s"] == settling_time(t, d2)
    assert s["overshoot"] == pytest.approx(np.exp(-SIGMA * HALF))
    assert s["oscillations"] == oscillations(d2)
    assert s["peak_abs_u_N"] == pytest.approx(np.abs(u).max())
    assert s["mean_abs_u_N"] == pytest.approx(np.abs(u).mean())
    assert s["peak_abs_du_N"] == pytest.approx(0.3)
    assert s["d0_norm_m"] == pytest.approx(0.01)
    np.testing.assert_allclose(s["d_norm_m"], norms(d3))
    np.testing.assert_allclose(s["v_norm_m_s"], 0.01 * np.abs(xdot))
    json.dumps(s)  # JSON-ready (plain floats, ints, bools, lists)
    assert all(isinstance(s[k], float) for k in ("settling_time_s", "overshoot", "peak_abs_u_N"))
    assert isinstance(s["oscillations"], int) and not any(
        isinstance(v, float) and not math.isfinite(v) for v in s.values()
    )
    # from a Trajectory
    x_eq = rng.standard_normal((5, 3))
    traj = Trajectory(times=t, positions=x_eq + d3, velocities=v3, tensions=u, surface=np.zeros((0, 3)))
    s2 = trajectory_summary(traj, x_eq, u0=u0)
    for k in ("settling_time_s", "overshoot", "oscillations", "peak_abs_u_N", "mean_abs_u_N"):
        assert s2[k] == pytest.approx(s[k], rel=1e-9, abs=1e-12), k
    # no cables
    assert summary(t, d3, u=np.zeros((len(t), 0)))["peak_abs_u_N"] == 0.0


def test_bad_inputs():
    t = np.arange(10.0)
    with pytest.raises(ValueError, match="samples"):
        settling_time(t[:5], np.ones((10, 3)))
    with pytest.raises(ValueError, match="increasing"):
        settling_time(t[::-1], np.ones((10, 3)))
    bad = np.ones((10, 3))
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="sample 4"):
        overshoot(bad)
    with pytest.raises(ValueError):
        summary(t, np.zeros((0, 3)))


def test_decay_rate_fits_the_tail_of_an_exponential():
    t = np.arange(0.0, 5.0, 0.01)
    V = 2.0 * np.exp(-3.0 * t)
    V[:20] *= 1.0 + 0.5 * np.sin(40 * t[:20])          # a transient above the band does not count
    assert decay_rate(t, V) == pytest.approx(3.0, rel=1e-9)
    assert decay_rate(t, 1.0 + 0.0 * t) is None   # never enters the band
    assert decay_rate(t[:3], V[:3]) is None        # too few samples
