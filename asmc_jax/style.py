"""One look for every figure: a colour-blind-safe palette with a line style per series.

Colours are Okabe & Ito's eight (*Color Universal Design*, 2008), which stay apart under the common
colour blindnesses (protan-, deutan-, tritanopia) and in greyscale print; every series also gets its own
line style, so two curves read apart without colour at all. Figures take their colours from here and
nowhere else (``asmc_jax.plots``: one run, sweeps and envelopes, tuning).

Roles, so that a colour means the same thing on every figure:
  actual (vermillion, solid) against desired (black, dashed); joints 1, 2, 3 (blue solid, vermillion
  dashed, bluish green dash-dot); x, y (blue, vermillion); the servo limit (black dotted, thick); the
  boundary layer +-h (a grey band); the fault onset (reddish purple, dash-dot); phase boundaries (grey,
  dotted); series of a comparison (``series(i)``: colour and dash together, then markers).
"""

from __future__ import annotations

import contextlib

# Okabe-Ito
BLACK = "#000000"
ORANGE = "#E69F00"
SKY = "#56B4E9"
GREEN = "#009E73"  # bluish green
YELLOW = "#F0E442"
BLUE = "#0072B2"
VERMILLION = "#D55E00"
PURPLE = "#CC79A7"  # reddish purple
GREY = "0.45"

#: The order of ``series(i)`` and of the default colour cycle: no yellow (too light on white).
PALETTE = (BLUE, VERMILLION, GREEN, ORANGE, PURPLE, SKY, BLACK)
DASHES = ("-", "--", "-.", ":", (0, (5, 1.5, 1, 1.5, 1, 1.5)), (0, (8, 2)), (0, (1, 1)))
MARKERS = ("o", "s", "^", "D", "v", "P", "X")

JOINT_COLORS = (BLUE, VERMILLION, GREEN)
JOINT_DASHES = ("-", "--", "-.")
AXIS_COLORS = (BLUE, VERMILLION)  # x, y

ACTUAL = dict(color=VERMILLION, linestyle="-")
DESIRED = dict(color=BLACK, linestyle="--", linewidth=1.2)
MEASURED = dict(color=SKY, linestyle="-")  # what the controller saw (encoder, velocity estimate)
LIMIT = dict(color=BLACK, linestyle=":", linewidth=1.6)  # servo torque limit
BAND = dict(color="0.82", alpha=0.6, linewidth=0)  # boundary layer +-h
FAULT = dict(color=PURPLE, linestyle="-.", linewidth=1.4)
PHASE = dict(color="0.55", linestyle=":", linewidth=0.9)
DENSITY_CMAP = "cividis"  # perceptually uniform and colour-blind safe
SEQUENTIAL_CMAP = "viridis"


def series(i: int) -> dict:
    """Line properties of the i-th series of a comparison: colour and dash change together, so 7 series
    differ in both; past 7 the marker tells them apart."""
    k = i % len(PALETTE)
    out = dict(color=PALETTE[k], linestyle=DASHES[k])
    if i >= len(PALETTE):
        out.update(marker=MARKERS[(i // len(PALETTE) - 1) % len(MARKERS)], markevery=0.1, markersize=4)
    return out


def joint(j: int) -> dict:
    """Line properties of joint j (0-based)."""
    return dict(color=JOINT_COLORS[j], linestyle=JOINT_DASHES[j])


def rc() -> dict:
    """rcParams every figure is drawn under (``context``): the palette as the default colour cycle, so that
    ``"C0"``, ``"C1"``... and unstyled lines are Okabe-Ito too. The cycle holds colours only: a line drawn
    without a style stays solid (dashes come from ``series``, ``joint`` and the roles, where meant)."""
    from cycler import cycler  # deferred with matplotlib, whose dependency it is: loaded when a figure is drawn

    return {"axes.prop_cycle": cycler(color=list(PALETTE)),
            "image.cmap": SEQUENTIAL_CMAP, "legend.framealpha": 0.9, "savefig.facecolor": "white"}


@contextlib.contextmanager
def context():
    """Draw under ``rc()`` (a matplotlib rc_context: nothing global is changed)."""
    import matplotlib.pyplot as plt  # deferred: matplotlib (heavy), loaded when a figure is drawn

    with plt.rc_context(rc()):
        yield


def overflow(fig) -> dict[str, float]:
    """How far (pixels, at the saved size and dpi) the drawn artists (labels, titles, tick labels, legends)
    reach outside the figure on each side: what ``savefig`` would cut off; {} if nothing. Draws the figure."""
    fig.canvas.draw()
    tight = fig.get_tightbbox(fig.canvas.get_renderer())  # inches
    dpi = fig.dpi
    w, h = fig.get_size_inches()
    sides = {"left": -tight.x0, "bottom": -tight.y0, "right": tight.x1 - w, "top": tight.y1 - h}
    return {k: round(v * dpi, 1) for k, v in sides.items() if v * dpi > 1.0}
