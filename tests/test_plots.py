"""Smoke tests: the figures are written as valid, non-blank PNG files."""
import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
import matplotlib.image as mpimg  # noqa: E402

from warpsoft.io.plots import plot_captured_energy, plot_norms, plot_reduced_states, plot_tensions  # noqa: E402
from warpsoft.sim.trajectory import Trajectory  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_png(path):
    data = path.read_bytes()
    assert len(data) > 1000
    assert data[:8] == PNG_SIGNATURE
    img = mpimg.imread(str(path))
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    rgb = img[..., :3]
    assert rgb.std() > 0.01  # not blank
    # something drawn besides white: a reasonable share of non-white pixels
    assert (rgb.min(axis=2) < 0.9).mean() > 0.005


def runs_fixture():
    t = np.linspace(0, 5, 301)
    runs = {}
    for name, (sigma, wd) in {"open_loop": (0.2, 6.0), "energy": (0.8, 5.0), "extended": (1.5, 4.0)}.items():
        x = np.exp(-sigma * t) * np.cos(wd * t)
        e = np.linspace(1, 2, 30)
        d = 0.01 * x[:, None] * e
        v = np.gradient(d, t, axis=0)
        runs[name] = dict(times=t, d=d, v=v, d_norm=np.linalg.norm(d, axis=1), v_norm=np.linalg.norm(v, axis=1),
                          xi_d=0.01 * np.stack([x * (k + 1) / 6 for k in range(6)], 1),
                          xi_v=0.01 * np.stack([np.gradient(x, t) * (k + 1) / 6 for k in range(6)], 1),
                          tensions=np.stack([2 + x, 2 - 0.5 * x, 2 + 0.2 * x], 1),
                          cable_names=["c0", "c1", "c2"])
    return runs


def test_plot_norms(tmp_path):
    runs = runs_fixture()
    assert_png(plot_norms(runs, tmp_path / "norms.png"))
    # from raw histories (norms computed), log axis, without velocities
    raw = {k: dict(times=r["times"], d=r["d"]) for k, r in runs.items()}
    assert_png(plot_norms(raw, tmp_path / "norms_log.png", log=True))


def test_plot_reduced_states(tmp_path):
    runs = runs_fixture()
    assert_png(plot_reduced_states(runs, tmp_path / "xi.png"))
    single = {k: dict(times=r["times"], xi=np.hstack([r["xi_v"], r["xi_d"]])) for k, r in runs.items()}
    assert_png(plot_reduced_states(single, tmp_path / "xi_single.png"))


def test_plot_tensions(tmp_path):
    runs = runs_fixture()
    assert_png(plot_tensions(runs, tmp_path / "u.png"))
    r = runs["energy"]
    traj = Trajectory(times=r["times"], positions=np.zeros((len(r["times"]), 2, 3)),
                      velocities=np.zeros((len(r["times"]), 2, 3)), tensions=r["tensions"],
                      surface=np.zeros((0, 3)), cable_names=["a", "b", "c"])
    assert_png(plot_tensions({"energy": traj}, tmp_path / "u_traj.png"))


def test_plot_captured_energy(tmp_path):
    s_v = np.exp(-0.5 * np.arange(40))
    s_d = np.exp(-0.8 * np.arange(40))
    assert_png(plot_captured_energy(s_v, s_d, tmp_path / "pod.png", r=6))


def test_errors(tmp_path):
    runs = runs_fixture()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        plot_norms(runs, tmp_path / "missing" / "n.png")
    with pytest.raises(ValueError, match="png"):
        plot_norms(runs, tmp_path / "n.pdf")
    with pytest.raises(ValueError, match="no runs"):
        plot_tensions({}, tmp_path / "u.png")
