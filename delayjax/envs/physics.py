"""dm_control suite models and the MJX physics that steps them the way dm_control does.

Models come from dm_control's own suite modules (``dm_control.suite.<domain>
.get_model_and_assets()``), so the XML is never copied. Two physics settings:

* ``"dm_control"``: the XML's own ``<option>`` (timestep, integrator, cone, solver, iterations,
  line-search iterations, tolerances), i.e. the physics dm_control simulates.
* ``"fast"``: MuJoCo Playground-style reduced solver effort (``FAST_OPTIONS``): a few solver
  and line-search iterations. Timesteps, integrators, cones, geometry and tasks are unchanged.

The one edit both settings make: MJX does not implement ``<flag energy="enable"/>`` (cartpole
sets it), so it is cleared; it only fills ``data.energy``, which no task reads.

A control step follows dm_control's default ("legacy") stepping, which keeps position- and
velocity-dependent fields in sync with ``qpos``/``qvel`` after every step: each physics substep
is MuJoCo's ``mj_step2`` (actuation, acceleration, constraint solve, acceleration sensors,
integration) followed by ``mj_step1`` (kinematics, collision, constraints, position and velocity
sensors) at the new state. So after a control step every position/velocity quantity (``xpos``,
``sensordata`` of position/velocity sensors, ``cam_xpos``) belongs to the new state, while
acceleration sensors (finger's touch) hold the values of the last substep's start, exactly as in
dm_control. This costs the same as ``n_substeps`` calls of ``mjx.step``.

Agreement (``benchmarks/results/physics_divergence.md``): in float64, ``"dm_control"``
reproduces dm_control's trajectories to ~1e-13 while no geoms touch. MJX's capsule contacts
have normals 1e-5 .. 1e-3 rad off C MuJoCo's on penetrating contacts (same distances), so
trajectories in contact drift apart slowly (finger: 3e-5 rad after 10 control steps), and the
chaotic walker then diverges as a float32-sized perturbation of C MuJoCo itself does. In float32
(the default) the errors start at rounding level.
"""

from __future__ import annotations

import dataclasses
import importlib
import warnings
from types import MappingProxyType

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from delayjax.options import PHYSICS

DOMAINS = ("finger", "walker", "cartpole")

_INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """Overrides of a model's ``<option>``; ``None`` keeps the XML's value.

    Attributes:
      timestep: physics timestep in seconds (must divide the control timestep).
      integrator: ``"euler"``, ``"rk4"`` or ``"implicitfast"``.
      cone: friction cone, ``"pyramidal"`` or ``"elliptic"``.
      iterations: maximum constraint-solver iterations (>= 1).
      ls_iterations: maximum line-search iterations per solver iteration (>= 1).
      eulerdamp: implicit joint damping in the Euler integrator.
    """

    timestep: float | None = None
    integrator: str | None = None
    cone: str | None = None
    iterations: int | None = None
    ls_iterations: int | None = None
    eulerdamp: bool | None = None

    def __post_init__(self) -> None:
        if self.timestep is not None and not self.timestep > 0:
            raise ValueError(f"timestep must be positive, got {self.timestep}")
        if self.integrator is not None and self.integrator not in _INTEGRATORS:
            raise ValueError(
                f"unknown integrator {self.integrator!r}; valid: {', '.join(_INTEGRATORS)}"
            )
        if self.cone is not None and self.cone not in _CONES:
            raise ValueError(f"unknown cone {self.cone!r}; valid: {', '.join(_CONES)}")
        for name in ("iterations", "ls_iterations"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")


# MuJoCo Playground's reduced solver effort (its finger.xml / walker.xml: iterations 2,
# ls_iterations 8 / 5) at dm_control's own timesteps, integrators and geometry. Measured
# (benchmarks/results/physics_divergence.md), two of Playground's other changes were dropped:
# finger keeps the elliptic cone with 4 iterations (pyramidal, or elliptic with 2-3, leaves
# dm_control's trajectories at the first contact and is no faster here), and Euler damping
# stays on (turning it off changes free motion and saves nothing).
FAST_OPTIONS = MappingProxyType(
    {
        "finger": PhysicsOptions(iterations=4, ls_iterations=8),
        "walker": PhysicsOptions(iterations=2, ls_iterations=5),
        "cartpole": PhysicsOptions(iterations=2, ls_iterations=5),
    }
)

#: What ``physics=None`` resolves to: the faster setting where it reproduces dm_control
#: (finger and cartpole: the same trajectories as "dm_control", 2.4x and 1.6x faster for 64
#: envs on the CPU), dm_control's own where "fast" changes the dynamics (walker: 7x faster, but
#: one control step from the same state moves qvel by 0.3 m/s (median) and the mean reward of
#: random actions by 20%).
DEFAULT_PHYSICS = MappingProxyType({"finger": "fast", "walker": "dm_control", "cartpole": "fast"})


def check_physics(physics: str | None, domain: str) -> str:
    """The physics setting ``physics`` names for ``domain`` (``None``: ``DEFAULT_PHYSICS``), or
    ``ValueError`` listing the valid ones."""
    if physics is None:
        return DEFAULT_PHYSICS[check_domain(domain)]
    if physics not in PHYSICS:
        raise ValueError(f"unknown physics {physics!r}; valid: {', '.join(PHYSICS)} or None")
    return physics


def check_domain(domain: str) -> str:
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; valid: {', '.join(DOMAINS)}")
    return domain


def load_model(domain: str) -> mujoco.MjModel:
    """The dm_control suite model of ``domain``, exactly as dm_control compiles it."""
    check_domain(domain)
    with warnings.catch_warnings():
        # dm_control's import probes GLFW, which warns without a display; no window is opened.
        warnings.filterwarnings("ignore", message=".*DISPLAY environment variable")
        module = importlib.import_module(f"dm_control.suite.{domain}")
    xml, assets = module.get_model_and_assets()
    if isinstance(xml, bytes):
        xml = xml.decode()
    return mujoco.MjModel.from_xml_string(xml, assets)


def configure(mj_model: mujoco.MjModel, options: PhysicsOptions) -> mujoco.MjModel:
    """A copy of ``mj_model`` with ``options`` applied and the energy flag cleared (see module
    docstring)."""
    m = mj_model.__copy__()
    opt = m.opt
    opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    if options.timestep is not None:
        opt.timestep = options.timestep
    if options.integrator is not None:
        opt.integrator = _INTEGRATORS[options.integrator]
    if options.cone is not None:
        opt.cone = _CONES[options.cone]
    if options.iterations is not None:
        opt.iterations = options.iterations
    if options.ls_iterations is not None:
        opt.ls_iterations = options.ls_iterations
    if options.eulerdamp is not None:
        bit = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        opt.disableflags = (opt.disableflags & ~bit) | (0 if options.eulerdamp else bit)
    return m


def physics_options(domain: str, physics: str | None) -> PhysicsOptions:
    """The ``<option>`` overrides of a physics setting for ``domain``."""
    physics = check_physics(physics, domain)
    return PhysicsOptions() if physics == "dm_control" else FAST_OPTIONS[check_domain(domain)]


def suite_model(domain: str, physics: str | None = None) -> mujoco.MjModel:
    """The suite model of ``domain`` under a physics setting (see module docstring)."""
    return configure(load_model(domain), physics_options(domain, physics))


def n_substeps(control_timestep: float, timestep: float, tol: float = 1e-8) -> int:
    """Physics steps per control step; the control timestep must be a whole multiple of the
    physics timestep (dm_control's ``compute_n_steps`` rule)."""
    ratio = control_timestep / timestep
    if control_timestep < timestep or abs(ratio - round(ratio)) > tol:
        raise ValueError(
            f"control timestep {control_timestep} s is not a whole multiple of the physics "
            f"timestep {timestep} s"
        )
    return round(ratio)


def put_model(mj_model: mujoco.MjModel) -> mjx.Model:
    """``mjx.put_model`` with the pure-JAX implementation (runs on any XLA device)."""
    return mjx.put_model(mj_model, impl="jax")


def sync_position_velocity(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """MuJoCo's ``mj_step1``: position- and velocity-dependent quantities and sensors."""
    d = mjx.fwd_position(m, d)
    d = mjx.sensor_pos(m, d)
    d = mjx.fwd_velocity(m, d)
    return mjx.sensor_vel(m, d)


def _acceleration(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The acceleration stage of ``mjx.forward`` on data whose position/velocity stages are
    current (``mjx.forward`` minus ``sync_position_velocity``)."""
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:  # no constraint rows at all (static), as in mjx.forward
        return d.replace(qacc=d.qacc_smooth)
    d = mjx.solve(m, d)
    return mjx.sensor_acc(m, d)


def _integrate(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    integrator = m.opt.integrator
    if integrator == mjx.IntegratorType.EULER:
        return mjx.euler(m, d)
    if integrator == mjx.IntegratorType.IMPLICITFAST:
        return mjx.implicit(m, d)
    if integrator == mjx.IntegratorType.RK4:
        return mjx.rungekutta4(m, d)
    raise NotImplementedError(f"integrator {integrator} is not supported")


def substep(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """One physics step of dm_control's legacy stepping: ``mj_step2`` then ``mj_step1``.

    ``d`` must have current position/velocity stages (after ``forward`` or a ``substep``).
    """
    return sync_position_velocity(m, _integrate(m, _acceleration(m, d)))


def control_step(m: mjx.Model, d: mjx.Data, ctrl: jax.Array, n: int) -> mjx.Data:
    """``n`` physics substeps with ``ctrl`` (float ``[nu]``) held, as dm_control's
    ``physics.set_control(ctrl); physics.step(n)``."""
    d = d.replace(ctrl=ctrl)
    if n == 1:
        return substep(m, d)
    return jax.lax.fori_loop(0, n, lambda _, x: substep(m, x), d)


def clip_ctrl(m: mjx.Model, ctrl: jax.Array) -> jax.Array:
    """``ctrl`` clipped to the ``ctrlrange`` of ctrl-limited actuators (what MuJoCo applies)."""
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    limited = jnp.asarray(m.actuator_ctrllimited)
    return jnp.where(limited, jnp.clip(ctrl, lo, hi), ctrl)


def initial_data(m: mjx.Model, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
    """A fresh state at ``qpos [nq]``, ``qvel [nv]`` with ``ctrl = 0`` after ``mjx.forward``
    (dm_control's ``after_reset``: ``mj_forward`` with actuation disabled)."""
    d = mjx.make_data(m).replace(qpos=qpos, qvel=qvel)
    return mjx.forward(m, d)


def contacts_at(m: mjx.Model, d: mjx.Data, qpos: jax.Array) -> mjx.Data:
    """``d`` moved to ``qpos`` with kinematics and collision detection (only) done."""
    return mjx.collision(m, mjx.kinematics(m, d.replace(qpos=qpos)))


def penetrating_contacts(d: mjx.Data) -> jax.Array:
    """Number of contacts MuJoCo would report in ``data.ncon`` (distance <= margin - gap, both
    0 in these models), int32 ``[]``; ``d`` must have had collision detection."""
    contact = d._impl.contact
    if contact.dist.shape[0] == 0:
        return jnp.zeros((), jnp.int32)
    return jnp.sum(contact.dist <= contact.includemargin).astype(jnp.int32)


def sensor(m: mjx.Model, d: mjx.Data, name: str) -> jax.Array:
    """The readings of the sensor called ``name`` (``[dim]``)."""
    i = mjx.name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)
    if i < 0:
        raise ValueError(f"the model has no sensor {name!r}")
    adr, dim = int(m.sensor_adr[i]), int(m.sensor_dim[i])
    return d.sensordata[adr : adr + dim]


def object_id(m: mjx.Model | mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    """The id of the model object ``name`` of type ``kind``; raises ``ValueError`` if absent."""
    i = mjx.name2id(m, kind, name)
    if i < 0:
        raise ValueError(f"the model has no {kind.name[6:].lower()} {name!r}")
    return i


def random_joint_positions(key: jax.Array, m: mjx.Model) -> jax.Array:
    """``qpos0`` with joints drawn as dm_control's ``randomize_limited_and_rotational_joints``
    draws them: limited hinges and slides uniform in their range, unlimited hinges uniform in
    ``[-pi, pi)``, unlimited slides left at ``qpos0``. Every joint gets its own draw.

    Returns ``[nq]`` (the model's float dtype). Ball and free joints are not supported (no task
    here has them).
    """
    types = np.asarray(m.jnt_type)
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    if not np.all((types == hinge) | (types == slide)):
        raise NotImplementedError("only hinge and slide joints can be randomised")
    limited = np.asarray(m.jnt_limited, bool)
    lo = jnp.where(limited, m.jnt_range[:, 0], -jnp.pi)
    hi = jnp.where(limited, m.jnt_range[:, 1], jnp.pi)
    value = jax.random.uniform(key, (m.njnt,), minval=lo, maxval=hi)
    drawn = np.flatnonzero(limited | (types == hinge))
    adr = np.asarray(m.jnt_qposadr)[drawn]
    return m.qpos0.at[adr].set(value[drawn].astype(m.qpos0.dtype))
