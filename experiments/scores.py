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


def score_line(task: str, agent: np.ndarray, random: np.ndarray, frames: int) -> str:
    """The closing line: the agent's evaluation return (``[seeds, episodes]`` or
    ``[episodes]``) beside the random policy's (``[episodes]``), and the share of the way from
    random to :data:`TASK_MAX` it has come."""
    agent, random = np.asarray(agent, np.float64), np.asarray(random, np.float64)
    a, r = float(agent.mean()), float(random.mean())
    spread = agent.reshape(-1, agent.shape[-1]).mean(-1)  # one mean per seed
    over = f" ± {spread.std(ddof=1):.1f} over {spread.size} seeds" if spread.size > 1 else ""
    share = (a - r) / max(TASK_MAX - r, 1e-9)
    # Above random by more than two standard errors of the difference of the two means.
    margin = 2.0 * float(np.hypot(_sem(agent.reshape(-1)), _sem(random.reshape(-1))))
    verdict = "learning" if a > r + margin + 1.0 else "not yet above random"
    return (
        f"score after {frames:,} frames: evaluation return {a:.1f}{over} against {r:.1f} for a "
        f"random policy on {task} (max {TASK_MAX:.0f}): {share:+.0%} of the way from random to "
        f"perfect; {verdict}."
    )


def _sem(x: np.ndarray) -> float:
    """Standard error of the mean of episode returns ``[n]`` (0 for one episode)."""
    return float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0
