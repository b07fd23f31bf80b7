"""The collect-and-train loop: environment steps, replay and updates in one jitted scan.

A *chunk* (``Loop.chunk``) is a ``lax.scan`` over blocks; a block is ``env_steps`` steps of the
batched environment (each: act, store the record, step) followed by ``updates`` updates on
windows sampled from the replay (:mod:`.state` gives the train-ratio arithmetic). What a step
records and what an update does is the agent family's collect strategy (:mod:`.collect`).
Updates wait until the replay holds ``train_start`` steps per environment (and at least one
window). The host calls ``chunk`` repeatedly and only logs; ``seeds > 1`` trains independent
agents in one program by ``vmap`` over the whole loop state (parameters, environments, replay
and keys all differ); with a ``mesh`` (:mod:`.sharding`) that seed axis is spread over devices,
and one agent's environments, replay and update batch over a data axis.

Frames (what logs and budgets count) are policy steps times the action repeat.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from delayjax import replay as rb
from delayjax._checks import positive_int
from delayjax.training import evaluate as ev
from delayjax.training.collect import Collect, Windows
from delayjax.training.sharding import check_mesh, seed_sharding, state_sharding
from delayjax.training.state import LoopConfig, LoopState, block_shape


class Loop:
    """Builds ``init(key)`` and ``chunk(state) -> (state, metrics)`` for an agent, its collect
    strategy (``collect``; default ``agent.collect``) and a batched environment (its
    ``num_envs`` must match the config's).

    ``metrics`` are means over the chunk of the training metrics (NaN-free zeros before
    training starts, with ``updates_done = 0``), plus ``episodes`` (finished in the chunk),
    ``return_sum`` and ``length_sum`` over them. With ``seeds > 1``, ``init`` takes one key
    and every leaf of the state and metrics has a leading ``[seeds]`` axis. ``mesh``
    (:mod:`.sharding`) places the state on devices: a ``seeds`` axis
    (:func:`.sharding.seed_mesh`) splits the seeds, each device holding its seeds' parameters,
    optimiser, replay and environments; a ``data`` axis (:func:`.sharding.data_mesh`, with
    ``config.data_shards`` a multiple of its size) splits each agent's environments, replay and
    update batch, with the parameters replicated and the gradient summed across it. ``chunk``
    donates its input state.

    ``fused``: one jitted program per chunk (the default on accelerators). On XLA's CPU backend
    convolution gradients inside a loop run about 9x slower than outside one
    (docs/decisions/dreamer.md), so there (``fused=None`` on a CPU) the chunk's blocks are
    driven from the host: one jitted call for the env steps of a block and one per update, same
    keys, same result.
    """

    def __init__(
        self,
        agent: Any,
        env: Any,
        config: LoopConfig,
        seeds: int = 1,
        fused: bool | None = None,
        *,
        collect: Collect | None = None,
        mesh: Mesh | None = None,
    ) -> None:
        collect = agent.collect if collect is None else collect
        collect.check(agent, env)
        config = collect.configure(config, agent)
        self.windows, (self.env_steps, self.updates) = windows_and_block(agent, config, collect)
        if getattr(env, "num_envs", config.num_envs) != config.num_envs:
            raise ValueError(
                f"env has {env.num_envs} envs but LoopConfig.num_envs is {config.num_envs}"
            )
        if env.action_size != agent.action_size:
            raise ValueError(
                f"env has {env.action_size} actions but the agent was built for {agent.action_size}"
            )
        positive_int(seeds, "seeds", numpy=False)
        self.agent, self.env, self.config, self.seeds = agent, env, config, seeds
        self.collect = collect
        if self.windows.batch_size % config.data_shards:
            raise ValueError(
                f"LoopConfig.data_shards={config.data_shards} must divide the update's batch of "
                f"{self.windows.batch_size} windows (each shard samples its part)"
            )
        self.replay_config = rb.ReplayConfig(
            config.capacity, config.num_envs, self.windows.length, shards=config.data_shards
        )
        need = self.replay_bytes() * seeds
        if config.max_replay_bytes is not None and need > config.max_replay_bytes:
            raise ValueError(
                f"the replay needs {need / 2**30:.3g} GiB for {seeds} seed(s) but "
                f"max_replay_bytes allows {config.max_replay_bytes / 2**30:.3g} GiB "
                f"({self.describe_replay()}); lower capacity, num_envs or seeds"
            )
        self.fused = jax.default_backend() != "cpu" if fused is None else bool(fused)
        self.mesh, self.sharding, metrics = mesh, None, None
        init = self._init_one
        if seeds > 1:
            init = lambda key: jax.vmap(self._init_one)(jax.random.split(key, seeds))  # noqa: E731
        if mesh is not None:
            check_mesh(mesh, seeds, config.num_envs, config.data_shards)
            shapes = jax.eval_shape(init, jax.random.key(0))
            self.sharding = state_sharding(mesh, shapes, seeds, config.num_envs)
            metrics = seed_sharding(mesh, seeds)
        # Outputs stay on the mesh as laid out; the inputs' placement does the rest.
        on_mesh = lambda *out: {} if mesh is None else dict(out_shardings=out)  # noqa: E731
        batched = self._batched
        self.init = jax.jit(init, **({} if mesh is None else dict(out_shardings=self.sharding)))
        self._diagnose = jax.jit(batched(self._diagnose_one))
        self._compiled: dict = {}  # evaluation and rollout programs by (kind, env, steps)
        if self.fused:
            out = on_mesh(self.sharding, metrics)
            self.chunk = jax.jit(batched(self._chunk_one), donate_argnums=0, **out)
        else:
            out = on_mesh(self.sharding, metrics, metrics)
            self._env_block = jax.jit(batched(self._env_block_one), donate_argnums=0, **out)
            # No lax.cond here: XLA:CPU runs a conditional's branch as slowly as a loop body.
            out = on_mesh(self.sharding, metrics)
            self._train_now = jax.jit(batched(self._train_step), donate_argnums=0, **out)
            self._is_ready = jax.jit(batched(self._ready))
            self._reduce = jax.jit(batched(_reduce))
            self.chunk = self._chunk_host

    def _batched(self, fun):
        return jax.vmap(fun) if self.seeds > 1 else fun

    def place(self, state: LoopState) -> LoopState:
        """``state`` on this loop's devices: its seed axis on the mesh (without one, on the
        default device), e.g. after a restore or a state built on the host."""
        return jax.device_put(state, self.sharding)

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
        with jax.named_scope("interact"):  # names the trace's ops (benchmarks/profile_loop.py)
            state = self.collect.interact(self.agent, self.env, state, key)
        state = state.replace(
            env_steps=state.env_steps + 1, episode_return=ret, episode_length=length
        )
        return state, stats

    def _diagnose_one(self, state: LoopState, key: jax.Array) -> dict:
        cfg, w = self.config, self.windows
        steps = min(cfg.diag_steps, w.trained)
        # The most micro-batches up to diag_micro that split the batch evenly.
        micro = max((m for m in range(2, cfg.diag_micro + 1) if w.batch_size % m == 0), default=2)
        return self.collect.diagnose(self.agent, state, self.replay_config, key, steps, micro)

    def diagnose(self, state: LoopState, key: jax.Array) -> dict:
        """The strategy's diagnostics on a fresh replay batch for every seed (one key; leaves
        ``[seeds]`` if ``seeds > 1``); call once the replay is ready."""
        return self._diagnose(state, self._seed_keys(key))

    def _seed_keys(self, key: jax.Array) -> jax.Array:
        return jax.random.split(key, self.seeds) if self.seeds > 1 else key

    def _program(self, kind: str, env: Any, steps: int):
        """The jitted evaluation (``kind="evaluate"``, every seed) or rollout (first seed) of
        ``env`` over ``steps`` agent steps, compiled once."""
        fun = self._compiled.get((kind, env, steps))
        if fun is None:
            if kind == "evaluate":
                one = lambda s, k: ev.episode_returns(self.agent, s, env, k, steps)  # noqa: E731
                fun = jax.jit(self._batched(one))
            else:
                fun = jax.jit(lambda s, k: ev.rollout(self.agent, s, env, k, steps))
            self._compiled[(kind, env, steps)] = fun
        return fun

    def evaluate(self, state: LoopState, env: Any, key: jax.Array, max_steps: int) -> jax.Array:
        """Returns of one evaluation episode per environment of ``env`` (a batched env of the
        training env's kind, e.g. with another ``num_envs``) with the policy's mean action
        (:func:`evaluate.episode_returns`): ``[num_envs]`` (``[seeds, num_envs]``)."""
        return self._program("evaluate", env, max_steps)(state, self._seed_keys(key))

    def rollout(self, state: LoopState, env: Any, key: jax.Array, steps: int) -> dict:
        """One evaluation run of ``steps`` agent steps of ``env`` for the first seed, recorded
        for videos (:func:`evaluate.rollout`)."""
        if self.seeds > 1:
            state = jax.tree.map(lambda x: x[0], state)
        return self._program("rollout", env, steps)(state, key)

    def _ready(self, state: LoopState) -> jax.Array:
        """Bool ``[]``: the replay holds a window and ``train_start`` steps per env."""
        filled = state.replay.filled
        return rb.can_sample(state.replay, self.replay_config) & (filled >= self.config.train_start)

    def _train_step(self, state: LoopState, key: jax.Array):
        """One update of the strategy (unconditionally)."""
        with jax.named_scope("update"):
            return self.collect.update(self.agent, state, self.replay_config, key)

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


def windows_and_block(
    agent: Any, config: LoopConfig, collect: Collect | None = None
) -> tuple[Windows, tuple[int, int]]:
    """What an update of ``agent`` samples and the block ``(env_steps, updates)`` of the loop
    under ``config`` (after the strategy's :meth:`~Collect.configure`), without building it:
    for sizing a replay to a run's length before the loop exists."""
    collect = agent.collect if collect is None else collect
    config = collect.configure(config, agent)
    windows = collect.shape(agent)
    return windows, block_shape(config, windows.batch_size, windows.trained)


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


__all__ = ["Loop", "windows_and_block"]
