"""Where the closed loop's time goes on one device: the sweep's rollout against variants of it.

Each variant is one compiled ``jit(vmap(rollout))`` of ``--steps`` control steps over a batch of sampled
plants (realistic profile unless the variant says otherwise). All are built and called once (that call
compiles), then called ``--rounds`` times in turn, interleaved, so that a slow spell of a shared machine
falls on every variant alike; the best and the median of these calls are reported. Variants: the sweep's
closed loop (MJX's mass matrix sparse, factorised by MJX's own L^T D L as C MuJoCo does; the friction
step's 3x3 solve in closed form: no library call); with the mass matrix dense (a batched Cholesky and
triangular solves), alone and with the friction solve by a batched LU as well (the closed loop as it was);
the library solve alone; the physics substeps' scan unrolled; without a stage (explicit friction instead
of the split's mass-matrix pass; the ideal profile; semi-implicit Euler instead of RK4); a bare
``mjx.step`` loop, sparse and dense; ``mjx.forward`` alone.

    python sweeps/profile_step.py --batch 16384 65536 --steps 400 --hlo --out runs/profile_step.json

``--hlo`` adds each program's kernel count (fusions, and library calls by target) from XLA's compiled text.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import re
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.control import gains as gm
from asmc_jax.drivers.mjx import MJXDriver
from asmc_jax.model import robot
from asmc_jax.model.robot import quiet_import
from asmc_jax.scenario import plants, scenarios
from asmc_jax.sim import physics
from asmc_jax.sim import step as step_module
from asmc_jax.sim.step import SimConfig

with quiet_import():
    from mujoco import mjx


def call_s(fn, args):
    """Seconds of one call, to the results on the host."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def hlo_stats(fn, args):
    """Kernels of the compiled program: fusions and library calls (by target), from XLA's compiled text."""
    text = fn.lower(*args).compile().as_text()
    calls = {}
    for target in re.findall(r'custom_call_target="([^"]+)"', text):
        calls[target] = calls.get(target, 0) + 1
    return {"fusions": len(re.findall(r"\bfusion\(", text)), "custom_calls": calls, "hlo_chars": len(text)}


def dense(mj_model):
    """A copy of the model whose MJX mass matrix is dense (a batched Cholesky and triangular solves per
    evaluation: MJX's default below 60 dofs, which ``physics.put_model`` replaces by the sparse one)."""
    out = copy.deepcopy(mj_model)
    out.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    return out


def patched(build, owner, name, value):
    """The variant ``build`` returns, with ``owner.name`` replaced by ``value`` while it is traced (calls
    and lowering)."""
    fn, args = build()

    class Patched:
        def __call__(self, *a):
            return self._with(fn, *a)

        def lower(self, *a):
            return self._with(fn.lower, *a)

        @staticmethod
        def _with(f, *a):
            orig = getattr(owner, name)
            setattr(owner, name, value)
            try:
                return f(*a)
            finally:
                setattr(owner, name, orig)

    return Patched(), args


def library_solve(build):
    """The closed loop with the friction step's 3x3 solve by ``linalg.solve`` (a batched LU) instead of the
    closed-form Cholesky (``physics.spd_solve``)."""
    return patched(build, physics, "spd_solve", lambda a, b, xp=jnp: xp.linalg.solve(a, b[..., None])[..., 0])


def unrolled_substeps(build):
    """The closed loop with the physics substeps' scan unrolled (no inner while loop)."""
    scan = jax.lax.scan

    def unrolled(f, init, xs=None, length=None, **kw):
        if xs is None:  # the substeps' scan; the rollout's scans over the reference rows
            kw["unroll"] = True
        return scan(f, init, xs, length=length, **kw)

    return patched(build, step_module.jax.lax, "scan", unrolled)


def closed_loop(mj_model, sim, batch, profile):
    """The program a sweep's chunk runs (``MJXDriver.submit``'s: the rollout and its metrics), not kept on
    disk, so that every variant is traced here."""
    driver = MJXDriver(mj_model, sim, programs=None)
    drawn = scenarios.sample_batch(jax.random.key(0), batch, profile=profile)
    return driver.program(), driver.inputs(plants.plant_batch(mj_model, drawn, np.float32), gm.paper_gains())


def bare(mj_model, sim, batch, forward_only=False):
    driver = MJXDriver(mj_model, sim)
    drawn = scenarios.sample_batch(jax.random.key(0), batch, profile="ideal")
    plant = driver.put_plants(driver.host_plants(plants.plant_batch(mj_model, drawn, np.float32)))
    with quiet_import():
        data0 = driver.replicate(mjx.make_data(driver.model, impl="jax"))
    n = sim.n_steps * sim.physics_substeps * (4 if forward_only else 1)

    def one(p):
        model = plants.perturb(driver.model, p)

        def body(d, _):
            d = d.replace(ctrl=0.1 * jnp.sin(d.qpos) - 0.01 * d.qvel)
            if forward_only:
                d = mjx.forward(model, d)
                return d.replace(qvel=d.qvel + 1e-6 * d.qacc), None
            return mjx.step(model, d), None

        d, _ = jax.lax.scan(body, data0, None, length=n)
        return jnp.concatenate([d.qpos, d.qvel])

    return jax.jit(jax.vmap(one)), (plant,)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, nargs="+", default=[1024])
    ap.add_argument("--steps", type=int, default=200, help="control steps per rollout")
    ap.add_argument("--variants", nargs="+", default=None)
    ap.add_argument("--rounds", type=int, default=3, help="timed calls of each variant, interleaved")
    ap.add_argument("--hlo", action="store_true", help="count each program's kernels (fusions, library calls)")
    ap.add_argument("--out", default="runs/profile_step.json")
    args = ap.parse_args()
    mj_model = robot.load_model()
    base = SimConfig(horizon=args.steps * 1e-3)
    variants = {
        "closed_loop": lambda b: closed_loop(mj_model, base, b, "realistic"),
        "explicit_friction": lambda b: closed_loop(mj_model, dataclasses.replace(base, friction="explicit"), b, "realistic"),
        "ideal_profile": lambda b: closed_loop(mj_model, base, b, "ideal"),
        "euler": lambda b: closed_loop(mj_model, dataclasses.replace(base, integrator="euler"), b, "realistic"),
        "dense_m": lambda b: closed_loop(dense(mj_model), base, b, "realistic"),
        "dense_m_library_solve": lambda b: library_solve(lambda: closed_loop(dense(mj_model), base, b, "realistic")),
        "library_solve": lambda b: library_solve(lambda: closed_loop(mj_model, base, b, "realistic")),
        "unrolled_substeps": lambda b: unrolled_substeps(lambda: closed_loop(mj_model, base, b, "realistic")),
        "bare_mjx_step": lambda b: bare(mj_model, base, b),
        "bare_mjx_step_dense_m": lambda b: bare(dense(mj_model), base, b),
        "mjx_forward_x4": lambda b: bare(mj_model, base, b, forward_only=True),
    }
    chosen = args.variants or list(variants)
    dev = jax.devices()[0]
    record = {"device": f"{dev.platform}: {dev.device_kind}", "steps": args.steps, "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "results": []}

    def save():
        with open(args.out + ".tmp", "w") as f:
            json.dump(record, f, indent=1)
        os.replace(args.out + ".tmp", args.out)

    for b in args.batch:
        built, rows = {}, {}
        for name in chosen:  # first calls (they compile)
            fn, fargs = variants[name](b)
            rows[name] = {"variant": name, "batch": b, "first_call_s": call_s(fn, fargs), "calls_s": []}
            if args.hlo:
                rows[name]["hlo"] = hlo_stats(fn, fargs)
            built[name] = fn, fargs
            record["results"].append(rows[name])
        # interleaved rounds, so that a slow spell of a shared machine falls on every variant alike
        for _ in range(args.rounds):
            for name, (fn, fargs) in built.items():
                row = rows[name]
                row["calls_s"].append(call_s(fn, fargs))
                best = min(row["calls_s"])
                row.update(best_s=best, median_s=float(np.median(row["calls_s"])),
                           ms_per_control_step=1e3 * best / args.steps, control_steps_per_s=b * args.steps / best)
            save()
        for name in chosen:
            print(json.dumps({k: v for k, v in rows[name].items() if k != "calls_s"}), flush=True)

if __name__ == "__main__":
    main()
