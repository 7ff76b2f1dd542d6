"""Sustained oscillation in a recorded run: a limit cycle that every other metric averages away.

A run can track well on average and still leave the drives ringing (a sliding mode caught in a cycle
after a saturation, say). ``tone`` finds the strongest sinusoid of a signal in a frequency band over a
window: the content slower than the band fitted and removed (so the slow torque the
path itself asks for does not count), the peak of the Hann-windowed spectrum of what is left, its frequency
refined by a parabola through the log-magnitudes around it, then the amplitude by least squares of a
sinusoid at that frequency together with the slow content. The
amplitude is the sinusoid's amplitude averaged over the window: a ringing that dies out within it counts
for the part of the window it lasts. ``from_series`` takes the strongest over windows of ``WINDOW`` s,
``HOP`` s apart, from 1 s on (after the start from rest), so a limit cycle that lasts a few seconds of a
10 s run counts at its full amplitude.

``from_series`` applies it to the command tau_c and the joint error q_des - q of a run, per joint and window:

  tau_osc, tau_osc_hz  the amplitude of tau_c (N m) on the joint where it is largest against the drive's
                       rated torque, and its frequency (Hz)
  e_osc, e_osc_hz      the largest amplitude of q_des - q (rad) over the joints, and its frequency
  oscillating          some joint's tau_c amplitude is at least ``OSC_TOL`` of its drive's rated torque
                       (``REALISTIC_TORQUE_LIMIT``, the servo limits of the realistic profile)

These need the series, so the C engine always gives them and MJX where it records (validate, reproduce);
a sweep, which records nothing, does not.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from asmc_jax.scenario.interface import REALISTIC_TORQUE_LIMIT

#: The band searched, Hz: above the path's own content (its segments last 2/3 s and more), below the
#: switching at the control rate that ``tau_tv`` already measures.
BAND_HZ = (2.0, 50.0)
#: A run is ``oscillating`` when some joint's tau_c amplitude reaches this fraction of its rated torque.
OSC_TOL = 0.05
#: The windows start here, s (the metrics' settle time: the start from rest is over).
START = 1.0
#: Each window's length and the step between windows, s: a limit cycle that lasts a window counts at its
#: full amplitude (a window long enough to resolve the band's lower edge: 4 cycles of it).
WINDOW = 2.0
HOP = 1.0
SERIES_METRICS = ("tau_osc", "tau_osc_hz", "e_osc", "e_osc_hz")
SERIES_UNITS = {"tau_osc": "N m", "tau_osc_hz": "Hz", "e_osc": "rad", "e_osc_hz": "Hz"}


@functools.lru_cache(maxsize=8)
def _slow_projector(n: int, dt: float, below: float) -> np.ndarray:
    """(n, m) orthonormal columns spanning what is slower than ``below`` Hz over n samples dt apart: a
    quadratic and the Fourier pairs of the window's harmonics under ``below`` (what the path asks for and
    its trend). Cached: every channel of every run of a batch shares its window."""
    span = n * dt
    s = np.arange(n) * dt
    cols = [np.ones(n), s / span, (s / span) ** 2]
    for k in range(1, int(below * span) + 1):
        w = 2 * math.pi * k / span
        cols += [np.cos(w * s), np.sin(w * s)]
    q, _ = np.linalg.qr(np.stack(cols, axis=1))
    q.setflags(write=False)
    return q


def tone(t: np.ndarray, x: np.ndarray, band=BAND_HZ) -> tuple[float, float]:
    """(amplitude, frequency Hz) of the strongest sinusoid of ``x`` (sampled at the uniform times ``t``, s) in
    ``band``; (0, NaN) where the window is too short to resolve the band, (NaN, NaN) where ``x`` is not finite.

    The content under 0.75 x the band's lower edge is fitted and removed first (``_slow_projector``), so that
    a slow torque many times the tone's amplitude does not leak into it; the amplitude is then the least
    squares fit of a sinusoid to what is left, both fitted together in effect (the sinusoid's columns are
    taken orthogonal to the slow ones)."""
    t, x = np.asarray(t, np.float64), np.asarray(x, np.float64)
    if not np.all(np.isfinite(x)):
        return math.nan, math.nan
    n = x.size
    if n < 8:
        return 0.0, math.nan
    dt = float(round((t[-1] - t[0]) / (n - 1), 12))
    span = n * dt
    freqs = np.fft.rfftfreq(n, dt)
    inband = np.flatnonzero((freqs >= band[0]) & (freqs <= band[1]))
    if inband.size < 3 or 4 / span > band[0]:  # the window must resolve the band's lower edge
        return 0.0, math.nan
    slow = _slow_projector(n, dt, 0.75 * band[0])
    residual = x - slow @ (slow.T @ x)
    mag = np.abs(np.fft.rfft(residual * np.hanning(n)))
    k = int(inband[np.argmax(mag[inband])])
    f = freqs[k]
    if 0 < k < mag.size - 1 and min(mag[k - 1: k + 2]) > 0:  # parabola through the log-magnitudes
        a, b, c = np.log(mag[k - 1: k + 2])
        den = a - 2 * b + c
        if den < 0:
            f += 0.5 * (a - c) / den * (freqs[1] - freqs[0])
    f = min(max(f, band[0]), band[1])
    w = 2 * math.pi * f
    s = np.arange(n) * dt
    pair = np.stack([np.cos(w * s), np.sin(w * s)], axis=1)
    pair -= slow @ (slow.T @ pair)
    coef, *_ = np.linalg.lstsq(pair, residual, rcond=None)
    return float(math.hypot(coef[0], coef[1])), float(f)


def _windows(t: np.ndarray, start: float):
    """Index slices of the ``WINDOW`` s windows from ``start`` on, ``HOP`` s apart (the last one ends at the run's
    end); none where the run is shorter than one window after ``start``."""
    dt = t[1] - t[0] if t.size > 1 else 1.0
    n = int(round(WINDOW / dt))
    first = int(np.searchsorted(t, start - 1e-9))
    if t.size - first < n:
        return []
    starts = list(range(first, t.size - n + 1, max(1, int(round(HOP / dt)))))
    if starts[-1] != t.size - n:
        starts.append(t.size - n)
    return [slice(i, i + n) for i in starts]


def from_series(series: dict, start: float = START) -> dict:
    """The oscillation metrics of one recorded run (module doc): the strongest tone of any ``WINDOW`` s window
    from ``start`` on. NaN (and not oscillating) where the run is shorter than one window after ``start``."""
    t = np.asarray(series["t"], np.float64)
    windows = _windows(t, start)
    out = {}
    for key, signal in (("tau", np.asarray(series["tau_c"], np.float64)),
                        ("e", np.asarray(series["q_des"], np.float64) - np.asarray(series["q"], np.float64))):
        # (amplitude, frequency) per window and joint; the torque judged per drive against its rating
        tones = np.array([[tone(t[w], signal[w, j]) for j in range(signal.shape[-1])] for w in windows]).reshape(-1, 2)
        scale = np.tile(np.asarray(REALISTIC_TORQUE_LIMIT) if key == "tau" else np.ones(3), len(windows))
        rank = tones[:, 0] / scale if tones.size else np.array([])
        if not np.isfinite(rank).any():
            out[f"{key}_osc"], out[f"{key}_osc_hz"] = math.nan, math.nan
            if key == "tau":
                out["oscillating"] = False
            continue
        i = int(np.nanargmax(rank))
        out[f"{key}_osc"], out[f"{key}_osc_hz"] = float(tones[i, 0]), float(tones[i, 1])
        if key == "tau":
            out["oscillating"] = bool(rank[i] >= OSC_TOL)
    return out
