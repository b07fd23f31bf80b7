"""The collect-and-train loop: environment steps, replay and updates in one jitted scan.

A *chunk* (``Loop.chunk``) is a ``lax.scan`` over blocks; a block is ``env_steps`` steps of the
batched environment (each: act, store the record, step) followed by ``updates`` gradient
updates on windows sampled from the replay (each: sample, train, write the posterior latents
back). ``updates / env_steps`` realises the train ratio::

    updates per env step = train_ratio * num_envs / (batch_size * batch_length)

(train ratio = replayed steps per policy step, DreamerV3's definition). Updates wait until the
replay holds ``train_start`` steps per environment (and at least one window). The host calls
``chunk`` repeatedly and only logs; ``seeds > 1`` trains independent agents in one program by
``vmap`` over the whole loop state (parameters, environments, replay and keys all differ).

Frames (what logs and budgets count) are policy steps times the action repeat.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from delayjax import replay as rb
from delayjax._checks import positive_int
from delayjax.dreamer.agent import ActState, Dreamer, TrainState
from delayjax.dreamer.diagnostics import diagnostics
from delayjax.envs.protocol import terminated


@dataclass(frozen=True)
class LoopConfig:
    """Static settings of the loop.

    Attributes:
      num_envs: environments stepped together (policy steps per env step = ``num_envs``).
      train_ratio: replayed steps per policy step (DreamerV3's; 512 for DMC).
      capacity: replay steps stored per environment.
      train_start: steps per environment in the replay before updates begin (at least one
        window of ``batch_length + 1`` steps is always required).
      blocks_per_chunk: blocks per jitted ``chunk`` call (see module docstring).
      max_denominator: largest ``env_steps`` a block may take to realise the train ratio.
      max_replay_bytes: refuse (``ValueError``, before anything is allocated) a replay larger
        than this, summed over seeds; ``None``: no limit.
      diag_steps / diag_micro: horizon of the d-step prediction error (at most the batch
        length) and the most micro-batches of the gradient variance in ``Loop.diagnose`` (the
        largest count up to it that divides the batch size).
    """

    num_envs: int = 16
    train_ratio: float = 512.0
    capacity: int = 100_000
    train_start: int = 0
    blocks_per_chunk: int = 64
    max_denominator: int = 64
    max_replay_bytes: int | None = None
    diag_steps: int = 8
    diag_micro: int = 4

    def __post_init__(self) -> None:
        for name in ("num_envs", "capacity", "blocks_per_chunk", "max_denominator"):
            positive_int(getattr(self, name), f"LoopConfig.{name}", numpy=False)
        if not self.train_ratio > 0:
            raise ValueError(f"LoopConfig.train_ratio must be > 0, got {self.train_ratio}")
        if self.diag_steps < 1 or self.diag_micro < 2:
            raise ValueError(
                f"LoopConfig needs diag_steps >= 1 and diag_micro >= 2, got {self.diag_steps}, "
                f"{self.diag_micro}"
            )
        if self.train_start < 0:
            raise ValueError(f"LoopConfig.train_start must be >= 0, got {self.train_start}")


def block_shape(config: LoopConfig, batch_size: int, batch_length: int) -> tuple[int, int]:
    """``(env_steps, updates)`` per block, the train ratio as a small fraction.

    Raises ``ValueError`` if the ratio cannot be met within ``max_denominator`` env steps to 1%.
    """
    want = config.train_ratio * config.num_envs / (batch_size * batch_length)
    frac = Fraction(want).limit_denominator(config.max_denominator)
    if frac == 0 or abs(float(frac) - want) > 0.01 * want:
        raise ValueError(
            f"train_ratio {config.train_ratio} with {config.num_envs} envs and batch "
            f"{batch_size}x{batch_length} needs {want:.4g} updates per env step, which no block "
            f"of <= {config.max_denominator} env steps realises; change train_ratio or num_envs"
        )
    return frac.denominator, frac.numerator


@struct.dataclass
class LoopState:
    """Everything the loop carries (one agent; ``seeds > 1`` adds a leading seed axis).

    ``episode_return``/``episode_length`` ``[N]`` run over the current episodes;
    ``env_steps`` counts batched env steps (policy steps = ``env_steps * num_envs``).
    """

    train: TrainState
    env: Any
    act: ActState
    replay: rb.ReplayState
    key: jax.Array
    env_steps: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array


class Loop:
    """Builds ``init(key)`` and ``chunk(state) -> (state, metrics)`` for an agent and a batched,
    auto-resetting env (``envs.make`` or ``envs.VectorEnv``; its ``num_envs`` must match).

    ``metrics`` are means over the chunk of the training metrics (NaN-free zeros before
    training starts, with ``updates_done = 0``), plus ``episodes`` (finished in the chunk),
    ``return_sum`` and ``length_sum`` over them. With ``seeds > 1``, ``init`` takes one key
    and every leaf of the state and metrics has a leading ``[seeds]`` axis. ``chunk`` donates
    its input state.

    ``fused``: one jitted program per chunk (the default on accelerators). On XLA's CPU backend
    convolution gradients inside a loop run about 9x slower than outside one
    (docs/decisions/dreamer.md), so there (``fused=None`` on a CPU) the chunk's blocks are
    driven from the host: one jitted call for the env steps of a block and one per update, same
    keys, same result.
    """

    def __init__(
        self,
        agent: Dreamer,
        env: Any,
        config: LoopConfig,
        seeds: int = 1,
        fused: bool | None = None,
    ) -> None:
        if getattr(env, "num_envs", config.num_envs) != config.num_envs:
            raise ValueError(
                f"env has {env.num_envs} envs but LoopConfig.num_envs is {config.num_envs}"
            )
        if env.action_size != agent.action_size:
            raise ValueError(
                f"env has {env.action_size} actions but the agent was built for {agent.action_size}"
            )
        positive_int(seeds, "seeds", numpy=False)
        c = agent.config
        self.agent, self.env, self.config, self.seeds = agent, env, config, seeds
        self.replay_config = rb.ReplayConfig(
            config.capacity, config.num_envs, c.batch_length + c.replay_context
        )
        self.env_steps, self.updates = block_shape(config, c.batch_size, c.batch_length)
        need = self.replay_bytes() * seeds
        if config.max_replay_bytes is not None and need > config.max_replay_bytes:
            raise ValueError(
                f"the replay needs {need / 2**30:.3g} GiB for {seeds} seed(s) but "
                f"max_replay_bytes allows {config.max_replay_bytes / 2**30:.3g} GiB "
                f"({self.describe_replay()}); lower capacity, num_envs or seeds"
            )
        self.fused = jax.default_backend() != "cpu" if fused is None else bool(fused)

        def batched(fun):
            return jax.vmap(fun) if seeds > 1 else fun

        if seeds > 1:
            self.init = jax.jit(lambda key: jax.vmap(self._init_one)(jax.random.split(key, seeds)))
        else:
            self.init = jax.jit(self._init_one)
        self._diagnose = jax.jit(batched(self._diagnose_one))
        self._evaluate = {}
        if self.fused:
            self.chunk = jax.jit(batched(self._chunk_one), donate_argnums=0)
        else:
            self._env_block = jax.jit(batched(self._env_block_one), donate_argnums=0)
            # No lax.cond here: XLA:CPU runs a conditional's branch as slowly as a loop body.
            self._train_now = jax.jit(batched(self._train_step), donate_argnums=0)
            self._is_ready = jax.jit(batched(self._ready))
            self._reduce = jax.jit(batched(_reduce))
            self.chunk = self._chunk_host

    # -- sizes ------------------------------------------------------------------------------

    @property
    def policy_steps_per_chunk(self) -> int:
        return self.config.blocks_per_chunk * self.env_steps * self.config.num_envs

    @property
    def updates_per_chunk(self) -> int:
        return self.config.blocks_per_chunk * self.updates

    def replay_bytes(self) -> int:
        """Replay memory of one agent (times ``seeds`` in total)."""
        return rb.memory_bytes(self.replay_config, self.agent.example_record())

    def describe_replay(self) -> str:
        return rb.describe(self.replay_config, self.agent.example_record())

    # -- one agent --------------------------------------------------------------------------

    def _init_one(self, key: jax.Array) -> LoopState:
        k_agent, k_env, k_loop = jax.random.split(key, 3)
        n = self.config.num_envs
        return LoopState(
            train=self.agent.init(k_agent),
            env=self.env.reset(k_env),
            act=self.agent.act_initial(n),
            replay=rb.init(self.replay_config, self.agent.example_record()),
            key=k_loop,
            env_steps=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((n,), jnp.float32),
            episode_length=jnp.zeros((n,), jnp.int32),
        )

    def empty_replay(self) -> rb.ReplayState:
        """An empty replay for every seed (``[seeds]`` leading axis if ``seeds > 1``)."""
        replay = rb.init(self.replay_config, self.agent.example_record())
        if self.seeds == 1:
            return replay
        return jax.tree.map(lambda x: jnp.repeat(x[None], self.seeds, 0), replay)

    def _interact(self, state: LoopState, key: jax.Array) -> LoopState:
        """Act on the current observation, store the replay record, step the environments."""
        action, act, record = self._act(state, key)
        next_env = self.env.step(state.env, jnp.clip(action, -1.0, 1.0))
        return state.replace(env=next_env, act=act, replay=rb.add(state.replay, record))

    def _act(self, state: LoopState, key: jax.Array) -> tuple[jax.Array, Any, dict]:
        """``(action [N, A], act state, replay record)`` of the agent on the current
        observation."""
        agent, env_state = self.agent, state.env
        first, last, terminal = env_state.first, env_state.done, terminated(env_state)
        action, act = agent.act(state.train.params, state.act, env_state.obs, first, key)
        record = agent.record(act, env_state.obs, action, env_state.reward, first, last, terminal)
        return action, act, record

    def _env_step(self, state: LoopState, key: jax.Array):
        env_state = state.env
        first, last = env_state.first, env_state.done
        ret = jnp.where(first, 0.0, state.episode_return + env_state.reward)
        length = jnp.where(first, 0, state.episode_length + 1)
        stats = dict(
            episodes=last.sum(),
            return_sum=jnp.where(last, ret, 0.0).sum(),
            length_sum=jnp.where(last, length, 0).sum(),
        )
        state = self._interact(state, key).replace(
            env_steps=state.env_steps + 1, episode_return=ret, episode_length=length
        )
        return state, stats

    def _diagnose_one(self, state: LoopState, key: jax.Array) -> dict:
        """Prediction errors and world-model gradient variance on a fresh replay batch
        (``delayjax.dreamer.diagnostics``); call once the replay is ready."""
        k_sample, k_diag = jax.random.split(key)
        batch, _ = rb.sample(
            state.replay, k_sample, self.agent.config.batch_size, self.replay_config
        )
        cfg = self.config
        c = self.agent.config
        steps = min(cfg.diag_steps, c.batch_length)
        # The most micro-batches up to diag_micro that split the batch evenly.
        micro = max((m for m in range(2, cfg.diag_micro + 1) if c.batch_size % m == 0), default=2)
        return diagnostics(self.agent, state.train, batch, k_diag, steps, micro)

    def diagnose(self, state: LoopState, key: jax.Array) -> dict:
        """:meth:`_diagnose_one` for every seed (one key; leaves ``[seeds]`` if ``seeds > 1``)."""
        return self._diagnose(state, self._seed_keys(key))

    def _seed_keys(self, key: jax.Array) -> jax.Array:
        return jax.random.split(key, self.seeds) if self.seeds > 1 else key

    def evaluate(self, state: LoopState, env: Any, key: jax.Array, max_steps: int) -> jax.Array:
        """Returns of one evaluation episode per environment of ``env`` (a batched env of the
        training env's kind, e.g. with another ``num_envs``) with the policy's mean action.

        ``[num_envs]`` (``[seeds, num_envs]``); steps stop counting once an episode is done.
        """
        fun = self._evaluate.get((env, max_steps))
        if fun is None:
            one = lambda s, k: self._evaluate_one(s, env, k, max_steps)  # noqa: E731
            fun = jax.jit(jax.vmap(one) if self.seeds > 1 else one)
            self._evaluate[(env, max_steps)] = fun
        return fun(state, self._seed_keys(key))

    def _policy(self, state: LoopState):
        """``act(env_state, act_state, key) -> (clipped mean action, act_state)`` of the
        trained agent in ``state``, as evaluation runs it."""
        agent, params = self.agent, state.train.params
        delay = agent.delay_input(state.train)
        kwargs = {} if delay is None else dict(delay=delay)

        def act(env_state, carry, key):
            action, carry = agent.act(
                params, carry, env_state.obs, env_state.first, key, explore=False, **kwargs
            )
            return jnp.clip(action, -1.0, 1.0), carry

        return act

    def _evaluate_one(self, state: LoopState, env: Any, key: jax.Array, max_steps: int):
        policy, n = self._policy(state), env.num_envs
        k_env, k_run = jax.random.split(key)

        def step(carry, k):
            env_state, act, ret, done = carry
            action, act = policy(env_state, act, k)
            ret = ret + jnp.where(done | env_state.first, 0.0, env_state.reward)
            done = done | env_state.done
            env_state = env.step(env_state, action)
            return (env_state, act, ret, done), None

        init = (env.reset(k_env), self.agent.act_initial(n), jnp.zeros(n), jnp.zeros(n, bool))
        (_, _, ret, _), _ = jax.lax.scan(step, init, jax.random.split(k_run, max_steps))
        return ret

    def rollout(self, state: LoopState, env: Any, key: jax.Array, steps: int) -> dict:
        """One evaluation run of ``steps`` agent steps of ``env`` (as :meth:`evaluate`) for the
        first seed, recorded for videos: ``obs`` ``[T, N, ...]`` what the agent received (the
        held observation on a delayed env),
        ``action`` ``[T, N, A]`` the issued (clipped) actions, ``reward`` / ``done`` ``[T, N]``,
        and, on a delayed env, ``executed`` ``[T, N, A]`` the action applied during each step and
        ``true_obs`` ``[T, N, ...]`` the undelayed observation at its start."""
        if self.seeds > 1:
            state = jax.tree.map(lambda x: x[0], state)
        fun = jax.jit(lambda s, k: self._rollout_one(s, env, k, steps))
        return fun(state, key)

    def _rollout_one(self, state: LoopState, env: Any, key: jax.Array, steps: int) -> dict:
        policy = self._policy(state)
        k_env, k_run = jax.random.split(key)

        def step(carry, k):
            env_state, act = carry
            action, act = policy(env_state, act, k)
            nxt = env.step(env_state, action)
            seen = getattr(env_state.obs, "latest", env_state.obs)  # DelayedEnv: held obs
            out = dict(obs=seen, action=action, reward=nxt.reward, done=nxt.done)
            info = getattr(nxt, "info", None)
            if info is not None:
                out.update(executed=info.executed_action, true_obs=env_state.info.true_obs)
            return (nxt, act), out

        init = (env.reset(k_env), self.agent.act_initial(env.num_envs))
        _, out = jax.lax.scan(step, init, jax.random.split(k_run, steps))
        return out

    def _ready(self, state: LoopState) -> jax.Array:
        """Bool ``[]``: the replay holds a window and ``train_start`` steps per env."""
        filled = state.replay.filled
        return rb.can_sample(state.replay, self.replay_config) & (filled >= self.config.train_start)

    def _train_step(self, state: LoopState, key: jax.Array):
        """Sample, train, write the posteriors back (unconditionally)."""
        agent, cfg = self.agent, self.replay_config
        k_sample, k_train = jax.random.split(key)
        batch, (env, start) = rb.sample(state.replay, k_sample, agent.config.batch_size, cfg)
        new_train, post, metrics = agent.train(state.train, batch, k_train)
        replay = rb.update(state.replay, (env, start + 1), agent.write_back(post))
        return state.replace(train=new_train, replay=replay), metrics

    def _update(self, state: LoopState, key: jax.Array):
        """``_train_step`` once the replay is ready, else a no-op with zero metrics."""
        ready = self._ready(state)

        def skip(s: LoopState):
            return s, _zeros(jax.eval_shape(self._train_step, s, key)[1])

        state, metrics = jax.lax.cond(ready, lambda s: self._train_step(s, key), skip, state)
        return state, dict(metrics, updates_done=ready.astype(jnp.float32))

    def _env_block_one(self, state: LoopState):
        """A block's env steps; returns ``(state, summed stats, the block's update keys)``."""
        key, k_env, k_upd = jax.random.split(state.key, 3)
        state = state.replace(key=key)
        state, stats = jax.lax.scan(self._env_step, state, jax.random.split(k_env, self.env_steps))
        return state, jax.tree.map(jnp.sum, stats), jax.random.split(k_upd, self.updates)

    def _block(self, state: LoopState, _):
        state, stats, keys = self._env_block_one(state)
        state, metrics = jax.lax.scan(self._update, state, keys)
        return state, (stats, metrics)

    def _chunk_one(self, state: LoopState) -> tuple[LoopState, dict]:
        state, (stats, metrics) = jax.lax.scan(
            self._block, state, None, length=self.config.blocks_per_chunk
        )
        return state, _reduce(stats, metrics)

    def _chunk_host(self, state: LoopState) -> tuple[LoopState, dict]:
        axis = 1 if self.seeds > 1 else 0  # stack behind the seed axis
        stats, metrics = [], []
        zeros, ready = None, False
        for _ in range(self.config.blocks_per_chunk):
            state, block_stats, keys = self._env_block(state)
            stats.append(block_stats)
            # The replay only fills up, so once ready it stays ready; seeds step in lockstep.
            ready = ready or bool(np.all(jax.device_get(self._is_ready(state))))
            for u in range(self.updates):
                key = keys[:, u] if axis else keys[u]
                if ready:
                    state, m = self._train_now(state, key)
                    m = dict(m, updates_done=jnp.ones_like(m["loss"]))
                else:
                    if zeros is None:
                        shapes = jax.eval_shape(self._train_now, state, key)[1]
                        zeros = dict(_zeros(shapes), updates_done=jnp.zeros_like(shapes["loss"]))
                    m = zeros
                metrics.append(m)
        stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x, axis), *xs)  # noqa: E731
        return state, self._reduce(stack(stats), stack(metrics))


def _zeros(shapes):
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


def _reduce(stats: dict, metrics: dict) -> dict:
    """Chunk metrics from per-block ``stats`` and per-update ``metrics`` (leading axes)."""
    metrics = dict(metrics)
    done = metrics.pop("updates_done")
    count = done.sum()

    def mean(x: jax.Array) -> jax.Array:
        w = done.reshape(done.shape + (1,) * (x.ndim - done.ndim))
        return (x * w).sum(tuple(range(done.ndim))) / jnp.maximum(count, 1.0)

    return dict(jax.tree.map(mean, metrics), updates_done=count, **jax.tree.map(jnp.sum, stats))
