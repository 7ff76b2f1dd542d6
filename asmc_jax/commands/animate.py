"""``asmc animate``: a saved run as a GIF or MP4 (``plots.animate``), nothing simulated."""

from __future__ import annotations

from asmc_jax.commands import arguments as a
from asmc_jax.errors import InputError

COMMAND = "animate"
HELP = "a saved run as a GIF or MP4: the arm from above following the path, with a clock and the fault"
DESCRIPTION = """\
Animates a saved run (<name>_<engine>.npz of asmc reproduce or asmc validate
--save-series): the arm seen from above following the desired path, the tool
trace, a clock with the trajectory's phase and the fault's onset, and e_p(t)
with a cursor. --out FILE.gif (Pillow) or FILE.mp4 (needs ffmpeg). --fps
frames per second of the clip, --speed simulated seconds per clip second;
the frame count is about horizon * fps / speed, at most 20,000 (a GIF's frames
are held in memory: at most 1e9 pixels in all). --renderer mujoco uses
MuJoCo's renderer where an OpenGL context exists (MUJOCO_GL=egl or osmesa),
else falls back to the matplotlib drawing with a log line."""
EXAMPLE = "asmc animate runs/reproduce/case3_mjx.npz --out case3.gif"


def add_arguments(parser) -> None:
    parser.add_argument("run", metavar="RUN.npz", help="a run's time series")
    parser.add_argument("--out", required=True, metavar="FILE", help="the clip: FILE.gif or FILE.mp4 (ffmpeg)")
    parser.set_defaults(out_kind="file")
    parser.add_argument("--fps", type=float, default=20.0, help="frames per second of the clip")
    parser.add_argument("--speed", type=float, default=1.0, metavar="X",
                        help="simulated seconds per second of the clip (2: twice as fast, half the frames)")
    parser.add_argument("--dpi", type=int, default=80,
                        help="resolution: the frame is 9.6 x 4.6 inches at this dpi, in [20, 600]")
    parser.add_argument("--renderer", choices=("matplotlib", "mujoco"), default="matplotlib",
                        help="who draws the arm: matplotlib (any CPU) or MuJoCo's renderer (needs an OpenGL context: "
                             "MUJOCO_GL=egl or osmesa; falls back to matplotlib without one)")


def main(args) -> int:
    from asmc_jax.plots import animate  # deferred: matplotlib loads in ~1 s, only when a figure is drawn

    try:
        animate.animate(args.run, args.out, fps=args.fps, speed=args.speed, dpi=args.dpi, renderer=args.renderer,
                        log=a.log)
    except ValueError as exc:
        raise InputError(f"animate: {exc}") from None
    return 0
