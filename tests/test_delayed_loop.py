"""``DelayedLoop``'s construction checks: agents that model the executed action's age chain are
refused on environments with one action delay per episode (construction only, nothing runs)."""

from __future__ import annotations

import pytest

from delayjax.delays import DelayConfig, DelayedEnv, uniform
from delayjax.dreamer import LoopConfig, preset
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.dreamer.delayed_loop import DelayedLoop, delayed_envs, uses_age_chain
from delayjax.envs import LinearEnv

CFG = preset("debug", batch_length=6, imag_length=3)
LOOP = LoopConfig(num_envs=2, train_ratio=24)


def _env(mode: str) -> DelayedEnv:
    delay = DelayConfig(uniform(1), uniform(2), obs_mode=mode, action_mode=mode)
    return DelayedEnv(LinearEnv(action_size=2), delay)


def _agent(method: str, train_actions: str | None = None) -> DelayedDreamer:
    return DelayedDreamer(
        CFG, (5,), 2, method=method, dmax_obs=1, dmax_action=2, K=2, train_actions=train_actions
    )


CHAIN = [("latent", None), ("expected", None), ("dreamer", "mode"), ("extended", "executed"),
         ("expected", "issued"), ("dreamer", "expected")]  # fmt: skip
NO_CHAIN = [("dreamer", None), ("extended", None), ("dreamer", "issued")]


@pytest.mark.parametrize(("method", "train_actions"), CHAIN)
def test_per_episode_delays_refuse_agents_that_model_the_age_chain(method, train_actions):
    agent = _agent(method, train_actions)
    assert uses_age_chain(agent)
    with pytest.raises(ValueError, match="per_episode") as err:
        DelayedLoop(agent, delayed_envs(_env("per_episode"), 2), LOOP)
    for text in (f"method {method!r}", "action_mode='per_message'", "'dreamer' or 'extended'"):
        assert text in str(err.value)
    DelayedLoop(agent, delayed_envs(_env("per_message"), 2), LOOP)  # the same agent is fine there


@pytest.mark.parametrize(("method", "train_actions"), NO_CHAIN)
def test_per_episode_delays_keep_agents_that_assume_the_issued_action(method, train_actions):
    agent = _agent(method, train_actions)
    assert not uses_age_chain(agent)
    DelayedLoop(agent, delayed_envs(_env("per_episode"), 2), LOOP)
