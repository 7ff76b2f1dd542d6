"""``asmc animate``: a saved run as a GIF or MP4, the arm seen from above following the path.

From a run's npz (``asmc reproduce``, ``asmc validate --save-series``): the arm in the x0-y0 plane (links
a1, a2 to the wrist point p, the tool link a3 along n at phi = q1 + q2 + q3; lengths from
``asmc_jax.model.robot.NOMINAL``, the MJCF's), the desired path, the trace of p so far, the desired point
now, a clock with the phase, and the fault (lambda, from its onset); beside it e_p(t) on a log scale with
a cursor. Drawn by matplotlib (``FuncAnimation``; Pillow for GIF, ffmpeg for MP4), which works on any CPU.
``--renderer mujoco`` draws the arm with MuJoCo's own renderer instead, where an OpenGL context exists
(set ``MUJOCO_GL=egl`` on a GPU machine, ``osmesa`` for software GL); without one it falls back to the
matplotlib drawing and says so in one log line. Nothing is simulated again.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import mujoco
import numpy as np

from asmc_jax import style
from asmc_jax.model import robot
from asmc_jax.plots import common as plot_common
from asmc_jax.plots import run as run_plots
from asmc_jax.sim import series as sr

#: The frame, inches (the figure's size), and the resolutions and frame counts a clip may have: a frame of
#: 9.6 x 4.6 inches is 192 x 92 pixels at the lowest dpi and 5760 x 2760 at the highest; 20,000 frames are
#: 1000 s of clip at 20 fps. A GIF's frames are held in memory (4 bytes a pixel) until it is written: at most
#: GIF_PIXELS pixels in all (4 GB).
FRAME_INCHES = (9.6, 4.6)
DPI_RANGE = (20, 600)
MAX_FRAMES = 20_000
GIF_PIXELS = 10**9

PHASES = ((0.0, "phase 1: O to A"), (plot_common.PHASE_TIMES[0], "hold at A"),
          (plot_common.PHASE_TIMES[1], "phase 2: A to B"))


def frame_count(duration: float, fps: float, speed: float) -> float:
    """Frames of a clip of ``duration`` simulated seconds (``frame_indices`` draws at most this many)."""
    return max(2.0, math.floor(duration * fps / speed) + 1.0)


def check_clip(duration: float, fps: float, speed: float, dpi, gif_frames: int = 0) -> None:
    """ValueError (one line, naming the flag and its range) for a clip that cannot be drawn: --fps or --speed
    not a finite number > 0, --dpi outside ``DPI_RANGE``, more than ``MAX_FRAMES`` frames of a run of
    ``duration`` s, or a GIF of ``gif_frames`` beyond ``GIF_PIXELS``; checked before anything is drawn."""
    if not (math.isfinite(fps) and math.isfinite(speed) and fps > 0 and speed > 0):
        raise ValueError(f"--fps and --speed must be finite numbers > 0, got {fps:g} and {speed:g}")
    lo, hi = DPI_RANGE
    if isinstance(dpi, bool) or not isinstance(dpi, (int, np.integer)) or not lo <= dpi <= hi:
        raise ValueError(f"--dpi must be an integer in [{lo}, {hi}], got {dpi}")
    frames = frame_count(duration, fps, speed)
    if frames > MAX_FRAMES:
        raise ValueError(f"--speed {speed:g} at --fps {fps:g} makes {frames:.3g} frames of this {duration:.3g} s run; at "
                         f"most {MAX_FRAMES:,}: raise --speed (or lower --fps) to at least {duration * fps / MAX_FRAMES:.3g} "
                         "simulated seconds per clip second")
    pixels = gif_frames * FRAME_INCHES[0] * FRAME_INCHES[1] * dpi**2
    if pixels > GIF_PIXELS:
        raise ValueError(f"a GIF of {gif_frames} frames at --dpi {dpi} holds {pixels:.3g} pixels in memory, more than "
                         f"{GIF_PIXELS:.0e}: lower --dpi or the frame count (--fps, --speed), or write an .mp4")


def frame_indices(t: np.ndarray, fps: float, speed: float) -> np.ndarray:
    """Sample indices of the frames: one every speed / fps simulated seconds, the last sample included."""
    t = np.asarray(t, np.float64)
    n = int(frame_count(t[-1] - t[0], fps, speed))
    want = t[0] + np.arange(n) * speed / fps
    idx = np.clip(np.searchsorted(t, want), 0, len(t) - 1)
    return np.unique(np.append(idx, len(t) - 1))


def arm_points(q: np.ndarray, a=None) -> np.ndarray:
    """Base, joint 2, joint 3 (the wrist, p) and the tool tip in the plane, (N, 4, 2), m."""
    a = np.asarray(robot.NOMINAL.a if a is None else a, np.float64)
    phi = np.cumsum(np.asarray(q, np.float64), axis=-1)
    steps = a[None, :, None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1)  # (N, 3, 2)
    pts = np.cumsum(steps, axis=1)
    return np.concatenate([np.zeros((len(pts), 1, 2)), pts], axis=1)


def _phase(t: float) -> str:
    name = PHASES[0][1]
    for start, label in PHASES:
        if t >= start:
            name = label
    return name


class _MujocoFrames:
    """Top-view frames of the arm from MuJoCo's renderer (raises where no OpenGL context exists)."""

    def __init__(self, model_path=None, size=(360, 360)):
        self.model = robot.load_model(model_path)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, size[0], size[1])
        cam = mujoco.MjvCamera()
        cam.lookat[:] = (0.2, 0.15, 0.0)
        cam.distance, cam.elevation, cam.azimuth = 1.1, -90.0, 90.0
        self.camera = cam

    def __call__(self, q):
        self.data.qpos[:] = q
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()


def animate(run_path, out_path, fps: float = 20.0, speed: float = 1.0, dpi: int = 80, renderer: str = "matplotlib",
            log=lambda msg: None) -> dict:
    """Write the clip (module docstring); returns {"path", "frames", "writer", "renderer"}.
    ValueError (one line) for a bad input or an output type this machine cannot write."""
    import matplotlib  # deferred: matplotlib loads in ~1 s, only when a clip is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred, as above
    from matplotlib import animation  # deferred, as above

    out_path = Path(out_path)
    kind = out_path.suffix.lower()
    if kind not in (".gif", ".mp4"):
        raise ValueError(f"--out {str(out_path)!r}: give a .gif or an .mp4 file name")
    check_clip(0.0, fps, speed, dpi)  # the flags alone, before the run is read
    if kind == ".mp4" and not animation.FFMpegWriter.isAvailable():
        raise ValueError("--out .mp4 needs ffmpeg, which is not installed here: give a .gif file name instead")
    s = sr.checked(sr.load(run_path), sr.REQUIRED, optional=sr.MEASURED)
    t, q, p, p_des = s["t"], s["q"], s["p"], s["p_des"]
    check_clip(float(t[-1] - t[0]), fps, speed, dpi)
    ep = run_plots.position_error(s)
    idx = frame_indices(t, fps, speed)
    check_clip(float(t[-1] - t[0]), fps, speed, dpi, gif_frames=len(idx) if kind == ".gif" else 0)
    pts = arm_points(q)
    frames_mj = None
    if renderer == "mujoco":
        try:
            with warnings.catch_warnings():  # GLFW warns before failing where there is no display
                warnings.simplefilter("ignore")
                frames_mj = _MujocoFrames()
                frames_mj(q[0])
        except Exception as exc:  # no OpenGL context (no display, no EGL/OSMesa library): draw it ourselves
            log(f"animate: MuJoCo's renderer is not available here ({type(exc).__name__}: {str(exc)[:80]}); "
                "drawing with matplotlib (set MUJOCO_GL=egl or osmesa where a GL library exists)")
            frames_mj = None
    used = "mujoco" if frames_mj is not None else "matplotlib"
    ft = s.get("fault_time")
    lam = s.get("lam")
    fault_t = float(ft) if ft is not None else None

    with style.context():
        fig, (ax, ax_e) = plt.subplots(1, 2, figsize=FRAME_INCHES, width_ratios=[1.05, 1], layout="constrained")
        if frames_mj is not None:
            img = ax.imshow(frames_mj(q[idx[0]]))
            ax.set_axis_off()
            arm = tool = joints = trace = target = None
        else:
            reach = float(np.max(np.linalg.norm(pts, axis=-1)))
            ax.plot(p_des[:, 0], p_des[:, 1], **style.DESIRED, label="desired path", zorder=2)
            for name, (x, y) in plot_common.POINTS.items():
                ax.plot(x, y, "o", color=style.BLACK, markersize=3, zorder=3)
                ax.annotate(name, (x, y), xytext=(5, 4), textcoords="offset points", fontsize=9, fontweight="bold")
            (trace,) = ax.plot([], [], color=style.VERMILLION, linewidth=1.6, label="tool point p, so far", zorder=4)
            (arm,) = ax.plot([], [], color=style.BLUE, linewidth=5, solid_capstyle="round", zorder=5, label="links 1, 2")
            (tool,) = ax.plot([], [], color=style.ORANGE, linewidth=3, solid_capstyle="round", zorder=5,
                              label="tool link 3 (along n)")
            (joints,) = ax.plot([], [], "o", color=style.BLACK, markersize=5, zorder=6)
            (target,) = ax.plot([], [], "x", color=style.BLACK, markersize=7, mew=1.6, zorder=7, label="desired point now")
            lim = max(reach, 0.45) + 0.03
            ax.set_xlim(-0.12, lim)
            ax.set_ylim(-0.12, lim)
            ax.set_aspect("equal")
            ax.grid(True, alpha=0.3)
            ax.set_xlabel("$x_0$ (m)")
            ax.set_ylabel("$y_0$ (m)")
            ax.legend(loc="upper right", fontsize=7)
            img = None
        clock = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", ha="left", fontsize=10, family="monospace",
                        bbox=dict(boxstyle="round,pad=0.3", fc="white", ec="0.6", alpha=0.9), zorder=8)
        fault_txt = ax.text(0.02, 0.02, "", transform=ax.transAxes, va="bottom", ha="left", fontsize=9,
                            color=style.PURPLE, fontweight="bold", zorder=8)
        ax.set_title(f"{Path(run_path).stem}: top view", fontsize=10)

        ax_e.semilogy(t, plot_common.positive(ep), color=style.VERMILLION, linewidth=0.8)
        plot_common.log_limits(ax_e, ep)
        plot_common.time_axis(ax_e, t, "$e_p = |p_d - p|$ (m, log)")
        if fault_t is not None and t[0] < fault_t < t[-1]:
            ax_e.axvline(fault_t, **style.FAULT, label="fault onset")
            ax_e.legend(loc="upper right", fontsize=8)
        cursor = ax_e.axvline(t[0], color=style.BLACK, linewidth=1.0)
        (dot,) = ax_e.plot([], [], "o", color=style.VERMILLION, markersize=4)
        ax_e.set_xlabel("time t (s)")
        ax_e.set_title("position error", fontsize=10)

        lam_txt = "" if lam is None else "λ = (" + ", ".join(f"{x:g}" for x in lam) + ")"

        def draw(k):
            i = idx[k]
            ti = float(t[i])
            if img is not None:
                img.set_data(frames_mj(q[i]))
            else:
                arm.set_data(pts[i, :3, 0], pts[i, :3, 1])
                tool.set_data(pts[i, 2:, 0], pts[i, 2:, 1])
                joints.set_data(pts[i, :3, 0], pts[i, :3, 1])
                trace.set_data(p[: i + 1, 0], p[: i + 1, 1])
                target.set_data([p_des[i, 0]], [p_des[i, 1]])
            clock.set_text(f"t = {ti:5.2f} s  {_phase(ti)}")
            if lam is not None and np.any(lam < 1.0):
                if fault_t is None or fault_t <= t[0]:
                    fault_txt.set_text(f"fault from t = 0: {lam_txt}")
                elif ti >= fault_t:
                    fault_txt.set_text(f"FAULT since {fault_t:g} s: {lam_txt}")
                else:
                    fault_txt.set_text(f"healthy; fault at {fault_t:g} s")
            cursor.set_xdata([ti, ti])
            dot.set_data([ti], [ep[i]] if ep[i] > 0 else [np.nan])
            return ()

        anim = animation.FuncAnimation(fig, draw, frames=len(idx), interval=1000.0 / fps, blit=False)
        writer = animation.PillowWriter(fps=fps) if kind == ".gif" else animation.FFMpegWriter(fps=fps)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        # the writers pick the format from the name's ending: the temporary file keeps it
        tmp = out_path.with_name(f".{out_path.stem}.{os.getpid()}.partial{kind}")
        try:
            anim.save(str(tmp), writer=writer, dpi=dpi)
            os.replace(tmp, out_path)  # atomic: a reader never sees half a clip
        finally:
            plt.close(fig)
            tmp.unlink(missing_ok=True)
    size = out_path.stat().st_size
    log(f"animate: wrote {out_path} ({len(idx)} frames at {fps:g} fps, {size / 1e6:.2f} MB, {used})")
    return {"path": out_path, "frames": len(idx), "writer": type(writer).__name__, "renderer": used, "bytes": size}
