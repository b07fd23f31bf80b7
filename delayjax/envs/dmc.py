"""DeepMind Control tasks on MJX: a single-instance ``DMCEnv`` and the batched ``make``.

``DMCEnv(task, obs=..., action_repeat=..., physics=...)`` follows ``delayjax.envs.protocol.Env``
for one environment and never resets itself (wrap it in ``DelayedEnv`` or batch it with
``make``). One agent step applies the action for ``action_repeat`` control steps; a control step
is the task's ``n_substeps`` physics steps with ``ctrl = action`` (``physics.control_step``,
dm_control's stepping). ``state.reward`` sums the control-step rewards of the agent step.

Episodes last exactly dm_control's time limit, 1000 control steps for every task here (finger
20 s at 0.02 s, walker 25 s at 0.025 s, cartpole 10 s at 0.01 s), whatever the repeat: an
episode takes ``ceil(1000 / action_repeat)`` agent steps and, when the repeat does not divide
1000, the last one runs only the remaining control steps (and sums only their rewards). The
step that reaches the limit returns ``done = truncated = True``; stepping a finished state
changes nothing and gives reward 0. A non-finite ``qpos`` or ``qvel`` (diverged physics, where
dm_control raises ``PhysicsError``) also ends the episode, with ``truncated = False``.

Actions: float ``[action_size]`` (``[num_envs, action_size]`` for ``make``); a wrong shape raises
``ValueError`` at trace time. Values outside ``[-1, 1]`` (the actuators' ``ctrlrange``) are
clipped, which is what MuJoCo applies to ctrl-limited actuators anyway (dm_control passes the
raw action to MuJoCo, which clamps it; the one reward that reads ``ctrl``, cartpole's
``small_control``, is 0 at and beyond the bounds either way).

Observations: ``obs="proprio"``: dm_control's observation dict flattened into float32 ``[D]`` in
dm_control's key order (``observation_layout(task)``; the dict itself: ``observation_dict``).
``obs="pixels"``: uint8 ``[64, 64, 3]`` from camera 0, rendered in the step by
``delayjax.envs.render``.

``make(task, ...)`` is ``VectorEnv(DMCEnv(...), num_envs, own_keys=True)``: ``num_envs``
environments on a leading axis (their states ``state.inner``), reset automatically inside its
jitted ``step``: the step that ends an episode returns its last observation with ``done = True``;
the next ``step`` ignores its action and returns the first state of a new episode (fresh random
initial state from the environment's own ``state.key``, ``first = True``, reward 0,
``done = False``), as ``DelayedEnv`` does, so the agent sees every observation (DreamerV3's
``is_first`` / ``is_last``).
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from delayjax._checks import is_int
from delayjax.envs import cartpole, finger, walker
from delayjax.envs import physics as sim
from delayjax.envs.names import check_task
from delayjax.envs.task import Task
from delayjax.envs.vector import VectorEnv
from delayjax.options import MAX_ACTION_REPEAT, OBS

IMAGE_SIZE = 64  # pixels, square
CAMERA = 0


def get_task(name: str) -> Task:
    """The ``Task`` called ``name``; raises ``ValueError`` listing the valid names."""
    check_task(name)
    return next(t for t in (*finger.TASKS, *walker.TASKS, *cartpole.TASKS) if t.name == name)


def observation_layout(task: str) -> tuple[tuple[str, int], ...]:
    """``(key, size)`` of each part of the flat proprio observation, in order.

    finger_spin: position 4, velocity 3, touch 2 (9). finger_turn_*: those, then
    target_position 2, dist_to_target 1 (12). walker_*: orientations 14, height 1, velocity 9
    (24). cartpole_*: position 3, velocity 2 (5). See each domain module for the meanings.
    """
    t = get_task(task)
    return _layout(t, sim.put_model(t.prepare(sim.suite_model(t.domain, "dm_control"))))


def _layout(task: Task, model: mjx.Model) -> tuple[tuple[str, int], ...]:
    keys: list[str] = []

    def parts(data: mjx.Data) -> list[jax.Array]:
        obs = task.observation(model, data, jnp.zeros(3, jnp.float32))
        keys.extend(obs)  # read here: a dict passed through JAX comes back with sorted keys
        return list(obs.values())

    shapes = jax.eval_shape(parts, mjx.make_data(model))
    return tuple((key, math.prod(s.shape)) for key, s in zip(keys, shapes, strict=True))


def flatten_observation(
    obs: dict[str, jax.Array], layout: tuple[tuple[str, int], ...]
) -> jax.Array:
    """dm_control's ``flatten_observation``: the values concatenated in ``layout``'s key order,
    float32 ``[D]``."""
    return jnp.concatenate([jnp.ravel(obs[key]) for key, _ in layout]).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class DMCConfig:
    """A DMC environment's settings, validated at construction.

    Attributes:
      task: one of ``delayjax.envs.TASKS``.
      obs: ``"pixels"`` (uint8 ``[64, 64, 3]``) or ``"proprio"`` (float32 ``[D]``).
      action_repeat: control steps per agent step, ``1..1000``.
      physics: ``"dm_control"``, ``"fast"`` or ``None`` (the domain's
        ``physics.DEFAULT_PHYSICS``: fast for finger and cartpole, dm_control for walker);
        stored resolved.
    """

    task: str
    obs: str = "pixels"
    action_repeat: int = 2
    physics: str | None = None

    def __post_init__(self) -> None:
        check_task(self.task)
        if self.obs not in OBS:
            raise ValueError(f"unknown obs {self.obs!r}; valid: {', '.join(OBS)}")
        repeat = self.action_repeat
        if not is_int(repeat, numpy=False):
            raise ValueError(f"action_repeat must be an int, got {repeat!r}")
        if not 1 <= repeat <= MAX_ACTION_REPEAT:
            raise ValueError(f"action_repeat must be in 1..{MAX_ACTION_REPEAT}, got {repeat}")
        domain = get_task(self.task).domain
        object.__setattr__(self, "physics", sim.check_physics(self.physics, domain))


@struct.dataclass
class DMCState:
    """State of one DMC environment (``make``'s env holds them as ``state.inner``, every leaf
    ``[num_envs, ...]``).

    Attributes:
      data: the MJX physics state, position/velocity stages current, target written in.
      obs: float32 ``[D]`` (proprio) or uint8 ``[64, 64, 3]`` (pixels).
      reward: float32 ``[]``, summed over the control steps of the last agent step.
      done: bool ``[]``, the episode is over (``state.obs`` is its last observation).
      truncated: bool ``[]``, ``done`` by the time limit.
      first: bool ``[]``, this is the episode's first state.
      step: int32 ``[]``, control steps since the episode began (1000 at the time limit).
      target: float32 ``[3]``, the episode's target (world, m; zeros for tasks without one).
      key: the PRNG key the next episode's initial state is drawn from (by ``make``'s
        auto-reset).
    """

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    first: jax.Array
    step: jax.Array
    target: jax.Array
    key: jax.Array


class DMCEnv:
    """One DMC task on MJX, no automatic reset (see the module docstring).

    Attributes:
      config: the validated ``DMCConfig``.
      task: the ``Task``.
      mj_model: the task's MuJoCo model (suite XML, physics setting, task edits).
      model: ``mj_model`` on device (``mjx.Model``).
      n_substeps: physics steps per control step.
      episode_length: control steps per episode (1000).
      layout: ``observation_layout(task)``.
    """

    def __init__(
        self,
        task: str,
        *,
        obs: str = "pixels",
        action_repeat: int = 2,
        physics: str | None = None,
    ) -> None:
        self.config = DMCConfig(task, obs=obs, action_repeat=action_repeat, physics=physics)
        self.task = get_task(task)
        self.mj_model = self.task.prepare(sim.suite_model(self.task.domain, self.config.physics))
        self.model = sim.put_model(self.mj_model)
        self.n_substeps = sim.n_substeps(self.task.control_timestep, self.mj_model.opt.timestep)
        self.episode_length = round(self.task.time_limit / self.task.control_timestep)
        self.layout = _layout(self.task, self.model)
        self._scene = None
        if self.config.obs == "pixels":
            from delayjax.envs import render  # the renderer is only needed for pixels

            self._render = render.render_rgb
            self._scene = render.make_scene(
                self.mj_model, camera=CAMERA, height=IMAGE_SIZE, width=IMAGE_SIZE
            )

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def action_repeat(self) -> int:
        return self.config.action_repeat

    @property
    def physics(self) -> str:
        """The physics setting in use, ``"dm_control"`` or ``"fast"``."""
        return self.config.physics

    @property
    def agent_steps_per_episode(self) -> int:
        return -(-self.episode_length // self.action_repeat)

    @property
    def observation_spec(self) -> jax.ShapeDtypeStruct:
        """Shape and dtype of ``state.obs`` of one environment."""
        if self.config.obs == "pixels":
            return jax.ShapeDtypeStruct((IMAGE_SIZE, IMAGE_SIZE, 3), jnp.uint8)
        return jax.ShapeDtypeStruct((sum(n for _, n in self.layout),), jnp.float32)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self.observation_spec.shape)

    def observation_dict(self, state: DMCState) -> dict[str, jax.Array]:
        """dm_control's observation dict of ``state`` (float32 values, an ``OrderedDict``, whose
        key order JAX keeps), also for pixel envs."""
        obs = self.task.observation(self.model, state.data, state.target)
        return OrderedDict((key, jnp.asarray(obs[key], jnp.float32)) for key, _ in self.layout)

    def _observe(self, data: mjx.Data, target: jax.Array) -> jax.Array:
        if self._scene is not None:
            return self._render(self._scene, data)
        return flatten_observation(self.task.observation(self.model, data, target), self.layout)

    def reset(self, key: jax.Array) -> DMCState:
        """The first state of an episode drawn with ``key``."""
        k_init, k_next = jax.random.split(key)
        init = self.task.initial_state(k_init, self.model, mjx.make_data(self.model))
        return self.reset_to(init.qpos, init.qvel, init.target, k_next)

    def reset_to(
        self, qpos: jax.Array, qvel: jax.Array, target: jax.Array, key: jax.Array
    ) -> DMCState:
        """The first state of an episode that starts at ``qpos [nq]``, ``qvel [nv]`` and
        ``target [3]`` (world, m; zeros for tasks without one); ``key`` draws later episodes."""
        target = jnp.asarray(target, jnp.float32)
        data = sim.initial_data(self.model, qpos, qvel)
        data = self.task.after_forward(self.model, data, target)
        false = jnp.zeros((), bool)
        return DMCState(
            data=data,
            obs=self._observe(data, target),
            reward=jnp.zeros((), jnp.float32),
            done=false,
            truncated=false,
            first=jnp.ones((), bool),
            step=jnp.zeros((), jnp.int32),
            target=target,
            key=key,
        )

    def _control_step(
        self, data: mjx.Data, ctrl: jax.Array, target: jax.Array
    ) -> tuple[mjx.Data, jax.Array]:
        """One control step and its reward (float32 ``[]``)."""
        data = sim.control_step(self.model, data, ctrl, self.n_substeps)
        data = self.task.after_forward(self.model, data, target)
        return data, self.task.reward(self.model, data, target).astype(jnp.float32)

    def step(self, state: DMCState, action: jax.Array) -> DMCState:
        """Applies ``action`` (float ``[action_size]``) for ``action_repeat`` control steps."""
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(
                f"action must have shape ({self.action_size},) for one environment, got "
                f"{action.shape}"
            )
        ctrl = sim.clip_ctrl(self.model, action.astype(state.data.ctrl.dtype))

        def repeat(carry, _):
            data, step, total = carry
            live = step < self.episode_length
            data, reward = jax.lax.cond(
                live,
                lambda d: self._control_step(d, ctrl, state.target),
                lambda d: (d, jnp.zeros((), jnp.float32)),
                data,
            )
            return (data, step + live, total + reward), None

        start = (state.data, state.step, jnp.zeros((), jnp.float32))
        (data, step, reward), _ = jax.lax.scan(repeat, start, None, length=self.action_repeat)
        finite = jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all()
        time_up = step >= self.episode_length
        return state.replace(
            data=data,
            obs=self._observe(data, state.target),
            reward=reward,
            done=time_up | ~finite,
            truncated=time_up & finite,
            first=jnp.zeros((), bool),
            step=step,
        )


def make(
    task: str,
    *,
    obs: str = "pixels",
    num_envs: int = 1,
    action_repeat: int = 2,
    physics: str | None = None,
) -> VectorEnv:
    """``num_envs`` environments of ``task``, batched and auto-resetting (module docstring)."""
    env = DMCEnv(task, obs=obs, action_repeat=action_repeat, physics=physics)
    return VectorEnv(env, num_envs, own_keys=True)
