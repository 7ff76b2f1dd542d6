"""asmc animate: a GIF with the expected frame count from a short synthetic run; the arm's geometry; one-line
errors for a foreign npz or an output type it cannot write; the MuJoCo renderer falls back with a log line."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from asmc_jax import cli
from asmc_jax.plots import animate
from asmc_jax.model import robot


def _run(path, n: int = 41, horizon: float = 2.0):
    t = np.linspace(0.0, horizon, n, endpoint=False)
    q = np.stack([0.5 * t, 0.3 * np.sin(t), -0.2 * t], 1)
    p = animate.arm_points(q)[:, 2]
    zeros = np.zeros((n, 2))
    np.savez(path, t=t, q=q, q_des=q, qd=np.zeros((n, 3)), qd_des=np.zeros((n, 3)), p=p + 1e-4, p_des=p, v=zeros,
             v_des=zeros, acc=zeros, acc_des=zeros, phi=q.sum(1), phi_des=q.sum(1), tau_c=np.zeros((n, 3)),
             tau_a=np.zeros((n, 3)), z_hat=np.zeros((n, 3)), lam=np.full(3, 0.5), fault_time=np.float64(1.0))
    return path


def test_arm_points_match_the_links():
    a = robot.NOMINAL.a
    pts = animate.arm_points(np.array([[0.0, 0.0, 0.0], [np.pi / 2, -np.pi / 2, 0.0]]))
    np.testing.assert_allclose(pts[0], [[0, 0], [a[0], 0], [a[0] + a[1], 0], [a.sum(), 0]], atol=1e-12)
    np.testing.assert_allclose(pts[1, 3], [a[1] + a[2], a[0]], atol=1e-12)


def test_gif_frames(tmp_path):
    run = _run(tmp_path / "r.npz")
    logs = []
    res = animate.animate(run, tmp_path / "clip.gif", fps=5, speed=1.0, dpi=30, log=logs.append)
    with Image.open(tmp_path / "clip.gif") as im:
        assert im.n_frames == res["frames"] == len(animate.frame_indices(np.linspace(0, 2, 41, endpoint=False), 5, 1))
    assert res["frames"] == 11  # 0, 0.2, ..., 1.8 s and the last sample (1.95 s)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif", "r.npz"]  # no partial file left
    assert "11 frames" in logs[-1]


def test_mujoco_renderer_or_fallback(tmp_path):
    logs = []
    res = animate.animate(_run(tmp_path / "r.npz", n=11, horizon=0.5), tmp_path / "c.gif", fps=4, dpi=30,
                          renderer="mujoco", log=logs.append)
    assert res["renderer"] in ("mujoco", "matplotlib")
    if res["renderer"] == "matplotlib":  # no OpenGL context here: one line says so
        assert any("renderer is not available" in m for m in logs)


@pytest.mark.parametrize("bad, needle", [("foreign", "not a saved run"), ("suffix", ".gif or an .mp4"),
                                         ("missing", "no such file")])
def test_bad_input_is_one_line(tmp_path, capsys, bad, needle):
    run, out = tmp_path / "r.npz", tmp_path / "c.gif"
    if bad == "foreign":
        np.savez(run, weights=np.zeros(3))
    elif bad == "suffix":
        _run(run, n=5)
        out = tmp_path / "c.avi"
    code = cli.main(["animate", str(run), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("asmc: error: animate: ") and err.count("\n") == 1 and needle in err, err
    assert not out.exists()
