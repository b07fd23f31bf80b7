"""What a run's evaluation return means: a random policy's return on the same task, and the
closing score line of ``experiments.train``.

Every DeepMind Control task pays a reward in ``[0, 1]`` per control step over 1,000 control
steps, so an episode's return lies in ``[0, 1000]`` whatever the action repeat; ``score_line``
places the agent between a uniformly random policy (measured in the same run, on the same
evaluation environment) and that maximum.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

#: The return of a perfect episode of any DMC task (1,000 control steps, reward <= 1 each).
TASK_MAX = 1000.0


def random_returns(env: Any, key: jax.Array, max_steps: int) -> jax.Array:
    """Returns ``[num_envs]`` of one episode per environment of the batched ``env`` with actions
    drawn uniformly from ``[-1, 1]^A`` every step, counted as ``Loop.evaluate`` counts them: the
    reward of every step after the first up to and including the one that ends the episode,
    over at most ``max_steps`` agent steps."""
    n, size = env.num_envs, env.action_size

    def step(carry, k):
        state, ret, done = carry
        action = jax.random.uniform(k, (n, size), minval=-1.0, maxval=1.0)
        ret = ret + jnp.where(done | state.first, 0.0, state.reward)
        done = done | state.done
        return (env.step(state, action), ret, done), None

    k_env, k_run = jax.random.split(key)
    init = (env.reset(k_env), jnp.zeros(n), jnp.zeros(n, bool))
    (_, ret, _), _ = jax.lax.scan(step, init, jax.random.split(k_run, max_steps))
    return ret


#: The smallest gain over a random policy that counts as learning: 5% of a task's range.
LEARNING_GAIN = 0.05 * TASK_MAX


def learning_margin(agent: np.ndarray, random: np.ndarray) -> float:
    """How far the agent's mean must lie above the random policy's to count as learning: three
    standard errors of the difference of the two means (one-sided p < 0.002 for a policy no
    better than random) and at least :data:`LEARNING_GAIN`, so that a real but negligible gain
    does not count. ``agent``: ``[seeds, episodes]`` or ``[episodes]``, ``random``:
    ``[episodes]``.

    The question is whether *these* policies beat random, so the agent's standard error is its
    evaluation noise: each seed's episode variance over its episodes, the seeds' means averaged
    (``sqrt(sum_s var_s / n) / S``). How much another run's seeds would differ is the quick
    start's budget's concern (``benchmarks/results/quickstart.md``), not this line's."""
    return max(3.0 * _se_difference(agent, random), LEARNING_GAIN)


def verdict(agent: np.ndarray, random: np.ndarray) -> str:
    """``"learning"`` above :func:`learning_margin`; ``"above random, by less than the learning
    margin"`` above two standard errors of the difference; else ``"not yet above random"``."""
    agent, random = np.asarray(agent, np.float64), np.asarray(random, np.float64)
    gain = float(agent.mean() - random.mean())
    se, margin = _se_difference(agent, random), learning_margin(agent, random)
    if gain > margin:
        return "learning"
    if gain > 2.0 * se:
        return f"above random, by less than the learning margin ({margin:.0f})"
    return "not yet above random"


def score_line(task: str, agent: np.ndarray, random: np.ndarray, frames: int) -> str:
    """The closing line: the agent's evaluation return (``[seeds, episodes]`` or
    ``[episodes]``) beside the random policy's (``[episodes]``), the share of the way from
    random to :data:`TASK_MAX` it has come, and :func:`verdict`."""
    agent, random = np.asarray(agent, np.float64), np.asarray(random, np.float64)
    a, r = float(agent.mean()), float(random.mean())
    spread = _seed_means(agent)
    over = ""
    if spread.size > 1:
        low, high = spread.min(), spread.max()
        over = f" ± {spread.std(ddof=1):.1f} over {spread.size} seeds ({low:.1f} to {high:.1f})"
    share = (a - r) / max(TASK_MAX - r, 1e-9)
    return (
        f"score after {frames:,} frames: evaluation return {a:.1f}{over} against {r:.1f} for a "
        f"random policy on {task} (max {TASK_MAX:.0f}): {share:+.0%} of the way from random to "
        f"perfect; {verdict(agent, random)}."
    )


def _seed_means(agent: np.ndarray) -> np.ndarray:
    """One mean per seed (``[seeds]``; ``[1]`` for ``[episodes]``)."""
    return agent.reshape(-1, agent.shape[-1]).mean(-1)


def _se_difference(agent: np.ndarray, random: np.ndarray) -> float:
    """Standard error of ``agent.mean() - random.mean()`` (the two measured independently)."""
    agent, random = np.asarray(agent, np.float64), np.asarray(random, np.float64)
    per_seed = agent.reshape(-1, agent.shape[-1])  # [S, n]
    n = per_seed.shape[1]
    var = per_seed.var(-1, ddof=1) if n > 1 else np.zeros(per_seed.shape[0])
    se_agent = float(np.sqrt(var.sum() / n) / per_seed.shape[0])
    return float(np.hypot(se_agent, _sem(random.reshape(-1))))


def _sem(x: np.ndarray) -> float:
    """Standard error of the mean of ``[n]`` values (0 for one value)."""
    return float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0
