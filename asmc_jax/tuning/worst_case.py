"""Which fault and plant error, inside the box a user must tolerate, hurts a set of gains most?
(``asmc worst-case``, and the inner maximisation of min-max tuning: ``gradient.run`` with
``worst_case_every``.)

Monte Carlo finds a 1e-3 tail with 1e5 rollouts; the rollout is differentiable in the scenario too, so the
worst case can be climbed to. Projected gradient ascent over the scenario's values, from ``starts`` points
at once (vmapped), each normalised to the unit cube of its box (so one step size fits lambda, the scales and
the friction):

  maximise  J(x) = log ep_max_after_1s(x) - penalty * relu(demand_ratio(x) - margin)
  over      x in the box (by default the sweep's: lambda_i in [0.3, 1], scales in [0.8, 1.2], friction scale
            in [0, 2]), each step projected back onto it

ep_max_after_1s is the metric the lost flag reads; its log makes a step from 0.5 mm to 1 mm count as much as
one from 5 to 10 mm. The demand ratio (``sim.demand``: the plant's true torque need along the path over what
its faulty drives deliver) keeps the search among plants that some controller could track: without it
the answer is "every lambda at its floor", which says nothing about these gains. The gradient is forward
mode (one tangent per varied value: about one rollout each), the ratio's exactly (it is linear in the
plant's inertial parameters and friction). The fault time is fixed (``fault_time``; 0: a constant fault),
not searched: a step in time is not a smooth parameter of the rollout.

``Problem`` compiles the objective once for a simulation and a search, with the gains an argument, so one
program serves every gains set of a law (a tuning run searches its current gains every few iterations).
``search`` returns every start's trace and its worst feasible iterate; ``worst_scenarios`` turns those into
scenarios of the ``asmc validate`` file format, which the command re-runs in both engines.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from asmc_jax.control.gains import Gains
from asmc_jax.drivers.mjx import MJXDriver, batched_rollout
from asmc_jax.errors import InputError
from asmc_jax.model.robot import body_ids
from asmc_jax.scenario import interface as itf
from asmc_jax.scenario import plants
from asmc_jax.scenario.scenarios import Scenario, check_seed
from asmc_jax.sim import demand
from asmc_jax.sim.scan import forward_columns, tangent_from_start
from asmc_jax.sim.step import Params, SimConfig

#: The scenario values that can vary and their lengths (the ``Scenario`` fields of the same names).
SIZES = {"lam": 3, "mass_scale": 3, "com_scale": 3, "inertia_scale": 3, "friction_scale": 1}
#: The sweep's sampling box (``asmc sweep``'s defaults).
DEFAULT_BOX = {"lam": (0.3, 1.0), "mass_scale": (0.8, 1.2), "com_scale": (0.8, 1.2), "inertia_scale": (0.8, 1.2),
               "friction_scale": (0.0, 2.0)}
#: Varied by default: the fault, the masses and the friction (7 values); the centre-of-mass and inertia
#: scales stay at 1 unless asked for (each varied value costs about one rollout per step).
DEFAULT_VARY = ("lam", "mass_scale", "friction_scale")


@dataclasses.dataclass(frozen=True)
class WorstCaseSpec:
    """The search (module doc). ``step_size``: Adam's step, in units of each value's box width; ``box``:
    (lo, hi) per varied value (the others stay at 1); ``margin``: the demand ratio above which a plant counts
    as one no controller could track; ``penalty``: the weight of the ratio's excess in J; ``smoothing``: the
    half-step of the central differences that replace a start's tangent where it is rough (``search``), in
    box widths."""

    starts: int = 8
    steps: int = 10
    step_size: float = 0.1
    seed: int = 0
    vary: tuple[str, ...] = DEFAULT_VARY
    box: tuple[tuple[str, tuple[float, float]], ...] = tuple(DEFAULT_BOX.items())
    margin: float = 1.0
    penalty: float = 10.0
    fault_time: float = 0.0
    profile: str = "realistic"
    smoothing: float = 0.02

    def __post_init__(self):
        for name, lo in (("starts", 1), ("steps", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InputError(f"worst-case.{name}: must be an integer >= {lo}, got {v!r}")
        for name in ("step_size", "margin", "penalty", "smoothing"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"worst-case.{name}: must be a finite number > 0, got {v!r}")
        check_seed(self.seed, "worst-case.seed")
        if not self.vary or any(v not in SIZES for v in self.vary) or len(set(self.vary)) != len(self.vary):
            raise InputError(f"worst-case.vary: must be distinct names among {list(SIZES)}, got {list(self.vary)}")
        box = dict(self.box)
        for name in self.vary:
            lo, hi = box.get(name, DEFAULT_BOX[name])
            if name == "lam":
                ok, rule = 0 < lo < hi <= 1, "0 < lo < hi <= 1"
            elif name == "friction_scale":
                ok, rule = 0 <= lo < hi < math.inf, "0 <= lo < hi"
            else:
                ok, rule = 0 < lo < hi < math.inf, "0 < lo < hi"
            if not ok:
                raise InputError(f"worst-case.box.{name}: must be [lo, hi] with {rule}, got [{lo}, {hi}]")
        if not (math.isfinite(self.fault_time) and self.fault_time >= 0):
            raise InputError(f"worst-case.fault_time: must be a finite number >= 0 s, got {self.fault_time!r}")
        itf.check_profile(self.profile, "worst-case.profile")

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (d,): the box of the varied values, in the order of ``vary``."""
        box = dict(self.box)
        lo = np.concatenate([np.full(SIZES[v], box.get(v, DEFAULT_BOX[v])[0], np.float64) for v in self.vary])
        hi = np.concatenate([np.full(SIZES[v], box.get(v, DEFAULT_BOX[v])[1], np.float64) for v in self.vary])
        return lo, hi

    def step_cost(self) -> tuple[int, int]:
        """Rollout-equivalents of one search step: the forward-mode pass (one per varied value and start) and,
        at a step where some start's tangent is rough, the central differences (every start's, two per varied
        value, in one call)."""
        d = sum(SIZES[v] for v in self.vary)
        return self.starts * d, self.starts * 2 * d

    def values(self, x) -> dict:
        """The scenario values of one point ``x`` (d,) of the box (traced or NumPy): every field of ``SIZES``,
        the unvaried ones at 1."""
        xp = jnp if isinstance(x, jax.Array) else np
        out, k = {}, 0
        for name, size in SIZES.items():
            if name in self.vary:
                out[name] = x[k:k + size]
                k += size
            else:
                out[name] = xp.ones(size, x.dtype)
        return out

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), "vary": list(self.vary), "box": {k: list(v) for k, v in self.box}}


class Problem:
    """The compiled objective of one simulation and search: J, its gradient in the unit cube and what it reads
    (ep_max_after_1s, m; the demand ratio), for a batch of points and one gains set (an argument: every set
    of one law runs the same program)."""

    def __init__(self, mj_model, sim: SimConfig, spec: WorstCaseSpec, dtype=jnp.float32):
        if sim.horizon <= sim.settle_time:
            raise InputError(f"worst-case: the horizon must exceed {sim.settle_time:g} s, the start of the window "
                             f"of ep_max_after_1s, got {sim.horizon:g} s")
        self.spec, self.sim, self.dtype = spec, sim, dtype
        self.lo, self.hi = spec.bounds()
        driver = MJXDriver(mj_model, sim, dtype=dtype, devices=jax.devices()[:1])
        self._driver = driver
        nominal = Scenario(name="worst", fault_time=spec.fault_time, profile=spec.profile, seed=0)
        host = driver.host_plants(plants.plant_batch(mj_model, [nominal], jnp.dtype(dtype)), 1)
        basis = demand.InverseBasis.build(mj_model, sim.times())
        judged = basis.times >= sim.settle_time - 1e-9
        n = basis.tau0.shape[0]
        f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
        shared = (f(basis.basis.reshape(-1, n * 3)), f(basis.tau0), f(basis.friction0), f(basis.times),
                  jnp.asarray(judged))
        limit = f(demand.torque_limits([nominal]))
        ids = np.asarray(body_ids(mj_model))
        base = jax.tree_util.tree_map(jnp.asarray, host)
        carry0, ref, model, nom = driver.initial_carry(host), driver.ref, driver.model, driver.nominal
        span = f(self.hi - self.lo)
        lo = f(self.lo)

        def plant_of(v):
            """The plant of scenario values ``v`` (traced), as ``plants.plant_batch`` builds it: batch of 1."""
            mass, ipos, inertia = plants.inertial(base.body_mass, base.body_ipos, base.body_inertia, ids,
                                                  v["mass_scale"], v["com_scale"], v["inertia_scale"])
            return dataclasses.replace(base, body_mass=mass, body_ipos=ipos, body_inertia=inertia, lam=v["lam"][None],
                                       friction=plants.scaled_friction(base.friction, v["friction_scale"]))

        def ratio_of(v):
            """The demand ratio of scenario values ``v`` (traced; ``sim.demand.ratios``)."""
            coef = demand.coefficients(v["mass_scale"][None], v["com_scale"][None], v["inertia_scale"][None], xp=jnp)
            return demand.ratios(coef, v["friction_scale"], v["lam"][None], f(spec.fault_time)[None], limit, *shared)[1][0]

        def one(u, g):
            """(J, (ep_max_after_1s, demand ratio)) at the unit-cube point ``u`` (d,) under gains ``g``."""
            v = spec.values(lo + span * u)
            params = Params(model=model, plant=plant_of(v), gains=g, nominal=nom)
            m, _ = batched_rollout(params, sim, tangent_from_start(carry0, u), ref, finalize=True)
            ep = m["ep_max_after_1s"][0]
            ratio = ratio_of(v)
            j = jnp.log(ep) - spec.penalty * jax.nn.relu(ratio - spec.margin)
            return j, (ep, ratio)

        def value_and_grad(u, g):
            """J and dJ/du in forward mode: one tangent per varied value, vmapped (no stored trajectory)."""
            return forward_columns(lambda x: one(x, g), (u,))

        self._value = jax.jit(jax.vmap(one, in_axes=(0, None)))
        self._value_and_grad = jax.jit(jax.vmap(value_and_grad, in_axes=(0, None)))
        self.ratio = jax.jit(jax.vmap(lambda u: ratio_of(spec.values(lo + span * u))))

    def value(self, u, gains: Gains):
        """(J, (ep_max_after_1s, demand ratio)) at the unit-cube points ``u`` (n, d) under ``gains``."""
        return self._value(u, self._driver.gains(gains))

    def value_and_grad(self, u, gains: Gains):
        """(J, dJ/du, (ep_max_after_1s, demand ratio)) at the points ``u`` (n, d) under ``gains``."""
        return self._value_and_grad(u, self._driver.gains(gains))

    def programs(self, gains: Gains) -> list:
        """The calls ``search`` makes, [(jit-compiled function, arguments)] (``compile_cache.compile_together``)."""
        d = self.lo.size
        g = self._driver.gains(gains)
        n = self.spec.starts
        return [(self._value_and_grad, (jnp.zeros((n, d), self.dtype), g)),
                (self._value, (jnp.zeros((n * 2 * d, d), self.dtype), g)),  # differences at rough starts
                (self.ratio, (jnp.zeros((4 * n, d), self.dtype),))]

    def point(self, u) -> np.ndarray:
        """The box point (d,) of a unit-cube point."""
        return self.lo + (self.hi - self.lo) * np.asarray(u, np.float64)


def feasible_starts(problem: Problem, key, n: int, tries: int = 64) -> np.ndarray:
    """(n, d) unit-cube points drawn uniformly from the box whose demand ratio is within the margin (drawn in
    rounds of 4 n; an InputError where ``tries`` rounds do not find n: the box holds too few feasible plants)."""
    d = problem.lo.size
    found = []
    for i in range(tries):
        u = np.asarray(jax.random.uniform(jax.random.fold_in(key, i), (4 * n, d)), np.float64)
        ok = np.asarray(problem.ratio(jnp.asarray(u, problem.dtype))) <= problem.spec.margin
        found += list(u[ok])
        if len(found) >= n:
            return np.stack(found[:n])
    raise InputError(f"worst-case: only {len(found)} of {n} starts found with a demand ratio within "
                     f"{problem.spec.margin:g} in {tries * 4 * n} draws: widen the box or raise --margin")


#: The slope of J per box width beyond which a start's tangent is taken as rough (the loop's chaotic
#: sensitivity: a chattering loop under encoder quantisation, its tangent grown by 1e11 in 1.2 s, overflowing
#: float32 over 10 s), not as the trend over a step; central differences replace it.
ROUGH_SLOPE = 1e3


def differences(problem: Problem, u, gains: Gains) -> np.ndarray:
    """(n, d) central differences of J at the unit-cube points ``u`` (n, d), each value moved by the spec's
    ``smoothing`` both ways (clipped to the cube: one-sided at an edge): the slope at that scale, whatever
    the tangent does below it. 2 d rollouts per point, in one call."""
    n, d = u.shape
    h = problem.spec.smoothing
    eye = np.eye(d)
    up = np.clip(u[:, None, :] + h * eye, 0.0, 1.0)
    down = np.clip(u[:, None, :] - h * eye, 0.0, 1.0)
    j, _ = problem.value(jnp.asarray(np.concatenate([up, down], 1).reshape(-1, d), problem.dtype), gains)
    j = np.asarray(j, np.float64).reshape(n, 2, d)
    width = (up - down)[:, np.arange(d), np.arange(d)]
    return (j[:, 0] - j[:, 1]) / width


def search(problem: Problem, gains: Gains, log=lambda msg: None, key=None) -> dict:
    """Projected Adam ascent on ``gains`` from feasible random starts (module doc; ``key``: the starts' PRNG
    key, by default the spec's seed). A start whose tangent is non-finite or steeper than ``ROUGH_SLOPE``
    ascends along central differences instead (``differences``; Suh et al., ICML 2022: first-order estimates
    are biased where the dynamics are stiff or discontinuous). Returns {"trace": per step, per start J,
    ep_max_after_1s (m), the demand ratio, the point and the gradient used ("forward" or "differences");
    "best": per start the step and point of its highest J among its feasible iterates;
    "rollout_equivalents": one per varied value, per start and step, and 2 per varied value and start at
    each step that took differences}."""
    spec = problem.spec
    key = jax.random.key(spec.seed) if key is None else key
    u = jnp.asarray(feasible_starts(problem, key, spec.starts), problem.dtype)
    opt = optax.adam(spec.step_size)
    state = opt.init(u)
    trace = []
    best = [None] * spec.starts
    forward, differenced = spec.step_cost()
    spent = 0
    for step in range(spec.steps + 1):
        j, dj, (ep, ratio) = problem.value_and_grad(u, gains)
        j, dj, ep, ratio = (np.asarray(a, np.float64) for a in (j, dj, ep, ratio))
        spent += forward
        pts = np.asarray(u, np.float64)
        rough = ~np.isfinite(dj).all(axis=1) | (np.abs(np.nan_to_num(dj)).max(axis=1) > ROUGH_SLOPE)
        rough &= np.isfinite(j)  # a diverged start: no direction from it
        if rough.any() and step < spec.steps:
            dj[rough] = differences(problem, pts, gains)[rough]
            spent += differenced
        dj = np.where(np.isfinite(dj), dj, 0.0)
        trace.append({"step": step, "J": j.tolist(), "ep_max_after_1s": ep.tolist(), "demand_ratio": ratio.tolist(),
                      "point": [problem.point(p).tolist() for p in pts],
                      "gradient": ["differences" if r and step < spec.steps else "forward" for r in rough]})
        for i in range(spec.starts):
            if ratio[i] <= spec.margin and np.isfinite(j[i]) and (best[i] is None or j[i] > best[i]["J"]):
                best[i] = {"start": i, "step": step, "J": float(j[i]), "ep_max_after_1s": float(ep[i]),
                           "demand_ratio": float(ratio[i]), "point": problem.point(pts[i]).tolist()}
        log(f"worst-case: step {step}/{spec.steps}: worst ep_max_after_1s {np.nanmax(ep) * 1e3:.3g} mm "
            f"(start {int(np.nanargmax(ep))}), median {np.nanmedian(ep) * 1e3:.3g} mm"
            + (f"; {int(rough.sum())} rough start(s) by differences" if rough.any() and step < spec.steps else ""))
        if step == spec.steps:
            break
        updates, state = opt.update(jnp.asarray(-dj, problem.dtype), state, u)  # ascent: Adam minimises -J
        u = jnp.clip(optax.apply_updates(u, updates), 0.0, 1.0)  # projected back onto the box
    return {"trace": trace, "best": best, "rollout_equivalents": spent}


def scenario_at(spec: WorstCaseSpec, point, name: str) -> Scenario:
    """The scenario of a box point (d,) under the search's profile and fault time."""
    v = spec.values(np.asarray(point, np.float64))
    return Scenario(name=name, lam=tuple(float(x) for x in v["lam"]), mass_scale=tuple(float(x) for x in v["mass_scale"]),
                    com_scale=tuple(float(x) for x in v["com_scale"]),
                    inertia_scale=tuple(float(x) for x in v["inertia_scale"]),
                    friction_scale=float(v["friction_scale"][0]), fault_time=spec.fault_time, profile=spec.profile,
                    seed=0)


def ranked(result: dict) -> list[dict]:
    """The starts' worst feasible iterates (``search``'s "best", a start without one left out), worst first by
    ep_max_after_1s: the order of worst0, worst1, ..."""
    return sorted((b for b in result["best"] if b is not None), key=lambda b: -b["ep_max_after_1s"])


def worst_scenarios(result: dict, spec: WorstCaseSpec, count: int | None = None) -> list[Scenario]:
    """The starts' worst feasible points, worst first (``ranked``), as scenarios named worst0, worst1, ...
    under the search's profile and fault time (``count``: the first so many)."""
    found = ranked(result)
    return [scenario_at(spec, b["point"], f"worst{k}") for k, b in enumerate(found[:count])]


#: Points per forward call of ``monte_carlo`` at most (one compiled batch shape; the last call is padded).
MONTE_CARLO_CHUNK = 1024


def monte_carlo(problem: Problem, gains: Gains, n: int, key, log=lambda msg: None,
                chunk: int = MONTE_CARLO_CHUNK) -> dict:
    """The search's rival at the same box: ``n`` points drawn uniformly from it (``key``), each one forward
    rollout (``Problem.value``, in chunks of at most ``chunk``: on a GPU, which is latency-bound, as large as memory
    allows). Returns {"n", "ep_max_after_1s" (m) and
    "demand_ratio" per draw, "n_feasible" (ratio within the margin), "n_diverged" (feasible draws whose run
    diverged), "worst": the feasible finite draw of the largest ep_max_after_1s (its index, value, ratio and
    box point; None where there is none)}."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"worst-case.monte_carlo: must be an integer >= 1, got {n!r}")
    d = problem.lo.size
    u = np.asarray(jax.random.uniform(key, (n, d)), np.float64)
    ep, ratio = np.empty(n), np.empty(n)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise InputError(f"worst-case.chunk: must be an integer >= 1, got {chunk!r}")
    chunk = min(n, chunk)
    for i in range(0, n, chunk):
        part = u[i:i + chunk]
        pad = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), 0)])
        _, (e, r) = problem.value(jnp.asarray(pad, problem.dtype), gains)
        ep[i:i + len(part)], ratio[i:i + len(part)] = np.asarray(e)[:len(part)], np.asarray(r)[:len(part)]
        log(f"worst-case: Monte Carlo {min(i + chunk, n):,}/{n:,}")
    feasible = ratio <= problem.spec.margin
    ok = feasible & np.isfinite(ep)
    worst = None
    if ok.any():
        k = int(np.argmax(np.where(ok, ep, -np.inf)))
        worst = {"index": k, "ep_max_after_1s": float(ep[k]), "demand_ratio": float(ratio[k]),
                 "point": problem.point(u[k]).tolist()}
    return {"n": n, "ep_max_after_1s": ep.tolist(), "demand_ratio": ratio.tolist(), "n_feasible": int(feasible.sum()),
            "n_diverged": int((feasible & ~np.isfinite(ep)).sum()), "worst": worst}
