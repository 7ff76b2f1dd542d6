"""The time series of a run: the names, shapes and units both engines record, and the one reader and
writer of a run's file (``<name>_<engine>.npz`` of ``asmc reproduce`` and ``asmc validate --save-series``).

A recorded batch is a dict of arrays (batch, n_steps, ...) with the names of ``FIELDS``; one run is
the same dict without the batch axis (``run_of``). A run's file holds its series, in the order of
``FIELDS``, and the per-run values of ``META`` (the gains' b and h, the fault, the servo limit, the
profile and controller names) that its figures need beside them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from asmc_jax.io import file_name_error, write_npz_atomic


@dataclasses.dataclass(frozen=True)
class Field:
    """One recorded series: ``columns`` per sample (None: a scalar per sample), its unit and meaning."""

    columns: int | None
    unit: str
    meaning: str


#: Every series a rollout records, in the order a run's file stores them. All have n_steps samples,
#: sample k at t_k = k T_c, the state at the start of control period k.
FIELDS: dict[str, Field] = {
    "t": Field(None, "s", "time of the control sample"),
    "q": Field(3, "rad", "joint angles"),
    "qd": Field(3, "rad/s", "joint speeds"),
    "q_des": Field(3, "rad", "desired joint angles"),
    "qd_des": Field(3, "rad/s", "desired joint speeds"),
    "qdd_des": Field(3, "rad/s^2", "desired joint accelerations"),
    "p": Field(2, "m", "end-effector position in the plane"),
    "p_des": Field(2, "m", "desired end-effector position"),
    "tau_c": Field(3, "N m", "controller torque"),
    "tau_a": Field(3, "N m", "torque applied to the plant, mean over the control period"),
    "z_hat": Field(3, "rad/s^2", "adaptive switching gain"),
    "qdd": Field(3, "rad/s^2", "mean joint acceleration over the control period"),
    "v": Field(2, "m/s", "end-effector velocity"),
    "v_des": Field(2, "m/s", "desired end-effector velocity"),
    "acc": Field(2, "m/s^2", "end-effector acceleration (from qdd)"),
    "acc_des": Field(2, "m/s^2", "desired end-effector acceleration"),
    "phi": Field(None, "rad", "end-effector orientation, the sum of the joint angles"),
    "phi_des": Field(None, "rad", "desired orientation"),
    "q_meas": Field(3, "rad", "joint angles the controller saw (encoder, noise)"),
    "qd_meas": Field(3, "rad/s", "joint speeds the controller saw (estimated)"),
    "tau_cmd": Field(3, "N m", "command after delay and servo limit"),
}
NAMES = tuple(FIELDS)
#: Series a run's file may lack (files written before the interface profiles recorded them); the figures
#: draw them where present. On an ideal plant they equal q, qd and tau_c.
MEASURED = ("q_meas", "qd_meas", "tau_cmd")
#: Series a run's file must hold: those the figures of one run draw.
REQUIRED = ("t", "q", "q_des", "qd", "qd_des", "p", "p_des", "v", "v_des", "acc", "acc_des", "phi", "phi_des",
            "tau_c", "tau_a", "z_hat")
#: Per-run values beside the series: name -> shape ("str": a name), unit.
META: dict[str, tuple[tuple[int, ...] | str, str]] = {
    "gain_b": ((3,), "1/s"), "gain_h": ((3,), "rad/s"), "lam": ((3,), "1"), "fault_time": ((), "s"),
    "torque_limit": ((3,), "N m"), "profile": ("str", ""), "controller": ("str", ""),
}


def of(**arrays) -> dict:
    """The series of ``FIELDS`` as a dict in their order; ValueError unless exactly those names are given."""
    if set(arrays) != set(NAMES):
        raise ValueError(f"series: expected the names of FIELDS, missing {sorted(set(NAMES) - set(arrays))}, "
                         f"unknown {sorted(set(arrays) - set(NAMES))}")
    return {k: arrays[k] for k in NAMES}


def shape(name: str, n_steps: int) -> tuple[int, ...]:
    """Shape of series ``name`` for one run of ``n_steps`` samples."""
    cols = FIELDS[name].columns
    return (n_steps,) if cols is None else (n_steps, cols)


def run_of(batch: dict, i: int) -> dict[str, np.ndarray]:
    """Run ``i`` of a recorded batch, the series of ``FIELDS`` it holds as NumPy arrays."""
    return {k: np.asarray(batch[k][i]) for k in NAMES if k in batch}


def path(out_dir, name: str, engine: str) -> Path:
    """A run's file: ``out_dir/<name>_<engine>.npz``; ValueError for a name that would leave ``out_dir``
    (``io.file_name_error``: scenarios refuse such names when they are read)."""
    error = file_name_error(name)
    if error is not None:
        raise ValueError(f"run name {name[:60]!r} {error}")
    return Path(out_dir) / f"{name}_{engine}.npz"


def clashes(runs) -> list[tuple[str, str, str]]:
    """(saved name, label, other label) for every two of ``runs`` ((saved name, label) pairs: the name ``path``
    takes, and what the run is) that would write one file: a scenario "a" under the realistic profile, saved
    as "a_realistic", beside a scenario named "a_realistic". (Two engines never share a file: the engine ends
    the name.)"""
    seen, out = {}, []
    for name, label in runs:
        if name in seen:
            out.append((name, seen[name], label))
        else:
            seen[name] = label
    return out


def save(file, run: dict, meta: dict | None = None) -> None:
    """Write one run's series (all of ``FIELDS``; those of ``MEASURED`` where present) and ``meta`` to
    ``file`` (.npz, atomically)."""
    missing = [k for k in NAMES if k not in run and k not in MEASURED]
    if missing:
        raise ValueError(f"series: missing key(s) {', '.join(repr(k) for k in missing)}")
    write_npz_atomic(file, **{k: np.asarray(run[k]) for k in NAMES if k in run}, **(meta or {}))


def save_batch(out_dir, names, engine: str, batch: dict, meta: list[dict] | None = None) -> list[Path]:
    """``save`` run i of ``batch`` as ``path(out_dir, names[i], engine)`` with ``meta[i]``; the paths."""
    paths = []
    for i, name in enumerate(names):
        paths.append(path(out_dir, name, engine))
        save(paths[-1], run_of(batch, i), meta[i] if meta else None)
    return paths


def checked(run: dict, keys=REQUIRED, what: str = "series", optional=()) -> dict:
    """Float64 arrays of ``keys`` (and of those ``optional`` keys present) from ``run``, plus the run's
    ``META`` where present; ValueError naming a missing key or a bad shape."""
    if not hasattr(run, "keys"):
        raise ValueError(f"{what}: expected a dict of arrays, got {type(run).__name__}")
    missing = [k for k in keys if k not in run]
    if missing:
        raise ValueError(f"{what}: missing key(s) {', '.join(repr(k) for k in missing)}")
    present = list(keys) + [k for k in optional if k in run and k not in keys]
    try:
        out = {k: np.asarray(run[k], dtype=np.float64) for k in present}
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: a series is not numeric ({exc})") from None
    n = out["t"].shape[0] if out["t"].ndim == 1 else None
    if n is None or n < 2:
        raise ValueError(f"{what}: key 't' must be a 1-D array of at least 2 samples, got shape {out['t'].shape}")
    for k in present:
        field = FIELDS.get(k)
        want = (n,) if field is None or field.columns is None else (n, field.columns)
        if out[k].shape != want:
            raise ValueError(f"{what}: key {k!r} has shape {out[k].shape}, expected {want}")
    for k, (want, _) in META.items():
        if k not in run:
            continue
        v = np.asarray(run[k])
        if want == "str":
            out[k] = str(v)
            continue
        v = np.asarray(v, dtype=np.float64)
        if v.shape != want:
            raise ValueError(f"{what}: key {k!r} has shape {v.shape}, expected {want}")
        out[k] = v
    return out


def load(file) -> dict:
    """The arrays of a saved run (any .npz with ``REQUIRED``), checked; ValueError in one line for a
    missing, unreadable or foreign file."""
    file = Path(file)
    if not file.is_file():
        raise ValueError(f"{str(file)!r}: no such file")
    try:
        with np.load(file, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile.BadZipFile, OSError, ValueError (pickled objects)
        raise ValueError(f"{str(file)!r} is not a readable .npz of arrays ({type(exc).__name__}: {exc})") from None
    missing = [k for k in REQUIRED if k not in raw]
    if missing:
        raise ValueError(f"{str(file)!r} is not a saved run: missing key(s) {', '.join(missing)} (a run's npz from "
                         "asmc reproduce or asmc validate --save-series has them)")
    checked(raw, REQUIRED, what=repr(str(file)), optional=MEASURED)
    return raw
