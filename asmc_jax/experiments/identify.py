"""How much torque has each drive lost, and since when? Fault identification from a logged run
(``asmc identify``).

A log holds what a real cell records: the control sample times t_k, the measured joint angles q_k (encoder
readings) and the controller's torque commands tau_c,k; the cell declares its interface profile (delay, servo
limit, current-loop lag: ``asmc_jax.scenario.interface``). Nothing else is read, even where a saved run carries
the true torque, the fault or the plant's scales.

Model. The plant is the simulator's own (``asmc_jax.sim.step.substep``: the lag of the held command, the fault
of eq. (2), the Table 2 friction, the engine's physics step), driven by the logged commands after the
declared delay and limit (both plant-independent, so computed once from the log, as is the lag's state at
each sample). Its unknowns are

  theta = (lambda_1..3, the friction scale[, each link's mass, centre-of-mass and inertia scale]) and the
          fault's onset t_f

(lambda applies from t_f on, 1 before). The plant's nine scales (``PLANT``) are fitted under a Gaussian prior
around the nominal model, of the standard deviation of a uniform within 1 +- ``plant_tolerance``: scaling
lambda, the friction and every mass and inertia together leaves the response unchanged, so without a healthy
stretch of log (lambda = 1) only the prior settles that common scale, and the intervals then carry it.

Windows. The log is cut into windows of ``window`` s; each restarts the simulation from its own initial
angles and speeds x0_w (6 nuisance values, started from the measured angles and a local fit of their rate
and fitted with theta), so an error in theta does not integrate over the whole run. The fit minimises

  sum_w sum_k |q_sim,w(t_k; theta, x0_w) - q_meas(t_k)|^2

(plus the prior's sum_i P_i (theta_i - 1)^2, P_i = s^2 / sd^2, s^2 the residual variance) by
Levenberg-Marquardt, theta held within its physical range (``theta_bounds``: lambda in [0, 1], no scale
negative); the Jacobian is forward mode, one tangent per unknown of a window (theta's and its own six),
vmapped over windows; the normal equations are solved on the host in float64. Windows where the fit stalls
(a joint sticking) are left out in three stages (``OUTLIER_JACOBIAN``, ``OUTLIER_RESIDUAL``, ``TRIM``).

Onset and starting point. A step at a control sample is not a smooth parameter, and Levenberg-Marquardt needs
a start near the answer. The torque balance, a linear least-squares problem on the log alone, proposes onsets
and starts each fit: lambda(t) tau_app = tau_rb + s tau_f1 at every sample, tau_rb the nominal plant's inverse
dynamics at the measured angles and their differences (smoothed where the encoder quantises: ``rates``),
tau_f1 the Table 2 friction, tau_app the drive's torque (``balance_inputs``, ``torque_balance``). Every window
boundary is tried as the onset, healthy drives before it (lambda = 1) and one fitted lambda after
(``onset_window``; a boundary that does not beat "healthy throughout" by a BIC-like margin means the fault, if
any, is there from the start), and the boundary where a free lambda on either side changes most
(``change_point``); both are refined to the control sample (``onset_scan``). The balance keeps the plant
nominal (``torque_balance`` says why), so a plant error of 20% can read as a fault: the window fit judges.
It fits the balance's onset first; where that fit does not reach the log's noise (``REACHED``; a misplaced onset
leaves residuals of many times it in the windows it mislabels), it fits the boundary at which each window's own
lambda changes (``window_lambdas``, ``window_change``), then the balance's other proposals (``onset_candidates``),
up to ``CANDIDATES`` fits, and the least residual variance wins. Its onset is refined to the control sample by the
window fit itself (``onset_profile``, each window's start refitted for every candidate sample, the scan moving
on while the best sample lies in a neighbouring window) and the fit resumed there.

Uncertainty. Two covariances of theta: s^2 (J^T J + P)^-1 (the theta block, nuisances included in J, s^2 =
SSR / (n - p), P the prior's precision), which treats the residuals as white, and the jackknife over the
windows (``window_robust_deviations``), which holds where they are not. Each standard
deviation is the larger of the two; the interval is the estimate +- t sd (Student's t of ``confidence`` on the
kept windows less one). A value whose half-width exceeds ``max_half_width`` (or whose column of J vanishes: a
drive the log never exercised) is reported as not identifiable. The onset's interval is the set of candidate
samples whose score lies within z^2 s^2 of the best in ``onset_profile`` (a profile interval).

What the method cannot see is documented in docs/identify.md: with the fault present from the start, lambda
is known only as well as the plant's common scale, that is to the declared tolerance; a plant further from
the nominal model than declared biases lambda with intervals too narrow to show it.
"""

from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import math
import statistics
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy import stats

from asmc_jax.compile_cache import cached_program, host_cores, programs_dir
from asmc_jax.errors import InputError
from asmc_jax.model import friction as fr
from asmc_jax.model.robot import body_ids, model_digest, quiet_import
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import plants
from asmc_jax.scenario.scenarios import Scenario, ScenarioError
from asmc_jax.sim import step
from asmc_jax.sim.scan import forward_columns, tangent_from_start
from asmc_jax.sim.demand import inverse_dynamics
from asmc_jax.sim.step import SimConfig

with quiet_import():
    from mujoco import mjx


class LogError(InputError):
    """A log file is malformed; the message names the file and the field."""


#: The columns of a CSV log, in order (units: s, rad, N m).
CSV_COLUMNS = ("t", "q1", "q2", "q3", "tau1", "tau2", "tau3")
#: The plant's scales, in theta's order after the fault and the friction: each link's mass, centre of mass and
#: inertia (the scenario format's ``mass_scale``, ``com_scale``, ``inertia_scale``).
PLANT = tuple(f"{kind}_scale{i}" for kind in ("mass", "com", "inertia") for i in (1, 2, 3))
#: The unknowns of theta, in order; the plant's scales only where ``IdentifySpec.plant_tolerance`` > 0.
THETA = ("lambda1", "lambda2", "lambda3", "friction_scale", *PLANT)


@dataclasses.dataclass(frozen=True)
class Log:
    """What a cell records: ``t`` (n,) s, uniformly sampled; ``q`` (n, 3) measured joint angles, rad; ``tau``
    (n, 3) the controller's torque commands, N m (before the interface's delay and limit); ``profile``: the
    declared interface profile, a ``Scenario`` holding only it (its name is the log's); ``history`` (h, 3): the
    commands logged before t[0], N m, where the log was cut from a longer one (``cut``), so that the drive's
    delayed command and current-loop state at t[0] are known (``drive_inputs``); none for a log as recorded."""

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    profile: Scenario
    history: np.ndarray | None = None

    @property
    def period(self) -> float:
        return float(self.t[1] - self.t[0])

    def cut(self, start: float | None = None, end: float | None = None) -> "Log":
        """The samples with start <= t <= end (s); an error where fewer than two remain."""
        keep = np.ones(len(self.t), bool)
        if start is not None:
            keep &= self.t >= start - 1e-9
        if end is not None:
            keep &= self.t <= end + 1e-9
        if keep.sum() < 2:
            raise LogError(f"log {self.profile.name!r}: no samples between {start} and {end} s")
        before = self.tau[:int(np.argmax(keep))]
        history = before if self.history is None else np.concatenate([self.history, before])
        return dataclasses.replace(self, t=self.t[keep], q=self.q[keep], tau=self.tau[keep], history=history)


def check_log(t, q, tau, profile: Scenario, where: str) -> Log:
    """A ``Log`` of the arrays, or a one-line ``LogError`` naming the field: finite numbers of the right shapes,
    times increasing with one spacing (the control period)."""
    t, q, tau = (np.asarray(x, np.float64) for x in (t, q, tau))
    if t.ndim != 1 or len(t) < 2:
        raise LogError(f"{where}: field 't' must be a 1-D series of at least 2 samples, got shape {t.shape}")
    n = len(t)
    for name, x in (("q", q), ("tau", tau)):
        if x.shape != (n, 3):
            raise LogError(f"{where}: field {name!r} must have shape ({n}, 3) (one column per joint), got {x.shape}")
    for name, x in (("t", t), ("q", q), ("tau", tau)):
        bad = ~np.isfinite(x)
        if bad.any():
            raise LogError(f"{where}: field {name!r} must be finite; sample {int(np.argwhere(bad)[0][0])} is not")
    dt = np.diff(t)
    period = float(np.median(dt))
    if not period > 0 or np.max(np.abs(dt - period)) > 1e-6 * period + 1e-12:
        k = int(np.argmax(np.abs(dt - period)))
        raise LogError(f"{where}: field 't' must increase with one spacing (the control period); step {k} is "
                       f"{dt[k]:.6g} s, the median {period:.6g} s")
    return Log(t=t, q=q, tau=tau, profile=profile)


def read_log(path: str | Path, profile: Scenario | None = None) -> Log:
    """The log in ``path``: a run saved by ``asmc validate --save-series`` or ``asmc reproduce`` (its ``t``,
    ``q_meas`` (``q`` where it has none: an ideal plant measures exactly) and ``tau_c``), any .npz with arrays
    ``t``, ``q`` and ``tau``, or a CSV with the header ``t,q1,q2,q3,tau1,tau2,tau3``. ``profile``: the declared
    interface; by default the .npz's ``profile`` entry, else ideal."""
    path = Path(path)
    where = f"log {str(path)!r}"
    if not path.is_file():
        raise LogError(f"{where}: no such file")
    if path.suffix.lower() == ".csv":
        t, q, tau, declared = *_read_csv(path, where), None
    else:
        try:
            with np.load(path, allow_pickle=False) as z:
                raw = {k: z[k] for k in z.files}
        except Exception as exc:  # BadZipFile, OSError, ValueError (pickled objects)
            raise LogError(f"{where}: not a readable .npz of arrays or a .csv ({type(exc).__name__}: {exc})") from None
        if "tau_c" in raw:  # a saved run: what its controller saw and commanded
            q_key, tau_key = ("q_meas" if "q_meas" in raw else "q"), "tau_c"
        else:
            q_key, tau_key = "q", "tau"
        missing = [k for k in ("t", q_key, tau_key) if k not in raw]
        if missing:
            raise LogError(f"{where}: missing field(s) {missing}; a log holds t (s), q (n, 3) rad and tau (n, 3) N m "
                           "(or a saved run's t, q_meas and tau_c)")
        t, q, tau = raw["t"], raw[q_key], raw[tau_key]
        declared = str(raw["profile"]) if "profile" in raw else None
    if profile is None:
        try:
            profile = Scenario(name=path.stem, profile=declared or "ideal")
        except ScenarioError as exc:
            raise LogError(f"{where}: field 'profile': {exc}") from None
    return check_log(t, q, tau, profile, where)


def _read_csv(path: Path, where: str):
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{where}: cannot read ({type(exc).__name__}: {exc})") from None
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows or tuple(c.strip() for c in rows[0]) != CSV_COLUMNS:
        got = ",".join(rows[0]) if rows else "nothing"
        raise LogError(f"{where}: the header must be {','.join(CSV_COLUMNS)}, got {got!r}")
    data = []
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(CSV_COLUMNS):
            raise LogError(f"{where}: row {i} has {len(r)} values, expected {len(CSV_COLUMNS)}")
        try:
            data.append([float(x) for x in r])
        except ValueError:
            raise LogError(f"{where}: row {i} holds a value that is not a number: {r!r}") from None
    if not data:
        raise LogError(f"{where}: no samples after the header")
    a = np.asarray(data)
    return a[:, 0], a[:, 1:4], a[:, 4:7]


@dataclasses.dataclass(frozen=True)
class IdentifySpec:
    """The fit (module doc). ``window``: window length, s; ``plant_tolerance``: how far the plant may be from the
    nominal model, relative: each link's mass, centre-of-mass and inertia scale is taken as uniform within
    1 +- ``plant_tolerance`` (a Gaussian prior of that standard deviation, tolerance / sqrt(3), is fitted with
    them), 0 for the nominal plant itself (the scales not fitted); ``onset``: "search", or a fixed onset time
    (s) from the log's start; ``iterations``: most LM steps per fit; ``confidence``: of the intervals;
    ``max_half_width``: above it a value is not identifiable."""

    window: float = 0.1
    plant_tolerance: float = 0.2
    onset: str | float = "search"
    iterations: int = 30
    confidence: float = 0.95
    max_half_width: float = 0.1

    def __post_init__(self):
        if not (isinstance(self.window, (int, float)) and math.isfinite(self.window) and self.window > 0):
            raise InputError(f"identify.window: must be a finite number > 0 s, got {self.window!r}")
        if self.onset != "search" and not (isinstance(self.onset, (int, float)) and not isinstance(self.onset, bool)
                                           and math.isfinite(self.onset) and self.onset >= 0):
            raise InputError(f"identify.onset: must be 'search' or a time >= 0 s, got {self.onset!r}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 1:
            raise InputError(f"identify.iterations: must be an integer >= 1, got {self.iterations!r}")
        if not (isinstance(self.confidence, float) and 0.5 <= self.confidence < 1):
            raise InputError(f"identify.confidence: must lie in [0.5, 1), got {self.confidence!r}")
        t = self.plant_tolerance
        if isinstance(t, bool) or not (isinstance(t, (int, float)) and math.isfinite(t) and 0 <= t < 1):
            raise InputError(f"identify.plant_tolerance: must lie in [0, 1) (relative), got {t!r}")
        for name in ("max_half_width",):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"identify.{name}: must be a finite number > 0, got {v!r}")

    @property
    def n_theta(self) -> int:
        return 4 + len(PLANT) if self.plant_tolerance > 0 else 4

    @property
    def plant_sd(self) -> float:
        """The prior's standard deviation of each plant scale: that of a uniform within 1 +- the tolerance."""
        return self.plant_tolerance / math.sqrt(3)

    @property
    def z(self) -> float:
        return statistics.NormalDist().inv_cdf(0.5 + self.confidence / 2)


def drive_inputs(log: Log, sim: SimConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tau_cmd, tau_m, mean), each (n, 3) N m: the command each period holds (the logged torque after the declared
    delay and servo limit, ``interface.command``'s rule), the current loop's lag state at each sample and the
    lag's mean output over each period (the torque a healthy drive applies). The lag is the drive's, not the
    plant's (``interface.lag_substep`` under the held commands from rest), so all three come from the log alone:
    from rest before its first sample, or where it was cut from a longer log, from the commands before the cut
    (``Log.history``)."""
    values = log.profile.interface_values()
    d = values["delay_steps"]
    h = 0 if log.history is None else len(log.history)
    tau = log.tau if not h else np.concatenate([log.history, log.tau])
    delayed = np.concatenate([np.zeros((d, 3)), tau[:len(tau) - d]]) if d else tau.copy()
    limit = np.inf if values["torque_limit"] is None else np.asarray(values["torque_limit"], np.float64)
    cmd = np.clip(delayed, -limit, limit)
    if values["actuator_time_constant"] is None:
        return cmd[h:], np.zeros_like(cmd[h:]), cmd[h:]
    tau_m, mean = np.zeros_like(cmd), np.zeros_like(cmd)
    beta, gamma = itf.lag_coefficients(np.float64(values["actuator_time_constant"]), sim.physics_timestep, xp=np)
    m = np.zeros(3)
    for k in range(len(cmd)):  # host side, once per log: the lag state does not depend on theta
        tau_m[k] = m
        for _ in range(sim.physics_substeps):
            applied, m = itf.lag_substep(m, cmd[k], beta, gamma)
            mean[k] += applied / sim.physics_substeps
    return cmd[h:], tau_m[h:], mean[h:]


def initial_rate(log: Log, starts: np.ndarray, span: int) -> np.ndarray:
    """(len(starts), 3) the joint speeds at the samples ``starts``: the slope at the start of a quadratic fit to
    the next ``span`` measured angles, rad/s (encoder steps average out over the fit)."""
    k = np.arange(span) * log.period
    basis = np.stack([np.ones(span), k, k**2], axis=1)
    pinv = np.linalg.pinv(basis)  # (3, span)
    return np.stack([pinv[1] @ log.q[s:s + span] for s in starts])


#: A fit whose residual RMS exceeds this many times the encoder's rounding RMS has stalled short of the
#: log's own noise: its values and intervals are not to be trusted (docs/identify.md).
STALLED = 3.0
#: A candidate onset's fit whose residual RMS (the windows that stalled left out) is within this many times the
#: log's noise has reached it, and no further onset is tried: a fit at the true onset comes to 1.0-1.1x the
#: encoder's rounding, and on a benchmark log an abrupt fault fitted as one from the start came to 2.6x.
REACHED = 1.5
#: The least residual variance the plant's prior is weighted with, rad^2 (1 microrad RMS, below a count of any
#: encoder in the profiles): an exact log's own (round-off) would leave the scales the log barely sees with
#: almost no prior, and Levenberg-Marquardt crawling along them.
S2_FLOOR = 1e-12
#: Windows per compiled program on the CPU (``Windows.jacobians``); on an accelerator a log's windows are padded
#: to a multiple of it.
BATCH = 8


#: The windows' programs by (robot, interface profile, window SimConfig, plant fitted): built once per process,
#: so that the logs identified one after another (a benchmark, the tests) trace them once.
_PROGRAMS: dict = {}


def window_programs(mj_model: mujoco.MjModel, profile: Scenario, sim_w: SimConfig, plant_free: bool) -> dict:
    """The jitted, window-vmapped programs of ``Windows`` for this robot, interface profile (its fault and name
    ignored), window (``sim_w``: the control period, the window's length as horizon) and choice of unknowns:
    {"programs": (jacobian, residual), "identity": what they are traced from (``compile_cache.cached_program``'s
    key), "kept": the programs as called, by (derivatives, precision, shapes)}; cached (the last few kept)."""
    profile = dataclasses.replace(profile, name="profile", fault_time=0.0)
    key = (model_digest(mj_model), profile, sim_w, plant_free)
    if key not in _PROGRAMS:
        while len(_PROGRAMS) >= 4:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        identity = {"program": "identify windows", "model": key[0], "profile": profile.to_json(),
                    "sim": sim_w.to_json(), "plant_free": plant_free}
        _PROGRAMS[key] = {"programs": _build_programs(mj_model, profile, sim_w, plant_free), "identity": identity,
                          "kept": {}}
    return _PROGRAMS[key]


def _build_programs(mj_model: mujoco.MjModel, profile: Scenario, sim_w: SimConfig, plant_free: bool):
    """The programs ``window_programs`` caches: theta = (lambda, friction scale[, the plant's scales])."""
    ids = body_ids(mj_model)
    model = step.put_configured(mj_model, sim_w)
    base = plants.plant_batch(mj_model, [profile], np.float64)
    base = jax.tree_util.tree_map(lambda x: x[0], base)
    with quiet_import():
        data0 = mjx.make_data(model, impl="jax")

    def simulate(theta, x0, cmd_w, t_w, tau_m0, onset):
        """q_sim (L, 3) of one window: its initial angles, then each period's end under the held command."""
        dtype = x0.dtype
        base_t = plants.cast_floats(base, dtype)
        ones = jnp.ones(3, dtype)
        scales = (theta[4:7], theta[7:10], theta[10:13]) if plant_free else (ones, ones, ones)
        mass, ipos, inertia = plants.inertial(base_t.body_mass, base_t.body_ipos, base_t.body_inertia, ids,
                                              *scales)
        plant = dataclasses.replace(base_t, body_mass=mass, body_ipos=ipos, body_inertia=inertia,
                                    lam=theta[:3], fault_time=onset,
                                    friction=plants.scaled_friction(base_t.friction, theta[3]))
        params = step.Params(model=plants.perturb(model, plant), plant=plant, gains=None, nominal=None)
        data = data0.replace(qpos=x0[:3].astype(dtype), qvel=x0[3:].astype(dtype))

        def period(c, xs):
            d, tm = c
            tk, ck = xs
            d, tm, _ = step.substep(params, sim_w, tk, ck, d, tm)
            return (d, tm), d.qpos

        carry = tangent_from_start((data, tau_m0), (theta, x0))  # one trace of the step (its docstring)
        _, qs = jax.lax.scan(period, carry, (t_w[:-1], cmd_w[:-1]))
        return jnp.concatenate([x0[None, :3], qs], axis=0)

    def residual(theta, x0, q_w, cmd_w, t_w, tau_m0, onset):
        """The window's residual, twice: the jvp differentiates the first and carries the second as its aux,
        so each window is simulated once for both."""
        r = (simulate(theta, x0, cmd_w, t_w, tau_m0, onset) - q_w).reshape(-1)
        return r, r

    def with_jacobian(theta, x0, q_w, cmd_w, t_w, tau_m0, onset):
        """(residual, d/dtheta, d/dx0) of one window (``forward_columns``: batched under the vmap over windows)."""
        _, dr, r = forward_columns(lambda th, x: residual(th, x, q_w, cmd_w, t_w, tau_m0, onset), (theta, x0))
        return r, dr[:theta.size].T, dr[theta.size:].T

    # every input per window (a shared theta is broadcast); the residual alone for a trial step, without tangents
    return jax.jit(jax.vmap(with_jacobian)), jax.jit(jax.vmap(lambda *a: residual(*a)[0]))


class Windows:
    """The log's windows and the compiled residual and Jacobian of a batch of them (module doc)."""

    def __init__(self, mj_model: mujoco.MjModel, log: Log, spec: IdentifySpec, sim: SimConfig):
        self.log, self.spec = log, spec
        self.length = int(round(spec.window / log.period))
        if self.length < 5:
            raise InputError(f"identify.window: must hold at least 5 control periods of {log.period:g} s, got "
                             f"{spec.window:g} s")
        count = len(log.t) // self.length
        if count < 2:
            raise InputError(f"identify: the log ({len(log.t)} samples, {log.t[-1] - log.t[0]:g} s) must hold at "
                             f"least two windows of {spec.window:g} s")
        self.starts = np.arange(count) * self.length
        self.sim = dataclasses.replace(sim, control_period=log.period, horizon=self.length * log.period)
        cmd, tau_m, _ = drive_inputs(log, self.sim)
        idx = self.starts[:, None] + np.arange(self.length)[None]
        self.q_meas, self.cmd, self.times = log.q[idx], cmd[idx], log.t[idx]
        self.tau_m0 = tau_m[self.starts]
        self.x0 = np.concatenate([log.q[self.starts], initial_rate(log, self.starts, min(self.length, 20))], axis=1)
        self.n_theta = spec.n_theta
        # on the CPU, chunks of BATCH windows shared among its cores (one program for logs of any length); on an
        # accelerator, every window at once, padded to a multiple of BATCH
        cpu = jax.default_backend() == "cpu"
        self.workers = host_cores() if cpu else 1
        self.chunk = BATCH if cpu else len(self.starts) + (-len(self.starts) % BATCH)
        self._programs = window_programs(mj_model, log.profile, self.sim, spec.plant_tolerance > 0)

    def _batch(self, rows):
        rows = np.asarray(rows)
        f = lambda a: jnp.asarray(a[rows])  # noqa: E731
        return f(self.q_meas), f(self.cmd), f(self.times), f(self.tau_m0)

    def jacobians(self, theta, x0, onsets, rows, derivatives: bool = True):
        """(residuals (rows, 3 L), d/dtheta (rows, 3 L, n_theta), d/dx0 (rows, 3 L, 6)), rad, for any number of rows
        (theta, x0 and onsets one per row); the residuals alone without ``derivatives`` (a fraction of the cost: no
        tangents). The rows run in chunks of ``chunk`` windows (the last padded with repeats of its last row,
        dropped again), so that every call runs one compiled program and logs of similar length share it; on the
        CPU, as many chunks at once as there are cores (``workers``), each from its own thread (XLA runs one
        program on one core: a window's tangents, 19 of them, cost 40 times its residual)."""
        rows = np.asarray(rows)
        n, size = len(rows), self.chunk
        theta, x0, onsets = (np.asarray(v) for v in (theta, x0, onsets))
        x64 = jax.config.jax_enable_x64  # thread-local: carried into the workers
        kept, which = self._programs["kept"], (derivatives, x64, size)

        def run(i):
            real = np.arange(i, min(i + size, n))
            take = np.concatenate([real, np.full(size - len(real), real[-1])])
            with jax.enable_x64(x64):
                args = (jnp.asarray(theta[take]), jnp.asarray(x0[take]), *self._batch(rows[take]),
                        jnp.asarray(onsets[take]))
                if which not in kept:  # traced once, or read back from the cache folder (``cached_program``)
                    fn = self._programs["programs"][0 if derivatives else 1]
                    kept[which] = cached_program(fn, args, {**self._programs["identity"], "derivatives": derivatives},
                                                 programs_dir())
                got = kept[which](*args)
            return [np.array(a[:len(real)], np.float64) for a in (got if derivatives else (got,))]

        starts = list(range(0, n, size))
        parts = []
        if which not in kept:  # the first chunk compiles the program, once, before the others run
            parts.append(run(starts.pop(0)))
        if len(starts) > 1 and self.workers > 1:
            with concurrent.futures.ThreadPoolExecutor(min(self.workers, len(starts))) as pool:
                parts += list(pool.map(run, starts))
        else:
            parts += [run(i) for i in starts]
        out = tuple(np.concatenate(a) for a in zip(*parts))
        return out if derivatives else out[0]

    def theta0(self) -> np.ndarray:
        return np.ones(self.n_theta)


#: A window whose theta-Jacobian is this many times the windows' median is left out of the fit: a joint
#: sticking at the breakaway friction makes the discretised response almost discontinuous in the friction and
#: the masses (derivatives of 1e10 and more beside residuals of 1e-5 rad), and one such window would freeze
#: every value it touches.
OUTLIER_JACOBIAN = 1e3
#: After the fit, a kept window whose residual RMS is this many times the kept windows' median is left out and
#: the fit resumed without it: a window that starts with a joint in the Coulomb term's steep band (|w| of a few
#: w_brk / 10) has an initial speed the angles barely determine, and its start can settle in a local minimum
#: whose residual (1e-7 rad in a noise-free log) then biases theta for every window.
OUTLIER_RESIDUAL = 10.0


#: After that, a kept window whose squared residual exceeds this many times both the kept windows' median and
#: the one the noise alone would leave is left out too, and the fit resumed once more, keeping at least half the
#: windows: where a joint crawls near the breakaway speed, whether it sticks within the window hangs on its
#: start to a few micro-rad/s, so even the true plant and a refitted start can leave 10x the noise there. Such
#: windows pulled lambda off by 0.02 on a log whose other windows fit to the encoder's rounding.
TRIM = 2.0


def stalled_windows(r: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(windows,) bool: the kept windows whose residual RMS exceeds ``OUTLIER_RESIDUAL`` times the kept windows'
    median (``r`` (windows, 3 L), rad)."""
    rms = np.sqrt((r * r).mean(axis=1))
    return keep & (rms > OUTLIER_RESIDUAL * np.median(rms[keep]))


def residual_variance(cost: float, keep: np.ndarray, rows_per_window: int, n_theta: int) -> float:
    """s^2 = SSR / (n - p) of the window fit (rad^2): n the residuals of the kept windows, p theta's values and
    each kept window's six starting values."""
    kept = int(np.sum(keep))
    return cost / max(kept * rows_per_window - n_theta - 6 * kept, 1)


#: A step that moves every value of theta by less than this fraction of its standard deviation ends the fit:
#: in a valley the log barely determines (the plant's scales trading against each other under their prior),
#: Levenberg-Marquardt crawls on for tens of steps, each moving the estimates far less than their uncertainty.
STEP_TOLERANCE = 0.05


def theta_bounds(n_theta: int) -> tuple[np.ndarray, np.ndarray]:
    """theta's physical range (lower, upper): a drive delivers a fraction lambda in [0, 1] of its command (eq. 2),
    and neither the friction scale nor a plant scale is negative. The bound matters where the fault is there
    from the start: scaling lambda, the friction and every mass and inertia together leaves the motion unchanged,
    and unbounded fits drifted along that valley to lambda of 1.1 to 1.9."""
    upper = np.full(n_theta, np.inf)
    upper[:3] = 1.0
    return np.zeros(n_theta), upper


def _lm_shared(win: Windows, theta, x0, onset, iterations, log_fn=lambda msg: None, keep=None, prior=None, at=None):
    """Levenberg-Marquardt on theta (shared by the windows) and each window's x0, over the windows (of ``keep``
    where given) whose Jacobian is not an outlier (``OUTLIER_JACOBIAN``, judged at the start and at every step
    taken; a window once left out stays out, and is no longer simulated). ``prior`` (n_theta,): the precision of a
    Gaussian prior around 1 on each value, in the residuals' units (rad^2 per unit^2; 0 where there is none): the
    cost is the squared residuals plus sum_i prior_i (theta_i - 1)^2. theta stays within ``theta_bounds``: a value
    at a bound that the gradient pushes beyond it is held for that step, and every step is clipped to the bounds.
    ``at``: the last return's (theta, x0, windows), reused where this call starts at its theta and x0 (a stage
    that resumes where the one before ended, with fewer windows) instead of simulating them again.

    Returns (theta, x0, cost (the residuals' alone), J (dense: theta's columns, then 6 per window), residuals
    (windows, 3 L), the kept windows (bool), LM steps taken, (theta, x0, the windows' residuals and Jacobians
    before the outlier rule) for ``at``)."""
    nw, nt, m = len(win.starts), len(theta), 3 * win.length
    lower, upper = theta_bounds(nt)
    theta = np.clip(theta, lower, upper)
    onsets = np.full(nw, onset)
    prior = np.zeros(nt) if prior is None else np.asarray(prior, np.float64)
    penalty = lambda th: float(prior @ (th - 1.0) ** 2)  # noqa: E731

    def simulated(th, x, derivatives):
        """The windows still kept, simulated; zeros for the others (which the fit no longer sees)."""
        rows = np.flatnonzero(np.ones(nw, bool) if keep is None else keep)
        got = win.jacobians(np.broadcast_to(th, (len(rows), nt)), x[rows], onsets[rows], rows, derivatives)
        out = [np.zeros((nw, m)), np.zeros((nw, m, nt)), np.zeros((nw, m, 6))][:3 if derivatives else 1]
        for full, part in zip(out, got if derivatives else (got,)):
            full[rows] = part
        return out if derivatives else out[0]

    def evaluate(th, x, raw=None):
        nonlocal keep
        raw = simulated(th, x, True) if raw is None else raw
        r, jt, jx = raw
        # judged at every accepted step, not only at the start: a window's start can move a joint into sticking
        norm = np.linalg.norm(jt.reshape(nw, -1), axis=1)
        keep = np.isfinite(norm) & (keep if keep is not None else True)
        keep &= norm <= OUTLIER_JACOBIAN * np.median(norm[keep])
        r, jt, jx = r * keep[:, None], jt * keep[:, None, None], jx * keep[:, None, None]
        jac = np.zeros((nw * m, nt + 6 * nw))
        jac[:, :nt] = jt.reshape(nw * m, nt)
        for w in range(nw):
            jac[w * m:(w + 1) * m, nt + 6 * w:nt + 6 * (w + 1)] = jx[w]
        return r, jac, raw

    reuse = at is not None and np.array_equal(at[0], theta) and np.array_equal(at[1], x0)
    r, jac, raw = evaluate(theta, x0, at[2] if reuse else None)
    cost, mu, taken = float((r * r).sum()) + penalty(theta), 1e-3, 0
    for taken in range(1, iterations + 1):
        rv = r.reshape(-1)
        g, h = jac.T @ rv, jac.T @ jac
        g[:nt] += prior * (theta - 1.0)
        h[np.arange(nt), np.arange(nt)] += prior
        diag = np.maximum(np.diag(h), 1e-12 * max(np.diag(h).max(), 1e-300))
        held = np.flatnonzero(((theta <= lower) & (g[:nt] > 0)) | ((theta >= upper) & (g[:nt] < 0)))
        g[held], h[held, :], h[:, held] = 0.0, 0.0, 0.0
        h[held, held] = 1.0
        improved = False
        # theta's standard deviations at this point (s^2 H^-1), the scale a step is judged on
        s2_now = residual_variance(float(rv @ rv), keep, r.shape[1], nt)
        sd_now = np.sqrt(np.maximum(np.diag(np.linalg.pinv(h))[:nt], 0.0) * s2_now)
        for _ in range(12):
            delta = -np.linalg.solve(h + mu * np.diag(diag), g)
            th, x = np.clip(theta + delta[:nt], lower, upper), x0 + delta[nt:].reshape(nw, 6)
            delta[:nt] = th - theta
            r_new = simulated(th, x, False) * keep[:, None]  # the tangents only where the step is taken
            c_new = float((r_new * r_new).sum()) + penalty(th)
            if np.isfinite(c_new) and c_new < cost:
                r_new, jac_new, raw = evaluate(th, x)
                c_new = float((r_new * r_new).sum()) + penalty(th)
                rel = (cost - c_new) / max(cost, 1e-300)
                moved = float(np.max(np.abs(delta[:nt])))
                small = bool(np.all(np.abs(delta[:nt]) <= STEP_TOLERANCE * sd_now))
                theta, x0, r, jac = th, x, r_new, jac_new
                cost, mu, improved = c_new, max(mu / 10, 1e-12), True
                log_fn(f"identify: step {taken}: residual RMS {math.sqrt((r * r).sum() / max(r[keep].size, 1)):.3g} "
                       "rad, theta " + " ".join(f"{v:.4f}" for v in theta))
                break
            mu *= 10
        if not improved or rel < 1e-6 or moved < 1e-7 or small:
            break
    return theta, x0, float((r * r).sum()), jac, r, keep, taken, (theta, x0, raw)


def onset_window(inputs: dict, nw: int, length: int) -> tuple[int | None, list[float], dict | None]:
    """The window in which the fault began, from the torque balance (``torque_balance``, the plant nominal): for every
    window boundary c (0: the fault from the log's start), the healthy drives (lambda = 1) before it and one
    fitted lambda from it on; the boundary of least squared error wins, None where it does not beat "healthy
    throughout" by 3 ln(n) residual variances (a BIC-like margin for the three extra values). Returns (c, the
    squared error of every boundary, the last one healthy throughout, and the balance fitted at c)."""
    window = np.repeat(np.arange(nw), length)
    fits = [torque_balance(inputs, np.where(window >= c, 0, -1)) for c in range(nw)]
    healthy = torque_balance(inputs, np.full(nw * length, -1))
    sse = [f["sse"] for f in fits] + [healthy["sse"]]
    best = int(np.argmin(sse[:-1]))
    margin = 3 * math.log(max(fits[best]["rows"], 2)) * fits[best]["s2"]
    if healthy["sse"] - sse[best] <= margin:
        return None, sse, None
    return best, sse, fits[best]


def change_point(inputs: dict, nw: int, length: int) -> tuple[int, dict]:
    """The window boundary c >= 1 at which the drives' torque ratio changes most, from the torque balance with a
    free lambda on either side of it (six values): unlike ``onset_window``'s healthy drives before the onset, it
    does not read the nominal plant's error as a fault, but it finds a change in every log (a plant error that
    varies with the motion looks like one), so it only proposes an onset for the window fit to judge. Returns
    (c, the balance fitted at c: lambda before it, then after it)."""
    window = np.repeat(np.arange(nw), length)
    fits = [torque_balance(inputs, (window >= c).astype(int)) for c in range(1, nw)]
    best = int(np.argmin([f["sse"] for f in fits]))
    return best + 1, fits[best]


def onset_candidates(inputs: dict, win: "Windows", z: float) -> tuple[list[dict], dict]:
    """The onsets the window fit tries, in order (``identify``): the torque balance's (``onset_window``, refined to
    the control sample by ``onset_scan``; none where it finds the fault there from the start or no fault), then
    the log's start and the balance's change point (``change_point``, refined alike), the change point first where
    the balance found an onset (a fault it finds after the start is more often misplaced than there from the
    start). Each is {"onset": s, "source": str}; the second value is what the balance found ({"onset_window": c or
    None, "sse_per_boundary": [...]})."""
    nw, t0 = len(win.starts), float(win.log.t[0])
    c, sse, after = onset_window(inputs, nw, win.length)
    found = [] if not c else [(onset_scan(inputs, after, win, c, np.ones(3), after["lam"][0], z)["onset"], "balance")]
    cp, fit = change_point(inputs, nw, win.length)
    changed = (onset_scan(inputs, fit, win, cp, fit["lam"][0], fit["lam"][1], z)["onset"], "change point")
    found += [changed, (t0, "start")] if c else [(t0, "start"), changed]
    return [{"onset": float(t), "source": source} for t, source in found], {"onset_window": c, "sse_per_boundary": sse}


#: Joint speed below which the torque balance leaves a joint's sample out, rad/s: the Coulomb term's slope
#: there (up to 29 N m s/rad) turns any error of the differenced speed into a torque error.
SLOW = 0.05
#: Half-width (samples) of the fit ``rates`` makes for the torque balance on quantised or noisy angles; exact
#: angles take the three-point differences (the smallest bias). The balance filters the applied torque with the
#: same kernel (``matched_kernel``), so the width costs no bias. Measured on two realistic-profile logs with the
#: true plant's inverse dynamics: lambda within 0.09 of the truth at 20 samples, several times too large at 5
#: (the controller's command follows the encoder's steps, so their noise is correlated with the torque).
SMOOTHING = 20


def matched_kernel(half: int) -> np.ndarray:
    """(2 half - 1,) the weights w with qdd_SG(k) = sum_m w_m (q_{k+m+1} - 2 q_{k+m} + q_{k+m-1}) / h^2: the
    acceleration ``rates`` estimates (over 2 ``half`` + 1 samples) as a weighted mean of the second differences,
    each of which is the mean acceleration of the two periods around its sample. Filtering the applied torque
    with w states the balance at the same weighting (for ``half`` = 1, w = [1]). Sums to 1, symmetric."""
    k = np.arange(-half, half + 1.0)
    c = 2 * np.linalg.pinv(np.stack([np.ones_like(k), k, k**2], axis=1))[2]  # qdd_SG's weights on q, h = 1
    second = np.zeros((2 * half + 1, 2 * half - 1))
    for m in range(2 * half - 1):
        second[m:m + 3, m] = (1.0, -2.0, 1.0)
    return np.linalg.lstsq(second, c, rcond=None)[0]


def smoothed(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``x`` (n, 3) filtered along its samples by the symmetric ``kernel`` (zero outside the series)."""
    return np.stack([np.convolve(x[:, j], kernel, mode="same") for j in range(x.shape[1])], axis=1)


def half_width(log: Log, half: int) -> int:
    """The half-width ``rates`` fits with: ``half``, at least 1, at most what the log's length holds."""
    return max(1, min(half, (len(log.t) - 1) // 2))


def rates(log: Log, half: int = SMOOTHING) -> tuple[np.ndarray, np.ndarray]:
    """(qd (n, 3) rad/s, qdd (n, 3) rad/s^2) at every sample: the derivatives at the centre of a quadratic fitted
    to the 2 ``half`` + 1 measured angles around it (a Savitzky-Golay filter: encoder steps average out; ``half``
    bounded by ``half_width``); the first and last ``half`` samples take the nearest full fit's values."""
    n = len(log.t)
    half = half_width(log, half)
    k = np.arange(-half, half + 1) * log.period
    pinv = np.linalg.pinv(np.stack([np.ones_like(k), k, k**2], axis=1))  # rows: value, slope, half the curvature
    idx = np.clip(np.arange(n), half, n - 1 - half)[:, None] + np.arange(-half, half + 1)[None]
    window = log.q[idx]  # (n, 2 half + 1, 3)
    return np.einsum("j,njc->nc", pinv[1], window), 2 * np.einsum("j,njc->nc", pinv[2], window)


def balance_inputs(mj_model: mujoco.MjModel, log: Log, win: "Windows") -> dict:
    """What the torque balance (``torque_balance``) reads at the windows' samples: tau_0, the nominal plant's
    inverse dynamics at the measured (q, qd, qdd) (``rates``); tau_f1, the Table 2 friction at qd (scale 1);
    tau_app, the drive's torque (the mean of the two periods around a sample), with the kernel that filters it
    (``matched_kernel``); ``edge``, the samples within a smoothing wider than three points of the log's ends
    (their rates come from a shifted fit)."""
    rows = (win.starts[:, None] + np.arange(win.length)[None]).reshape(-1)
    values = log.profile.interface_values()
    exact = values["encoder_counts"] is None and values["noise_std"] == 0
    half = half_width(log, 1 if exact else SMOOTHING)
    qd, qdd = rates(log, half)
    q, qd, qdd = log.q[rows], qd[rows], qdd[rows]
    tau0 = inverse_dynamics(mj_model, q, qd, qdd)
    _, _, mean = drive_inputs(log, win.sim)
    tau_app = 0.5 * (mean + np.concatenate([mean[:1], mean[:-1]]))  # the periods on either side of a sample
    return {"tau0": tau0, "tau_f1": fr.friction_torque(fr.TABLE2, qd, xp=np), "qd": qd,
            "slow": SLOW, "kernel": matched_kernel(half),
            "edge": ((rows < half) | (rows >= len(log.t) - half)) & (half > 1),
            "tau_app": tau_app[rows], "times": log.t[rows]}


def torque_balance(inputs: dict, groups: np.ndarray) -> dict:
    """Linear least squares of the torque balance W[lambda_g tau_app](k) = tau_0 + s tau_f1 at every sample k (per
    joint; W the matched filter, ``matched_kernel``), in each group's lambda (3 each; ``groups`` (n,) the group of
    a sample, -1 where the drives are healthy, lambda = 1) and the friction scale s, the plant nominal. Returns
    {"lam": (G, 3), "var": (G, 3) their variances, "friction_scale", "s2": residual variance}.

    The plant's scales are left to the window fit: tau_0's responses to them come from the differenced,
    noisy angles, so fitted here they would be attenuated towards 0 (errors in the variables), and with them
    lambda and the friction, all scaled down together."""
    n = len(groups)
    ng = int(groups.max()) + 1 if n else 0
    # rows of a joint moving slower than ``SLOW`` are left out (``SLOW``), and the log's ends
    use = ((np.abs(inputs["qd"]) >= inputs["slow"]) & ~inputs["edge"][:, None]).reshape(-1)
    cols = 3 * ng + 1
    a = np.zeros((n, 3, cols))
    rhs = inputs["tau0"].copy()
    tau, w = inputs["tau_app"], inputs["kernel"]
    for g in range(ng):  # a sample near a group's edge mixes both groups' torques through the filter
        a[:, np.arange(3), 3 * g + np.arange(3)] = smoothed(tau * (groups == g)[:, None], w)
    for j in range(3):
        a[:, j, 3 * ng] = -inputs["tau_f1"][:, j]
    rhs -= smoothed(tau * (groups < 0)[:, None], w)
    a, rhs = a.reshape(3 * n, cols)[use], rhs.reshape(-1)[use]
    x, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    res = rhs - a @ x
    s2 = float(res @ res) / max(len(rhs) - cols, 1)
    var = np.diag(np.linalg.pinv(a.T @ a)) * s2
    return {"lam": x[:3 * ng].reshape(ng, 3), "var": var[:3 * ng].reshape(ng, 3), "friction_scale": float(x[3 * ng]),
            "s2": s2, "sse": float(res @ res),
            "rows": len(rhs)}


def onset_scan(inputs: dict, fit: dict, win: "Windows", c: int, before: np.ndarray, after: np.ndarray, z: float) -> dict:
    """The onset to the control sample: every sample of windows c-1 and c as the first faulty one, scored by the
    torque balance's squared error (``fit``'s friction) with lambda ``before`` (3,) up to it and
    ``after`` from it on; returns the best sample's time (s), the candidates' costs and the profile interval (the
    candidates whose cost lies within z^2 s2 of the best)."""
    span = np.arange((c - 1) * win.length, (c + 1) * win.length)
    need = inputs["tau0"][span] + fit["friction_scale"] * inputs["tau_f1"][span]
    use = (np.abs(inputs["qd"][span]) >= inputs["slow"]) & ~inputs["edge"][span, None]
    w = inputs["kernel"]
    half = len(w) // 2
    n = len(inputs["tau_app"])
    ext = np.arange(span[0] - half, span[-1] + half + 1)  # the samples the filter reads for the span
    tau = inputs["tau_app"][np.clip(ext, 0, n - 1)] * ((ext >= 0) & (ext < n))[:, None]
    cost = np.empty(len(span))
    for i, first in enumerate(span):  # the filtered torque with the fault from sample ``first`` on
        lam = np.where((ext >= first)[:, None], after, before)
        got = smoothed(tau * lam, w)[half:len(ext) - half]
        cost[i] = (use * (need - got) ** 2).sum()
    times = inputs["times"][span]
    best = int(np.argmin(cost))
    inside = times[cost <= cost[best] + z**2 * fit["s2"]]
    return {"onset": float(times[best]), "candidates": times, "cost": cost,
            "interval": (float(inside.min()), float(inside.max()))}


def standard_deviations(jac: np.ndarray, s2: float, prior: np.ndarray | None = None) -> np.ndarray:
    """sqrt(diag(s2 (J^T J + P)^-1)), P the diagonal precision ``prior`` of the first columns (``_lm_shared``;
    none by default), computed on columns scaled to unit norm (the friction's and the plant's columns can be
    1e10 times the lambdas', which a plain pseudo-inverse would truncate to a variance of 0); a column of zeros
    without a prior, or a direction the data leave undetermined, gets a standard deviation of inf or of the
    order of 1e7 (not identifiable)."""
    p = np.zeros(jac.shape[1])
    if prior is not None:
        p[:len(prior)] = prior
    norm = np.sqrt(np.einsum("ki,ki->i", jac, jac) + p)
    live = norm > 0
    scaled = jac[:, live] / norm[live]
    h = scaled.T @ scaled + np.diag(p[live] / norm[live] ** 2)
    cov = np.linalg.inv(h + 1e-14 * np.eye(len(h)))
    sd = np.full(jac.shape[1], np.inf)
    sd[live] = np.sqrt(np.maximum(np.diag(cov), 0.0) * s2) / norm[live]
    return sd


def window_robust_deviations(jt: np.ndarray, jx: np.ndarray, r: np.ndarray, prior: np.ndarray | None = None,
                             s2: float = 0.0) -> np.ndarray:
    """(n_theta,) theta's standard deviations from the jackknife over the windows: the spread of theta refitted
    without each window in turn, (G - 1) / G sum_w (d_w - mean d)(d_w - mean d)^T, plus H^-1 s2 P H^-1. Here
    d_w = (H - A_w^T A_w)^-1 g_w is the change that leaving window w out makes (one Newton step from the fit, exact
    where the problem is linear), A_w the window's theta-Jacobian less its projection on the window's own start
    (jx_w), H = sum_w A_w^T A_w + P and g_w = A_w^T r_w; P the diagonal precision ``prior`` (``_lm_shared``; none
    by default), whose own term is the spread of a value drawn from the prior, so that where the log says nothing
    of a value its deviation is the prior's. Unlike s^2 (J^T J)^-1 it holds where a window's residuals are
    correlated (they are: an encoder's rounding and a model error follow the smooth response) and where the windows
    disagree, as an unmodelled plant makes them. Unlike the cluster-robust sandwich H^-1 (sum_w g_w g_w^T) H^-1,
    it is not too narrow where a few dozen windows fit 13 values (docs/identify.md). ``jt`` (G, 3 L, n_theta),
    ``jx`` (G, 3 L, 6), ``r`` (G, 3 L): the kept windows only. Columns of zeros get inf."""
    g = len(r)
    p = np.zeros(jt.shape[-1]) if prior is None else np.asarray(prior, np.float64)
    proj = np.stack([a - b @ np.linalg.lstsq(b, a, rcond=None)[0] for a, b in zip(jt, jx)])
    norm = np.sqrt(np.einsum("gki,gki->i", proj, proj) + p)
    live = norm > 0
    proj, p = proj[..., live] / norm[live], p[live] / norm[live] ** 2
    each = np.einsum("gki,gkj->gij", proj, proj)
    eye = 1e-14 * np.eye(len(p))
    h = each.sum(axis=0) + np.diag(p)
    h_inv = np.linalg.inv(h + eye)
    score = np.einsum("gki,gk->gi", proj, r)
    shift = np.linalg.solve(h - each + eye, score[..., None])[..., 0]
    spread = shift - shift.mean(axis=0)
    cov = spread.T @ spread * (g - 1) / max(g, 1) + h_inv @ (s2 * np.diag(p)) @ h_inv
    sd = np.full(jt.shape[-1], np.inf)
    sd[live] = np.sqrt(np.maximum(np.diag(cov), 0.0)) / norm[live]
    return sd


def _fit_at(win: Windows, inputs: dict, onset: float, spec: IdentifySpec, s2_prior: float, log_fn,
            start: tuple | None = None, screen: int | None = None, tentative: bool = False) -> dict:
    """The window fit with the onset held at ``onset`` (s): Levenberg-Marquardt from the torque balance's values
    at that onset (or from ``start``, (theta, x0) of an earlier fit), then again without the windows that stalled
    (``OUTLIER_RESIDUAL``) and, where the fit's residual variance is more than 4x from the one the plant's prior
    was weighted with (``s2_prior``), again with the prior weighted by the fit's. ``screen``: at most that many
    steps and the first stage alone (to compare onsets). ``tentative``: other onsets may still be tried, so a fit
    that crawls above the noise (``CRAWL``) returns where it is, marked unfinished, instead of carrying on.
    Returns theta, x0, cost, jac, r, keep, iters, s2 (``residual_variance``), s2_core (the same without the
    windows that stalled, for comparing onsets: on the windows kept before the trim, at the fit's end where that
    is less), s2_prior, prior, the onset, theta0 (the start) and unfinished (a screened fit, or a tentative one
    cut short)."""
    nw, nt = len(win.starts), win.n_theta
    if start is None:
        balance = torque_balance(inputs, np.where(inputs["times"] >= onset - 1e-9, 0, -1))
        lam0 = balance["lam"][0] if len(balance["lam"]) else np.ones(3)
        # the balance's values start the fit where they are physical, else the nominal plant and healthy drives do
        theta0 = win.theta0()
        plausible = lambda v, lo, hi: np.where((v >= lo) & (v <= hi), v, 1.0)  # noqa: E731
        theta0[:3] = np.minimum(plausible(np.asarray(lam0), 0.05, 1.2), 1.0)
        theta0[3] = plausible(np.asarray(balance["friction_scale"]), 0.0, 5.0)
        x_start = win.x0
    else:
        theta0, x_start = (np.array(v, np.float64) for v in start)

    def prior_of(s2):  # the plant's prior in the residuals' units: precision s2 / plant_sd^2
        p = np.zeros(nt)
        p[4:] = s2 / spec.plant_sd**2 if nt > 4 else 0.0
        return p

    def variance(cost, keep):
        return residual_variance(cost, keep, 3 * win.length, nt)

    # every stage but the last ends after SCREEN steps: the windows it leaves out change the optimum, and before
    # they are out Levenberg-Marquardt crawls (on a benchmark log, 29 steps where the stage after took 5)
    cap = min(screen or SCREEN, spec.iterations)
    # entry, cost: the squared residuals before and after the last stage
    state = {"iters": 0, "capped": False, "at": None, "entry": np.inf, "cost": np.inf}

    def stage(theta, x0, keep, prior, steps=cap):
        theta, x0, cost, jac, r, keep, taken, state["at"] = _lm_shared(win, theta, x0, onset, steps, log_fn=log_fn,
                                                                       keep=keep, prior=prior, at=state["at"])
        state["iters"] += taken
        state["capped"] = taken >= steps
        state["entry"], state["cost"] = state["cost"], cost
        return theta, x0, cost, jac, r, keep

    def finish(theta, x0, cost, jac, r, keep, core, s2_core, s2_prior, unfinished):
        if not screen:  # scored where it ended, on the windows it was scored on before the trim, where that is less
            rows = np.flatnonzero(core)
            ended = win.jacobians(np.broadcast_to(theta, (len(rows), nt)), x0[rows], np.full(len(rows), onset),
                                  rows, derivatives=False)
            s2_core = min(s2_core, variance(float((ended ** 2).sum()), core))
        return {"theta": theta, "x0": x0, "cost": cost, "jac": jac, "r": r, "keep": keep, "iters": state["iters"],
                "s2": variance(cost, keep), "s2_core": s2_core, "s2_prior": s2_prior, "prior": prior_of(s2_prior),
                "theta0": theta0, "onset": onset, "unfinished": unfinished}

    s2_log = s2_prior  # the log's noise, as the fit starts

    def crawls(cost, keep):
        return state["capped"] and cost > (1 - CRAWL) * state["entry"] and variance(cost, keep) > REACHED**2 * s2_log

    def carry_on(theta, x0, jac, r, keep, s2_prior):
        """The last stage (capped) carried on for spec.iterations steps; a tentative fit in whole stages of SCREEN
        steps instead (spec.iterations // SCREEN of them, at least one), and no further once a stage took off
        less than CRAWL of the cost above REACHED times the log's noise (the last flag: crawled)."""
        if not tentative:
            return *stage(theta, x0, keep, prior_of(s2_prior), spec.iterations), False
        cost = state["cost"]
        for _ in range(max(spec.iterations // cap, 1)):
            if crawls(cost, keep):
                log_fn("identify: the fit crawls above the noise; other onsets first")
                return theta, x0, cost, jac, r, keep, True
            if not state["capped"]:
                break
            theta, x0, cost, jac, r, keep = stage(theta, x0, keep, prior_of(s2_prior))
        return theta, x0, cost, jac, r, keep, False

    theta, x0, cost, jac, r, keep = stage(theta0, x_start, None, prior_of(s2_prior))
    stalled = stalled_windows(r, keep)
    if not screen and stalled.any() and (keep & ~stalled).sum() >= 2:
        rms = np.sqrt((r[stalled] ** 2).mean(axis=1))
        log_fn(f"identify: window(s) {np.flatnonzero(stalled).tolist()} stalled at "
               + ", ".join(f"{v:.2g}" for v in rms) + " rad RMS; fitting again without them")
        theta, x0, cost, jac, r, keep = stage(theta, x0, keep & ~stalled, prior_of(s2_prior))
    # onsets are compared on the windows kept before the trim, as the screened fits (which never trim) are
    core = keep & ~stalled_windows(r, keep)
    s2_core = variance(float((r[core] ** 2).sum()), core)
    if not screen:
        sse, noise = (r * r).sum(axis=1), r.shape[1] * s2_prior
        if state["capped"] and np.median(sse[keep]) > 4 * noise:
            theta, x0, cost, jac, r, keep, crawled = carry_on(theta, x0, jac, r, keep, s2_prior)
            if crawled:
                return finish(theta, x0, cost, jac, r, keep, core, s2_core, s2_prior, unfinished=True)
            sse = (r * r).sum(axis=1)
        # only where the median window is at the noise: a fit short of it misfits every window, and which ones
        # most says little
        median = float(np.median(sse[keep]))
        trimmed = keep & (sse > TRIM * max(median, noise)) & (median <= 4 * noise)
        if trimmed.any() and 2 * (keep & ~trimmed).sum() >= keep.sum():
            log_fn(f"identify: window(s) {np.flatnonzero(trimmed).tolist()} above {TRIM:g}x the median squared "
                   "residual; fitting again without them")
            theta, x0, cost, jac, r, keep = stage(theta, x0, keep & ~trimmed, prior_of(s2_prior))
    s2_fit = variance(cost, keep)
    if not screen and nt > 4 and not s2_prior / 4 <= s2_fit <= 4 * s2_prior and max(s2_fit, S2_FLOOR) != s2_prior:
        s2_prior = max(s2_fit, S2_FLOOR)
        log_fn(f"identify: the plant's prior weighted again for a residual RMS of {math.sqrt(s2_prior):.3g} rad")
        theta, x0, cost, jac, r, keep = stage(theta, x0, keep, prior_of(s2_prior))
    crawled = False
    if not screen and state["capped"]:  # the last stage, carried on to the end
        theta, x0, cost, jac, r, keep, crawled = carry_on(theta, x0, jac, r, keep, s2_prior)
    return finish(theta, x0, cost, jac, r, keep, core, s2_core, s2_prior, unfinished=bool(screen) or crawled)


#: A tentative fit (``_fit_at``) carried on above the noise stops where SCREEN steps took off less than this fraction
#: of its squared residuals: at a wrong onset a fit crawls along a valley (on a benchmark log 30 steps at
#: 3.5e-5 rad RMS, 2.5x the noise), where the right onset's fit, once tried, reaches the noise in a few.
CRAWL = 0.1

#: The forward-difference steps of a window's start in ``_refit_starts``: rad for the angles, rad/s for the speeds.
START_STEPS = np.array([1e-7, 1e-7, 1e-7, 1e-5, 1e-5, 1e-5])


def _refit_starts(win: Windows, theta, x0, onsets, rows, steps: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Each (start, onset, window) triple's start refitted to its own window, theta held: Gauss-Newton on the six
    values, the Jacobian by forward differences of the residuals alone (a seventh of the tangents' cost), a step
    kept only where it lowers that window's squared residual; at most ``steps`` steps, fewer where none does.
    Returns (x0 (N, 6), squared residual (N,))."""
    n = len(rows)
    r = win.jacobians(np.broadcast_to(theta, (n, len(theta))), x0, onsets, rows, derivatives=False)
    for _ in range(steps):
        shifted = np.concatenate([x0 + START_STEPS[k] * np.eye(6)[k] for k in range(6)])
        jac = (win.jacobians(np.broadcast_to(theta, (6 * n, len(theta))), shifted, np.tile(onsets, 6),
                             np.tile(rows, 6), derivatives=False).reshape(6, n, -1) - r) / START_STEPS[:, None, None]
        h = np.einsum("knm,lnm->nkl", jac, jac)
        h += 1e-12 * np.einsum("nkk->nk", h).max(axis=1)[:, None, None] * np.eye(6)
        trial = x0 - np.linalg.solve(h, np.einsum("knm,nm->nk", jac, r)[..., None])[..., 0]
        r_trial = win.jacobians(np.broadcast_to(theta, (n, len(theta))), trial, onsets, rows, derivatives=False)
        better = (r_trial ** 2).sum(axis=1) < (r ** 2).sum(axis=1)
        if not better.any():
            break
        x0, r = np.where(better[:, None], trial, x0), np.where(better[:, None], r_trial, r)
    return x0, (r ** 2).sum(axis=1)


def onset_profile(win: Windows, fit: dict, z: float, coarse: int = 10) -> dict:
    """The onset to the control sample by the window fit itself: the samples of the windows on either side of
    ``fit``'s onset and its own, as the onset, each scored by the squared residuals of those three windows with
    theta held and each window's start refitted to it (``_refit_starts``: a start fitted under another onset would
    favour that one); every ``coarse``-th sample first, then every sample around the best. A window the fit left
    out is scored too, since a misplaced onset is what makes it an outlier; the other windows do not see the
    change. Where the best lies in a neighbouring window, the scan moves there and scores again, up to ``WALK``
    times (a fit at an onset many windows off scores best at the edge nearest the truth). Returns the best
    sample's time (s), or the onset the last scan started from (the fit's own, unless the scan moved) where that
    lies within the profile interval, and the interval of the last scan (the candidates of its fine pass whose
    score lies within z^2 s^2 of the best, s^2 the fit's residual variance)."""
    nw, t0, span = len(win.starts), float(win.log.t[0]), win.length * win.log.period
    window_of = lambda t: int(np.clip((t - t0) // span, 0, nw - 1))  # noqa: E731
    onset = float(fit["onset"])
    for _ in range(WALK + 1):
        c = window_of(onset)
        rows = np.arange(max(c - 1, 0), min(c + 2, nw))
        # a window's last sample starts a period no window simulates: as the onset it equals the next window's first
        times = win.times[rows][:, :-1].reshape(-1)
        # the starts at the onset scored from first, in as many steps as they improve: a window the fit left out
        # still has the start it was left out with
        x_rows, _ = _refit_starts(win, fit["theta"], fit["x0"][rows], np.full(len(rows), onset), rows, steps=12)

        def score(pick):
            cand = times[pick]
            _, sse = _refit_starts(win, fit["theta"], np.tile(x_rows, (len(cand), 1)), np.repeat(cand, len(rows)),
                                   np.tile(rows, len(cand)))
            return sse.reshape(len(cand), len(rows)).sum(axis=1)

        picks = np.arange(0, len(times), coarse)
        first = int(picks[np.argmin(score(picks))])
        now = int(np.argmin(np.abs(times - onset)))  # the onset scored from, scored alike
        picks = np.union1d(np.arange(max(first - coarse, 0), min(first + coarse + 1, len(times))), [now])
        cost = score(picks)
        best = int(np.argmin(cost))
        inside = times[picks][cost <= cost[best] + z**2 * fit["s2"]]
        # the onset moves only where the data say so: beyond the profile interval of the best sample
        if cost[picks == now][0] <= cost[best] + z**2 * fit["s2"]:
            break
        onset = float(times[picks][best])
        if window_of(onset) == c:
            break
    return {"onset": onset, "interval": (float(inside.min()), float(inside.max()))}


def window_lambdas(win: Windows, fit: dict, steps: int = 3) -> np.ndarray:
    """(windows, 3) each window's own lambda: the fault taken to hold over the whole window, the friction and the
    plant held at ``fit``'s, lambda and the window's start fitted to that window alone (Gauss-Newton, ``steps``
    steps from ``fit``'s lambda after its onset and 1 before). A window sees a lambda only through its own
    samples, so a misplaced onset cannot bend it as it bends the shared one."""
    nw = len(win.starts)
    theta = np.tile(fit["theta"], (nw, 1))
    theta[win.times[:, 0] < fit["onset"] - 1e-9, :3] = 1.0
    x0, rows, everywhere = fit["x0"].copy(), np.arange(nw), np.full(nw, float(win.log.t[0]) - 1.0)
    for _ in range(steps):
        r, jt, jx = win.jacobians(theta, x0, everywhere, rows)
        a = np.concatenate([jt[..., :3], jx], axis=2)  # (windows, 3 L, 9)
        h = np.einsum("wki,wkj->wij", a, a)
        h += 1e-9 * np.einsum("wii->wi", h).max(axis=1)[:, None, None] * np.eye(9)  # a joint at rest: no lambda
        step_ = -np.linalg.solve(h, np.einsum("wki,wk->wi", a, r)[..., None])[..., 0]
        theta[:, :3] += step_[:, :3]
        x0 = x0 + step_[:, 3:]
    return theta[:, :3]


def window_change(lam: np.ndarray) -> int:
    """The boundary c >= 1 that splits the windows' lambdas (``window_lambdas``) into the two runs of least absolute
    deviation from their own medians, summed over the joints (medians and absolute deviations: a window whose
    lambda its data barely fix, a joint at rest or sticking, is far off and must not pull the split)."""
    cost = [sum(np.abs(part - np.median(part, axis=0)).sum() for part in (lam[:c], lam[c:]))
            for c in range(1, len(lam))]
    return int(np.argmin(cost)) + 1


#: Most onsets the window fit tries (``identify``), the most LM steps of each fit after the first (the winner's
#: is then carried on to the end), how many times the onset is then refined to the sample (``onset_profile``) and
#: the fit resumed there, and how many windows one refinement's scan may move.
CANDIDATES = 4
SCREEN = 8
REFINEMENTS = 2
WALK = 10


def identify(mj_model: mujoco.MjModel, log: Log, spec: IdentifySpec = IdentifySpec(), sim: SimConfig = SimConfig(),
             log_fn=lambda msg: None) -> dict:
    """Fit theta and the onset to the log (module doc). Returns a dict with the estimates, their intervals and
    identifiability, the onset, the fit's residual RMS (rad) and the re-simulated angles of every window."""
    win = Windows(mj_model, log, spec, sim)
    nw, nt = len(win.starts), win.n_theta
    t0 = float(log.t[0])
    inputs = balance_inputs(mj_model, log, win)
    searched = spec.onset == "search"
    if searched:
        candidates, balance = onset_candidates(inputs, win, spec.z)
        c = balance["onset_window"]
        where = {None: "the drives look healthy throughout", 0: "the fault is there from the start"}.get(
            c, f"onset near {candidates[0]['onset'] - t0:.3f} s")
        log_fn(f"identify: torque balance: {where}")
    else:
        candidates, balance = [{"onset": t0 + float(spec.onset), "source": "given"}], {}
    # the residual variance the plant's prior is first weighted with: the encoder's rounding and the declared noise
    values = log.profile.interface_values()
    floor = None if values["encoder_counts"] is None else itf.encoder_step(values) / math.sqrt(12)
    s2_noise = max((floor or 0.0) ** 2 + float(values["noise_std"]) ** 2, S2_FLOOR)
    log_fn(f"identify: {nw} windows of {win.length} samples ({spec.window:g} s), {nt} parameters + 6 per window; "
           "compiling the windows' Jacobian...")
    # each candidate onset is fitted in turn until one reaches the log's noise (a wrong onset leaves residuals
    # of many times it in the windows it mislabels); after the first, the windows' own lambdas propose where
    # they change; the least residual variance wins
    span = win.length * log.period
    fits, sources, queue = [], [], list(candidates)
    while queue and len(fits) < CANDIDATES:
        cand = queue.pop(0)
        if any(abs(cand["onset"] - f["onset"]) < span for f in fits):
            continue
        fit = _fit_at(win, inputs, cand["onset"], spec, s2_noise, log_fn, screen=SCREEN if fits else None,
                      tentative=searched and not fits)
        fits.append(fit)
        sources.append(cand["source"])
        rms = math.sqrt(fit["s2_core"])
        log_fn(f"identify: onset {cand['onset'] - t0:.3f} s ({cand['source']}): residual RMS {rms:.3g} rad")
        if rms <= REACHED * math.sqrt(s2_noise) and not fit["unfinished"]:
            break
        if searched and len(fits) == 1:
            change = window_change(window_lambdas(win, fit))
            queue.insert(0, {"onset": float(win.times[change, 0]), "source": "the windows' lambdas"})
    best = min(range(len(fits)), key=lambda i: fits[i]["s2_core"])
    fit, scan = fits[best], None
    iters = sum(f["iters"] for f in fits)  # every LM step taken, the candidates' included
    if fit["unfinished"]:  # a screened fit (every one after the first) or one cut short, carried on to the end
        fit = _fit_at(win, inputs, fit["onset"], spec, s2_noise, log_fn, start=(fit["theta"], fit["x0"]))
        iters += fit["iters"]
        log_fn(f"identify: fitted at onset {fit['onset'] - t0:.3f} s: residual RMS {math.sqrt(fit['s2']):.3g} rad")
    if searched:
        for _ in range(REFINEMENTS):
            scan = onset_profile(win, fit, spec.z)
            if abs(scan["onset"] - fit["onset"]) < 0.5 * log.period:
                break
            log_fn(f"identify: onset refined to {scan['onset'] - t0:.3f} s")
            fit = _fit_at(win, inputs, scan["onset"], spec, fit["s2_prior"], log_fn, start=(fit["theta"], fit["x0"]))
            iters += fit["iters"]
    theta, cost, jac, r, keep, onset, s2, prior = (fit[k] for k in ("theta", "cost", "jac", "r", "keep", "onset",
                                                                      "s2", "prior"))
    from_start = searched and onset - t0 < 0.5 * log.period
    m = r.shape[1]
    kept = np.flatnonzero(keep)
    jt = jac.reshape(nw, m, -1)[kept, :, :nt]
    jx = np.stack([jac[w * m:(w + 1) * m, nt + 6 * w:nt + 6 * (w + 1)] for w in kept])
    kept_rows = np.repeat(keep, m)
    jac = jac[kept_rows][:, np.concatenate([np.ones(nt, bool), np.repeat(keep, 6)])]
    n, p = int(kept_rows.sum()), jac.shape[1]
    # the wider of the white-noise and the window-robust deviations, with Student's t on the windows' count
    sd = np.maximum(standard_deviations(jac, s2, prior)[:nt],
                    window_robust_deviations(jt, jx, r[kept], prior, fit["s2_prior"]))
    quantile = float(stats.t.ppf(0.5 + spec.confidence / 2, max(len(kept) - 1, 1)))
    estimates = {}
    lower, upper = theta_bounds(nt)
    for i, name in enumerate(THETA[:nt]):
        half = quantile * sd[i]
        ok = bool(half <= spec.max_half_width)
        # the interval within the value's physical range (a lambda at 1 reads [1 - half, 1])
        estimates[name] = {"value": float(theta[i]), "sd": float(sd[i]), "half_width": float(half),
                           "interval": [float(max(theta[i] - half, lower[i])), float(min(theta[i] + half, upper[i]))],
                           "identifiable": ok}
    q_sim = r.reshape(nw, win.length, 3) + win.q_meas
    q_sim[~keep] = np.nan  # windows left out of the fit: not re-simulated
    return {
        "estimates": estimates,
        "onset": {"value_s": onset - t0, "searched": searched, "from_start": from_start,
                  "interval_s": None if scan is None or from_start else [scan["interval"][0] - t0,
                                                                         scan["interval"][1] - t0]},
        "onset_s": onset - t0, "residual_rms_rad": math.sqrt(cost / n), "encoder_rms_rad": floor,
        # a fit that stalls above the encoder's own resolution (the RMS of rounding to a count, Delta / sqrt(12))
        "stalled": floor is not None and math.sqrt(cost / n) > STALLED * floor, "samples": n, "parameters": p,
        "windows": nw, "windows_left_out": int((~keep).sum()), "window_s": spec.window,
        "confidence": spec.confidence, "iterations": iters, "plant_tolerance": spec.plant_tolerance,
        "torque_balance": {**balance, "start": fits[best]["theta0"].tolist(),
                           "candidates": [{"onset_s": f["onset"] - t0, "source": source,
                                           "residual_rms_rad": math.sqrt(f["s2_core"])}
                                          for f, source in zip(fits, sources)]},
        "series": {"t": win.times.reshape(-1), "q_meas": win.q_meas.reshape(-1, 3), "q_sim": q_sim.reshape(-1, 3)},
    }


def identified_scenario(result: dict, log: Log, name: str | None = None) -> Scenario:
    """The identified plant as a scenario of the ``asmc validate`` format: the log's profile, lambda clipped to
    (0, 1] and the friction scale to >= 0 (the scenario's ranges), the onset as its fault time."""
    e = result["estimates"]
    lam = tuple(float(np.clip(e[f"lambda{i}"]["value"], 1e-6, 1.0)) for i in (1, 2, 3))
    scale = lambda kind: tuple(max(float(e[f"{kind}_scale{i}"]["value"]), 1e-6) if f"{kind}_scale{i}" in e  # noqa: E731
                               else 1.0 for i in (1, 2, 3))
    return dataclasses.replace(log.profile, name=name or f"{log.profile.name}_identified", lam=lam,
                               mass_scale=scale("mass"), com_scale=scale("com"), inertia_scale=scale("inertia"),
                               friction_scale=max(float(e["friction_scale"]["value"]), 0.0),
                               fault_time=float(result["onset_s"]))
