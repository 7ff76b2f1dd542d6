"""Figures (asmc_jax.plots: run, sweep, tuning; asmc plot, asmc figures): every file written, a PNG of
plausible size; the servo limits, the boundary layer and the spike annotation where they belong; the
sliding variable from the run's own gains; no label cut off; input validated."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest

from asmc_jax import cli, style
from asmc_jax.control.gains import make_gains, make_ctc_gains
from asmc_jax.plots import run as run_plots
from asmc_jax.plots import sweep as sweep_plots
from asmc_jax.plots import tuning as tuning_plots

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
    paths = run_plots.run_figures(_series(), "test run (synthetic)", tmp_path / "figs", "case9")
    names = {p.name for p in paths}
    expected = {f"case9_{k}.png" for k in ("torques", "joints", "path", "position", "velocity", "acceleration",
                                          "orientation", "angle", "adaptation")}
    assert names == expected
    for p in paths:
        assert p.parent == tmp_path / "figs"
        _assert_png(p)
    # atomic writes leave no temporary files behind
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == sorted(expected)


def test_run_figures_rewrites_existing_files(tmp_path):
    first = run_plots.run_figures(_series(200), "a", tmp_path, "r")
    second = run_plots.run_figures(_series(200, scale=0.0), "b", tmp_path, "r")  # zero error: log panels must not fail
    assert first == second
    for p in second:
        _assert_png(p)


@pytest.mark.parametrize("key", ["tau_a", "phi_des", "z_hat", "t"])
def test_missing_key_raises(tmp_path, key):
    series = _series()
    del series[key]
    with pytest.raises(ValueError, match=repr(key)):
        run_plots.run_figures(series, "x", tmp_path, "x")
    assert not list(tmp_path.iterdir())


def test_bad_shape_raises(tmp_path):
    series = _series()
    series["p"] = series["p"][:, :1]
    with pytest.raises(ValueError, match="'p'"):
        run_plots.run_figures(series, "x", tmp_path, "x")


def test_error_helpers():
    s = {"p": np.array([[0.0, 0.0]]), "p_des": np.array([[3e-3, 4e-3]]),
         "phi": np.array([np.pi - 0.1]), "phi_des": np.array([-np.pi + 0.1])}
    np.testing.assert_allclose(run_plots.position_error(s), [5e-3])
    np.testing.assert_allclose(run_plots.orientation_error(s), [0.2], atol=1e-12)
    at = lambda x: run_plots.orientation_error({"phi_des": np.array([x]), "phi": np.zeros(1)})  # noqa: E731
    assert at(np.pi) == pytest.approx(np.pi) and at(-np.pi) == pytest.approx(np.pi)  # (-pi, pi]
    assert at(1e-9) == 1e-9  # exact for small errors (metrics.wrap_angle in float64)


def test_comparison_figure(tmp_path):
    runs = {"case1": _series(scale=0.01), "case2": _series(), "case3": _series(scale=2.0)}
    out = run_plots.comparison_figure(runs, tmp_path / "sub" / "comparison.png")
    assert out == tmp_path / "sub" / "comparison.png"
    _assert_png(out)


def test_comparison_figure_missing_key(tmp_path):
    bad = _series()
    del bad["phi"]
    with pytest.raises(ValueError, match="'phi'"):
        run_plots.comparison_figure({"ok": _series(), "bad": bad}, tmp_path / "c.png")
    with pytest.raises(ValueError):
        run_plots.comparison_figure({}, tmp_path / "c.png")


LIMIT = np.array([3.7, 0.92, 0.25])


def _realistic(n: int = N) -> dict:
    """_series with what the realistic profile saves: measurements, the command, gains, fault and limits,
    and a t = 0 spike on tau_c as the singular start gives."""
    s = _series(n)
    rng = np.random.default_rng(1)
    s["q_meas"] = s["q"] + 1e-5 * rng.standard_normal((n, 3))
    s["qd_meas"] = s["qd"] + 1e-2 * rng.standard_normal((n, 3))
    s["tau_c"] = s["tau_c"] + 0.02 * rng.standard_normal((n, 3))
    s["tau_c"][0, 0] = -40.0  # the spike
    s["tau_cmd"] = np.clip(s["tau_c"], -LIMIT, LIMIT)
    s.update(gain_b=np.full(3, 15.0), gain_h=np.full(3, 0.1), lam=np.full(3, 0.5), fault_time=np.float64(2.0),
             torque_limit=LIMIT, profile=np.str_("realistic"))
    return s


def test_torque_figure_limits_and_spike():
    fig = run_plots.run_figure(_realistic(), "torques")
    try:
        axes = fig.axes
        for j in range(3):
            ax = axes[3 * j]  # (a) tau_c of joint j
            ys = sorted(line.get_ydata()[0] for line in ax.lines  # horizontal black dotted: the servo limits
                        if line.get_linestyle() == ":" and line.get_color() == style.BLACK
                        and line.get_ydata()[0] == line.get_ydata()[1])
            assert ys == pytest.approx([-LIMIT[j], LIMIT[j]]), (j, ys)
            fault = [line.get_xdata()[0] for line in ax.lines if line.get_color() == style.PURPLE]
            assert fault == [2.0]
        lo, hi = axes[0].get_ylim()
        assert lo > -5.0 and hi < 5.0  # scaled past the -40 N m spike at t = 0 ...
        notes = " ".join(t.get_text() for t in axes[0].texts)
        assert "off scale: -40" in notes and "singular start" in notes  # ... and the spike is named
        assert style.overflow(fig) == {}
    finally:
        plt.close(fig)


def test_joint_figure_sliding_variable_and_band():
    s = _realistic()
    sv, e, ed = run_plots.sliding_variable(run_plots.checked_run(s))
    np.testing.assert_allclose(e, s["q_des"] - s["q_meas"])  # what the controller saw
    np.testing.assert_allclose(sv, 15.0 * e + (s["qd_des"] - s["qd_meas"]))
    fig = run_plots.run_figure(s, "joints")
    try:
        ax = fig.axes[2]  # (c) s of joint 1
        band = ax.patches[0].get_path().get_extents().transformed(ax.patches[0].get_patch_transform())
        assert (band.y0, band.y1) == pytest.approx((-0.1, 0.1))
        assert any("|s| ≤ h" in t.get_text() for t in ax.texts)
        assert style.overflow(fig) == {}
    finally:
        plt.close(fig)


def _surface(fig, j=0):
    """The sliding variable drawn on panel (c) of joint j, and the title."""
    ax = fig.axes[4 * j + 2]
    return ax.lines[0].get_ydata(), fig._suptitle.get_text()


def test_joint_figure_uses_the_runs_own_gains():
    """s = b e + edot with the b the run's file saved; a given gains set only where the file saved none;
    neither: no s drawn, and the figure says why (no other gains assumed)."""
    s = _realistic()
    s.update(gain_b=np.array([7.5, 20.0, 3.0]), gain_h=np.array([0.2, 0.1, 0.05]))
    e, ed = s["q_des"] - s["q_meas"], s["qd_des"] - s["qd_meas"]
    other = make_gains(30.0, 0.4, 60.0, 1.0)
    for given in (None, other):  # the file's own gains win over a given set
        fig = run_plots.run_figure(s, "joints", gains=given)
        sv, title = _surface(fig, 1)
        np.testing.assert_array_equal(sv, 20.0 * e[:, 1] + ed[:, 1])
        assert "b = (7.5, 20, 3) 1/s" in title
        plt.close(fig)
    del s["gain_b"], s["gain_h"]  # a file that saved no gains
    fig = run_plots.run_figure(s, "joints", gains=other)
    sv, title = _surface(fig)
    np.testing.assert_array_equal(sv, 30.0 * e[:, 0] + ed[:, 0])
    assert "b = (30, 30, 30) 1/s" in title
    plt.close(fig)
    for given in (None, make_ctc_gains(100.0, 20.0)):  # nothing, or a law without a sliding surface
        fig = run_plots.run_figure(s, "joints", gains=given)
        assert np.isnan(_surface(fig)[0]).all()
        assert "b, h not saved with this run" in _surface(fig)[1]
        assert style.overflow(fig) == {}
        plt.close(fig)


def test_profile_figure(tmp_path):
    out = run_plots.profile_figure(_series(200), _realistic(200), tmp_path / "case_profiles.png", "both profiles")
    _assert_png(out)


def test_palette_has_distinct_styles():
    pairs = {(style.series(i)["color"], str(style.series(i)["linestyle"])) for i in range(7)}
    assert len({c for c, _ in pairs}) == 7 and len({d for _, d in pairs}) == 7


def test_sweep_envelope_is_a_density_above_thousands(tmp_path, monkeypatch):
    figs = []
    monkeypatch.setattr(sweep_plots, "save_figure", lambda fig, path: figs.append(fig) or path)
    rng = np.random.default_rng(0)
    n = sweep_plots.DENSITY_MIN_POINTS + 500
    lam = rng.uniform(0.3, 1.0, (n, 3))
    cols = {"diverged": np.zeros(n, bool), "ep_max_after_1s": 1e-3 / lam.min(1) * rng.uniform(0.5, 2, n),
            "lambda1": lam[:, 0], "lambda2": lam[:, 1], "lambda3": lam[:, 2], "fault_time": np.zeros(n)}
    sweep_plots.sweep_figures(cols, tmp_path)
    from matplotlib.collections import PolyCollection

    envelope = figs[1]
    assert any(isinstance(c, PolyCollection) for c in envelope.axes[1].collections)  # hexbin, not 2,500 dots
    for fig in figs:
        assert style.overflow(fig) == {}
        plt.close(fig)


def _npz(path, series):
    np.savez(path, **series)
    return path


def test_plot_command_end_to_end(tmp_path, capsys):
    a = _npz(tmp_path / "case9_mjx.npz", _series(200))
    b = _npz(tmp_path / "case9_realistic_mjx.npz", _realistic(200))  # + the measurement figure
    assert cli.main(["plot", str(a), str(b), "--out", str(tmp_path / "figs")]) == 0
    made = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert "errors.png" in made and "case9_realistic_mjx_measurement.png" in made
    assert len(made) == 9 + 10 + 1
    for name in made:
        _assert_png(tmp_path / "figs" / name)
    # and what each run shows, in a line, from its series (e_p by hand: the stand-in's error norm)
    err = capsys.readouterr().err
    s = _series(200)
    ep = np.linalg.norm(s["p_des"] - s["p"], axis=1)
    line = next(x for x in err.splitlines() if x.startswith("plot: case9_mjx.npz: ep_max"))
    assert f"ep_max {ep.max() * 1e3:.3g} mm, after 1 s {ep[s['t'] >= 1].max() * 1e3:.3g} mm" in line
    assert "oscillating" not in line  # smooth, slow torques


def test_plot_command_gains_for_files_that_saved_none(tmp_path, monkeypatch):
    """asmc plot --gains: the loader's gains set reaches the figures (which use it only where a file saved none)."""
    got = []
    monkeypatch.setattr(run_plots, "run_figures", lambda *args, gains=None: got.append(gains) or [])
    run = _npz(tmp_path / "own_mjx.npz", _series(50))
    assert cli.main(["plot", str(run), "--out", str(tmp_path / "figs")]) == 0
    assert cli.main(["plot", str(run), "--out", str(tmp_path / "figs"), "--gains", "paper"]) == 0
    assert got[0] is None and got[1].b.tolist() == [15.0, 15.0, 15.0] and got[1].h.tolist() == [0.1, 0.1, 0.1]


@pytest.mark.parametrize("bad", ["missing", "foreign", "not_npz", "bad_shape"])
def test_plot_command_bad_input_is_one_line(tmp_path, capsys, bad):
    path = tmp_path / "run.npz"
    if bad == "foreign":
        np.savez(path, weights=np.zeros(3))
    elif bad == "not_npz":
        path.write_text("not an archive")
    elif bad == "bad_shape":
        s = _series()
        s["q"] = s["q"][:, :2]
        np.savez(path, **s)
    capsys.readouterr()
    code = cli.main(["plot", str(path), "--out", str(tmp_path / "figs")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("asmc: error: plot: ") and err.count("\n") == 1, err
    assert not (tmp_path / "figs").exists()


def test_linked_figures_come_from_asmc_figures():
    """Every figure the README and the docs pages link exists and is the file asmc figures wrote (listed in
    manifest.json with its sha256), and docs/figures holds nothing else: no figure drawn by hand, none stale."""
    import hashlib
    import json
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    files = json.loads((root / "docs/figures/manifest.json").read_text())["files"]
    pages = [("README.md", root)] + [(p.relative_to(root).as_posix(), root / "docs") for p in sorted((root / "docs").glob("*.md"))]
    linked = set()
    for doc, base in pages:
        for link in re.findall(r"\]\(((?:docs/)?figures/[^)]+)\)", (root / doc).read_text()):
            path = base / link
            assert path.is_file(), (doc, link)
            entry = files.get(path.name)
            assert entry is not None, (doc, link, "not drawn by asmc figures")
            assert entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest(), (link, "redrawn by hand?")
            linked.add(path.name)
    assert {"errors.png", "case3.gif", "tuning_heldout.png", "sweep_envelope.png"} <= linked
    on_disk = {p.name for p in (root / "docs/figures").iterdir() if p.name != "manifest.json"}
    assert on_disk == set(files), ("in docs/figures but not in the manifest", sorted(on_disk - set(files)),
                                   "in the manifest but missing", sorted(set(files) - on_disk))


def _sweep_folder(folder, n=3000):
    """A finished sweep's folder as asmc figures reads it: results.npz and sweep.json (no simulation)."""
    rng = np.random.default_rng(1)
    lam = rng.uniform(0.3, 1.0, (n, 3))
    ep = 1e-4 / lam.min(axis=1) ** 2 * rng.lognormal(0, 0.3, n)
    cols = {"index": np.arange(n), "lambda1": lam[:, 0], "lambda2": lam[:, 1], "lambda3": lam[:, 2],
            "ep_max_after_1s": ep, "iae_p": ep * 3, "fault_time": np.zeros(n), "diverged": np.arange(n) == 7}
    folder.mkdir()
    np.savez(folder / "results.npz", **cols)
    (folder / "sweep.json").write_text('{"n": %d, "seed": 0, "profile": "ideal", "fingerprint": "f00"}' % n)
    return folder


def _envelope_folder(folder, n=40):
    rng = np.random.default_rng(2)
    rows = [(c, p, i) for c in ("asmc", "smc") for p in ("ideal", "realistic") for i in range(n)]
    lam_min = np.tile(rng.uniform(0.3, 1.0, n), 4)
    folder.mkdir()
    np.savez(folder / "results.npz", controller=np.array([r[0] for r in rows]), profile=np.array([r[1] for r in rows]),
             index=np.array([r[2] for r in rows]), lam_min=lam_min, ep_max_after_1s=1e-3 / lam_min,
             diverged=np.zeros(len(rows), bool))
    return folder


def test_figures_command_draws_from_run_folders_and_records_them(tmp_path, capsys):
    """asmc figures --sweep / --envelope: the figures from the folders' tables, each listed in the manifest
    with its inputs' and its own sha256; a later call for other folders keeps the earlier entries."""
    import hashlib
    import json

    sweep = _sweep_folder(tmp_path / "sweep")
    env = _envelope_folder(tmp_path / "env")
    out = tmp_path / "figs"
    assert cli.main(["figures", "--out", str(out), "--sweep", str(sweep)]) == 0
    assert cli.main(["figures", "--out", str(out), "--envelope", str(env)]) == 0
    files = json.loads((out / "manifest.json").read_text())["files"]
    assert set(files) == {"sweep_envelope.png", "sweep_ep_distribution.png", "envelope_controllers.png"}
    for name, entry in files.items():
        _assert_png(out / name)
        assert entry["sha256"] == hashlib.sha256((out / name).read_bytes()).hexdigest()
    assert files["sweep_envelope.png"]["inputs"]["results.npz"] == hashlib.sha256(
        (sweep / "results.npz").read_bytes()).hexdigest()
    assert files["sweep_envelope.png"]["from"].startswith("asmc sweep --n 3000 --seed 0")


@pytest.mark.parametrize("flags,match", [
    (["--compare", "{tmp}"], "no history.json"),
    (["--sweep", "{tmp}"], "no results.parquet or results.npz"),
    (["--envelope", "{tmp}"], "no results.npz"),
    (["--tune", "{tmp}"], "no history.json"),
])
def test_figures_command_bad_folders_are_one_line(tmp_path, capsys, flags, match):
    capsys.readouterr()
    code = cli.main(["figures", "--out", str(tmp_path / "figs")] + [f.format(tmp=tmp_path) for f in flags])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("asmc: error: figures: ") and err.count("\n") == 1, err
    assert match in err, err
    assert not (tmp_path / "figs").exists()


def _tune_folders(tmp_path, with_times=True):
    """An asmc tune and an asmc tune-cmaes folder as asmc figures reads them (records only, no simulation)."""
    import json

    cfg = {"transform": "log", "reduce": "mean", "profile": "realistic", "horizon": 3.0, "seed": 0, "n_train": 16,
           "n_val": 8}
    t = (lambda k: {"elapsed_s": 10.0 + 5.0 * k}) if with_times else (lambda k: {})
    hist = {"config": cfg, "n_train": 16, "n_val": 8, "command": "asmc tune --config x",
            "history": [{"iteration": i, "loss": -0.1 * i, "val_loss": -0.08 * i if i % 2 == 0 else None, **t(i)}
                        for i in range(12)]}
    gens = [{"generation": k, "rollouts": (k + 1) * 8 * 16, "best_loss": -0.05 * k, "best_so_far": -0.05 * k,
             "best_val_loss": 0.02 * k, **t(k)} for k in range(10)]
    cma = {"config": cfg, "generations": gens, "popsize": 8, "final_val_loss": 0.18, "command": "asmc tune-cmaes --config x"}
    (tmp_path / "tune").mkdir()
    (tmp_path / "tune" / "history.json").write_text(json.dumps(hist))
    (tmp_path / "cma").mkdir()
    (tmp_path / "cma" / "cmaes.json").write_text(json.dumps(cma))
    return tmp_path / "tune", tmp_path / "cma"


def _texts_inside(fig):
    """Every title, axis label, legend entry and note of ``fig`` lies inside the saved canvas."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    texts = list(fig.texts) + ([fig._suptitle] if fig._suptitle is not None else [])
    for ax in fig.axes:
        texts += [ax.title, ax.xaxis.label, ax.yaxis.label] + list(ax.texts)
        if ax.get_legend() is not None:
            texts += list(ax.get_legend().get_texts())
    for text in texts:
        if text.get_visible() and text.get_text().strip():
            ext = text.get_window_extent(renderer)
            assert box.x0 - 1 <= ext.x0 and ext.x1 <= box.x1 + 1 and box.y0 - 1 <= ext.y0 and ext.y1 <= box.y1 + 1, \
                text.get_text()


@pytest.mark.parametrize("with_times", [True, False])
def test_cmaes_against_gradient_has_validation_and_wall_time_panels(tmp_path, monkeypatch, with_times):
    """Both panels (rollouts, wall time) with training and validation curves of both tuners; a record without
    wall times says so on panel (b) instead of drawing nothing silently. No text is cut off."""
    import json

    tune, cma = _tune_folders(tmp_path, with_times)
    adam = json.loads((tune / "history.json").read_text())
    # a trust-region record: its own rollout count (Jacobian passes and candidates), not Adam's
    trust = dict(adam, method="trust-region",
                 history=[dict(h, rollouts=400.0 * (i + 1)) for i, h in enumerate(adam["history"])])
    records = [json.loads((cma / "cmaes.json").read_text()), adam, trust]
    _assert_png(tuning_plots.curve_figure(records, tmp_path / "c.png"))
    captured = []
    monkeypatch.setattr(tuning_plots, "save_figure", lambda fig, path: captured.append(fig) or path)
    tuning_plots.curve_figure(records, tmp_path / "d.png")
    fig = captured[0]
    a, b = fig.axes
    assert len(a.get_lines()) == 6  # CMA-ES, Adam and the trust region, training and validation
    assert list(a.get_lines()[4].get_xdata()) == [400.0 * (i + 1) for i in range(12)]
    assert len(b.get_lines()) == (6 if with_times else 0)
    texts = [t.get_text() for t in b.texts]
    assert with_times or any("not recorded for: CMA-ES (population 8), Adam, trust region" in t for t in texts), texts
    _texts_inside(fig)
    plt.close(fig)


def test_figures_command_tuning_figures(tmp_path):
    import json

    tune, cma = _tune_folders(tmp_path)
    out = tmp_path / "figs"
    assert cli.main(["figures", "--out", str(out), "--tune", str(tune), "--compare", str(cma), str(tune)]) == 0
    files = json.loads((out / "manifest.json").read_text())["files"]
    assert set(files) == {"tuning_loss.png", "tuning_cmaes_vs_gradient.png"}
    assert files["tuning_cmaes_vs_gradient.png"]["from"].startswith("asmc tune-cmaes --config x")
    for name in files:
        _assert_png(out / name)
