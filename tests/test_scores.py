"""``experiments.scores``: the random policy's return against a float64 simulation of the
same episodes, and the closing score line."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from delayjax.envs import LinearEnv, VectorEnv
from experiments import scores


def _reference(env: LinearEnv, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Returns of the first episode per environment, in float64: ``x' = decay x + u``,
    ``r = x'[0] - 0.1 mean(x'^2)``, the episode ends after ``episode_length`` steps (or at the
    terminal bound), and the steps after it do not count. ``actions``: ``[T, N, A]``."""
    x, ret = x0.astype(np.float64), np.zeros(x0.shape[0])
    alive = np.ones(x0.shape[0], bool)
    for t, u in enumerate(actions):
        x = env.decay * x + u
        ret += np.where(alive, x[:, 0] - 0.1 * np.mean(x**2, axis=1), 0.0)
        ended = np.full(x.shape[0], t + 1 >= env.episode_length)
        if env.terminal_bound is not None:
            ended = ended | (np.abs(x[:, 0]) > env.terminal_bound)
        alive &= ~ended
    return ret


@pytest.mark.parametrize(
    ("episode", "bound", "steps"), [(7, None, 20), (30, None, 12), (40, 1.5, 40)]
)
def test_random_returns_sum_one_episode_of_uniform_actions(episode, bound, steps):
    rng = np.random.default_rng(episode)
    key = jax.random.key(int(rng.integers(1 << 30)))
    inner = LinearEnv(action_size=3, episode_length=episode, terminal_bound=bound)
    env = VectorEnv(inner, num_envs=5)
    got = np.asarray(jax.jit(lambda k: scores.random_returns(env, k, steps))(key), np.float64)
    # the same draws, by the function's key schedule: env reset, then one key per step
    k_env, k_run = jax.random.split(key)
    x0 = np.asarray(env.reset(k_env).inner.x, np.float64)
    actions = np.stack(
        [
            np.asarray(jax.random.uniform(k, (5, 3), minval=-1.0, maxval=1.0))
            for k in jax.random.split(k_run, steps)
        ]
    )
    assert np.all(np.abs(actions) <= 1.0) and actions.std() > 0.4  # uniform on [-1, 1]
    # the first step only shows the reset observation; an action acts from then on
    want = _reference(inner, x0, actions[:-1])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert np.all(got != 0.0)


def test_score_line_places_the_agent_between_random_and_perfect():
    random = np.array([350.0, 360.0, 340.0, 370.0])
    line = scores.score_line("cartpole_balance", np.array([[800.0, 820.0], [700.0, 720.0]]),
                             random, 20_000)  # fmt: skip
    want = "score after 20,000 frames: evaluation return 760.0 ± 70.7 over 2 seeds (710.0 to 810.0)"
    assert line.startswith(want)
    assert "against 355.0 for a random policy on cartpole_balance (max 1000)" in line
    assert "+63% of the way from random to perfect; learning." in line
    same = scores.score_line("walker_walk", random[None] + 1.0, random, 100)
    assert "not yet above random" in same and "over" not in same.split("against")[0]
    # 30 above random, but the agent's episodes spread widely: not distinguishable yet
    wide = scores.score_line("walker_walk", np.array([300.0, 470.0, 320.0, 450.0]), random, 9)
    assert "+5% of the way" in wide and "not yet above random" in wide
    # 30 above random and resolved, but below the 50 that counts as learning
    tight = scores.score_line("walker_walk", np.array([384.0, 386.0, 385.0, 385.0]), random, 9)
    assert tight.endswith("above random, by less than the learning margin (50).")


def _reference_margin(agent: np.ndarray, random: np.ndarray) -> float:
    """The learning margin in float64 from its definition: max(3 s.e. of the difference of the
    means, 50); the agent's mean is the average of its seeds' means, each with its own episode
    variance, so its variance is the sum of var_s / n over seeds divided by S^2."""
    seeds = agent.reshape(-1, agent.shape[-1])
    var_mean = sum(np.var(row, ddof=1) / row.size for row in seeds) / seeds.shape[0] ** 2
    se_a = np.sqrt(var_mean)
    se_r = np.std(random, ddof=1) / np.sqrt(random.size)
    return max(3.0 * np.sqrt(se_a**2 + se_r**2), 50.0)


@pytest.mark.parametrize("seed", range(6))
def test_verdict_is_learning_exactly_above_the_margin(seed):
    rng = np.random.default_rng(seed)
    seeds, episodes = int(rng.integers(1, 5)), int(rng.integers(4, 17))
    spread = 300.0 if seed % 2 else 30.0  # odd seeds: the 3 s.e. term exceeds the 50
    random = rng.normal(40.0, spread, episodes)
    agent = rng.normal(40.0, spread, (seeds, episodes)) + rng.normal(0.0, 40.0, (seeds, 1))
    agent = agent if seeds > 1 or rng.random() < 0.5 else agent[0]  # [episodes] too
    margin = _reference_margin(agent, random)
    assert (margin > 50.0) == (seed % 2 == 1)  # both branches of the max are exercised
    assert np.isclose(scores.learning_margin(agent, random), margin, rtol=1e-12)
    gap = agent.mean() - random.mean()
    for shift in (margin - gap - 0.01, margin - gap + 0.01):  # just below, just above
        got = scores.verdict(agent + shift, random)
        assert (got == "learning") == (shift > margin - gap), (got, shift)
