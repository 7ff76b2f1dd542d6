"""Serpent 1 parameters and the MuJoCo model.

Two independent descriptions of the same robot live here:

* ``NOMINAL``: the paper's nominal parameters (Table 1, eq. 24) as plain numbers. The controller's
  analytic model (``asmc_jax.model.dynamics``) is built from these, exactly as in the paper.
* ``load_model``: the MJCF file ``mjcf/serpent1.xml``, the plant. Perturbations are applied to the loaded
  model in code (``asmc_jax.scenario.plants``).

A test checks that both give the same mass matrix at random configurations.

Units: m, kg, kg m^2, rad. Body frames sit at each link's proximal joint, x along the link, z up.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from asmc_jax.data import default_mjcf
from asmc_jax.errors import InputError

#: Default robot model, ``mjcf/serpent1.xml`` (package data ``asmc_jax.mjcf``).
DEFAULT_MJCF = default_mjcf()

#: MuJoCo body names of the three moving links, in joint order.
LINK_BODIES = ("link1", "link2", "link3")
JOINTS = ("joint1", "joint2", "joint3")
N_JOINTS = 3


class ModelError(InputError):
    """A robot model file is missing or does not describe the Serpent 1 structure."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RobotParams:
    """Rigid-body parameters of the three links (a pytree of arrays).

    Attributes:
      a: (3,) link lengths a1, a2, a3 of DH Table 1, m.
      mass: (3,) link masses, kg.
      com: (3, 3) centre of mass of link i in its body frame (origin at joint i, x along the link,
        z up), m.
      inertia: (3, 3, 3) inertia tensor of link i about its centre of mass, body axes, kg m^2.
      gravity: (3,) gravity vector in the base frame, m/s^2.
    """

    a: jax.Array
    mass: jax.Array
    com: jax.Array
    inertia: jax.Array
    gravity: jax.Array

    def astype(self, dtype) -> "RobotParams":
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)


def _sym(ixx, iyy, izz, ixy, ixz, iyz):
    return [[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]


def nominal_params(dtype=np.float64) -> RobotParams:
    """The paper's nominal parameters (Table 1, eq. 24), read as ``mjcf/serpent1.xml`` documents.

    Centres of mass are converted from DH frame i (at the distal joint) to the body frame at the
    proximal joint: x_body = a_i + x_DH. Link 3's DH frame is turned by alpha3 = pi about x, so its
    y, z and the products I_xz, I_yz change sign in body axes.
    """
    a = [0.25, 0.15, 0.070]
    r_dh = [[-85.088e-3, 0.0, 69.331e-3], [-80.403e-3, 0.0, 3.111e-3], [-8.101e-3, 0.0, 244.765e-3]]
    flip = [[1, 1, 1], [1, 1, 1], [1, -1, -1]]  # alpha3 = pi for link 3
    com = [[a[i] + r_dh[i][0], flip[i][1] * r_dh[i][1], flip[i][2] * r_dh[i][2]] for i in range(3)]
    inertia = [
        _sym(57.219e-3, 88.702e-3, 33.877e-3, 0.0, 20.2e-3, 0.0),
        _sym(2.220e-3, 6.817e-3, 5.433e-3, 0.0, 0.381e-3, 0.0),
        _sym(48.294e-3, 48.480e-3, 0.423e-3, 0.0, -1.831e-3, 0.0),
    ]
    return RobotParams(
        a=np.asarray(a, dtype),
        mass=np.asarray([3.529, 1.397, 1.315], dtype),
        com=np.asarray(com, dtype),
        inertia=np.asarray(inertia, dtype),
        gravity=np.asarray([0.0, 0.0, -9.807], dtype),
    )


#: Nominal parameters in float64 (NumPy); cast with ``.astype`` for the JAX path.
NOMINAL = nominal_params()


@contextlib.contextmanager
def quiet_import():
    """Silence the notice MJX prints on stdout when the optional Warp backend is absent."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def load_model(path: str | Path | None = None) -> mujoco.MjModel:
    """Load and check a Serpent 1 MJCF file.

    Raises:
      ModelError: the file is missing, is not UTF-8, does not parse (MuJoCo's whole message, on one
        line), or lacks the three hinge joints with vertical
        axes, the three link bodies and one motor per joint.
    """
    path = Path(path) if path is not None else DEFAULT_MJCF
    if not path.is_file():
        raise ModelError(f"model: file {str(path)!r} not found (expected an MJCF file such as mjcf/serpent1.xml)")
    try:
        path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:  # MuJoCo would fail decoding its own message about the bytes
        raise ModelError(f"model: {path} is not UTF-8 text (byte {exc.start}: {exc.reason}); MJCF files are "
                         "UTF-8 XML") from None
    except OSError as exc:
        raise ModelError(f"model: cannot read {path}: {exc.strerror or exc}") from None
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # mujoco raises ValueError with a multi-line message
        # Every line kept, joined: the first is often only a heading ("XML parse error 14:") and the next
        # says what is wrong and where ("Error=XML_ERROR_MISMATCHED_ELEMENT ... Line number=1: ...").
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        reason = "".join(line + ("" if i == len(lines) - 1 else " " if line.endswith(":") else "; ")
                         for i, line in enumerate(lines)) or type(exc).__name__
        raise ModelError(f"model: {path} is not valid MJCF: {reason}") from None
    check_model(model, str(path))
    return model


def check_model(model: mujoco.MjModel, where: str = "model") -> None:
    """Check the structure the simulator relies on; raise ``ModelError`` naming what is wrong."""
    if model.nq != N_JOINTS or model.nv != N_JOINTS:
        raise ModelError(f"{where}: expected 3 degrees of freedom (nq = nv = 3), got nq={model.nq}, nv={model.nv}")
    for i, name in enumerate(JOINTS):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ModelError(f"{where}: joint {name!r} is missing")
        if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ModelError(f"{where}: joint {name!r} must be a hinge")
        if model.jnt_qposadr[jid] != i:
            raise ModelError(f"{where}: joint {name!r} must be degree of freedom {i}")
        if not np.allclose(model.jnt_axis[jid], [0, 0, 1]):
            raise ModelError(f"{where}: joint {name!r} axis must be vertical (0 0 1), got {model.jnt_axis[jid]}")
    for name in LINK_BODIES:
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) < 0:
            raise ModelError(f"{where}: body {name!r} is missing")
    if model.nu != N_JOINTS:
        raise ModelError(f"{where}: expected one motor per joint (nu = 3), got nu={model.nu}")
    for i in range(N_JOINTS):
        if model.actuator_trnid[i, 0] != i or not np.isclose(model.actuator_gear[i, 0], 1.0):
            raise ModelError(f"{where}: actuator {i} must drive joint {i} with gear 1")
    if np.any(model.body_mass[body_ids(model)] <= 0):
        raise ModelError(f"{where}: link masses must be positive")


def model_digest(model: mujoco.MjModel) -> str:
    """SHA-256 of the compiled model's binary form: every number a simulation takes from the robot (masses,
    inertias, joints, options), whatever files it was built from. A run's fingerprint holds it, so that a
    run is never continued on another robot; a MuJoCo version that compiles the same file differently
    counts as another model."""
    buf = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return hashlib.sha256(buf.tobytes()).hexdigest()


def body_ids(model: mujoco.MjModel) -> np.ndarray:
    """MuJoCo body ids of link1..link3, shape (3,)."""
    return np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in LINK_BODIES])


def site_id(model: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
