"""Figures of a run (asmc_jax.plots): every file written, a PNG of plausible size; input validated."""

from __future__ import annotations

import numpy as np
import pytest

from asmc_jax import plots

N = 500
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _series(n: int = N, scale: float = 1.0) -> dict[str, np.ndarray]:
    """A closed-form stand-in for a rollout: O -> A -> B with small, decaying tracking errors."""
    t = np.linspace(0.0, 10.0, n, endpoint=False)
    s = np.clip(t / 3.0, 0.0, 1.0)
    u = np.clip((t - 4.0) / 6.0, 0.0, 1.0)
    blend = lambda x: x * x * (3.0 - 2.0 * x)  # noqa: E731
    o, a, b = np.array([0.4, 0.0]), np.array([0.36, 0.0]), np.array([0.0, 0.36])
    p_des = o + blend(s)[:, None] * (a - o) + blend(u)[:, None] * (b - a)
    phi_des = np.pi / 4 * blend(s)
    decay = np.exp(-t)
    err = scale * (2e-3 * decay[:, None] * np.stack([np.sin(5 * t), np.cos(3 * t)], 1) + 1e-5)
    dt = t[1] - t[0]
    v_des = np.gradient(p_des, dt, axis=0)
    acc_des = np.gradient(v_des, dt, axis=0)
    rng = np.random.default_rng(0)
    q_des = np.stack([0.3 * np.sin(t), 0.5 + 0.2 * np.cos(t), phi_des - 0.3 * np.sin(t) - 0.5 - 0.2 * np.cos(t)], 1)
    tau = np.stack([np.sin(t), 0.1 * np.cos(2 * t), 0.01 * np.sin(3 * t)], 1)
    return {
        "t": t,
        "q": q_des + 1e-4, "q_des": q_des,
        "qd": np.gradient(q_des, dt, axis=0), "qd_des": np.gradient(q_des, dt, axis=0),
        "qdd": np.zeros((n, 3)), "qdd_des": np.zeros((n, 3)),
        "p": p_des - err, "p_des": p_des,
        "v": v_des - 10 * err, "v_des": v_des,
        "acc": acc_des + 1e-2 * rng.standard_normal((n, 2)), "acc_des": acc_des,
        "phi": phi_des - scale * 0.05 * decay * np.sin(2 * t), "phi_des": phi_des,
        "tau_c": tau, "tau_a": 0.5 * tau,
        "z_hat": np.stack([1 - decay, 10 * (1 - decay), 30 * (1 - decay)], 1),
    }


def _assert_png(path, min_bytes: int = 10_000):
    assert path.is_file(), path
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC), path
    assert len(data) > min_bytes, (path, len(data))


def test_run_figures_writes_pngs(tmp_path):
    paths = plots.run_figures(_series(), "test run (synthetic)", tmp_path / "figs", "case9")
    names = {p.name for p in paths}
    expected = {f"case9_{k}.png" for k in ("torques", "path", "position", "velocity", "acceleration",
                                          "orientation", "angle", "adaptation")}
    assert names == expected
    for p in paths:
        assert p.parent == tmp_path / "figs"
        _assert_png(p)
    # atomic writes leave no temporary files behind
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == sorted(expected)


def test_run_figures_rewrites_existing_files(tmp_path):
    first = plots.run_figures(_series(), "a", tmp_path, "r")
    second = plots.run_figures(_series(scale=0.0), "b", tmp_path, "r")  # zero error: log panels must not fail
    assert first == second
    for p in second:
        _assert_png(p)


@pytest.mark.parametrize("key", ["tau_a", "phi_des", "z_hat", "t"])
def test_missing_key_raises(tmp_path, key):
    series = _series()
    del series[key]
    with pytest.raises(ValueError, match=repr(key)):
        plots.run_figures(series, "x", tmp_path, "x")
    assert not list(tmp_path.iterdir())


def test_bad_shape_raises(tmp_path):
    series = _series()
    series["p"] = series["p"][:, :1]
    with pytest.raises(ValueError, match="'p'"):
        plots.run_figures(series, "x", tmp_path, "x")


def test_error_helpers():
    s = {"p": np.array([[0.0, 0.0]]), "p_des": np.array([[3e-3, 4e-3]]),
         "phi": np.array([np.pi - 0.1]), "phi_des": np.array([-np.pi + 0.1])}
    np.testing.assert_allclose(plots.position_error(s), [5e-3])
    np.testing.assert_allclose(plots.orientation_error(s), [0.2], atol=1e-12)
    assert plots.wrap_angle(np.pi) == pytest.approx(np.pi)  # (-pi, pi]
    assert plots.wrap_angle(-np.pi) == pytest.approx(np.pi)


def test_comparison_figure(tmp_path):
    runs = {"case1": _series(scale=0.01), "case2": _series(), "case3": _series(scale=2.0)}
    out = plots.comparison_figure(runs, tmp_path / "sub" / "comparison.png")
    assert out == tmp_path / "sub" / "comparison.png"
    _assert_png(out)


def test_comparison_figure_missing_key(tmp_path):
    bad = _series()
    del bad["phi"]
    with pytest.raises(ValueError, match="'phi'"):
        plots.comparison_figure({"ok": _series(), "bad": bad}, tmp_path / "c.png")
    with pytest.raises(ValueError):
        plots.comparison_figure({}, tmp_path / "c.png")
