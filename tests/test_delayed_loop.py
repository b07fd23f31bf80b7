"""The delayed stream's construction checks (``Loop`` with ``DelayedStream``): agents that
model the executed action's age chain are refused on environments with one action delay per
episode (construction only, nothing runs)."""

from __future__ import annotations

import pytest

from delayjax.delays import DelayConfig, DelayedEnv, uniform
from delayjax.dreamer import preset
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.envs import LinearEnv
from delayjax.methods import delayed_dreamer
from delayjax.training import Loop, LoopConfig, delayed_envs

CFG = preset("debug", batch_length=6, imag_length=3)
LOOP = LoopConfig(num_envs=2, train_ratio=24)


def _env(mode: str) -> DelayedEnv:
    delay = DelayConfig(uniform(1), uniform(2), obs_mode=mode, action_mode=mode)
    return DelayedEnv(LinearEnv(action_size=2), delay)


def _agent(method: str, train_actions: str | None = None) -> DelayedDreamer:
    return delayed_dreamer(
        CFG, (5,), 2, method=method, dmax_obs=1, dmax_action=2, K=2, train_actions=train_actions
    )


CHAIN = [("latent", None), ("expected", None), ("dreamer", "mode"), ("extended", "executed"),
         ("expected", "issued"), ("dreamer", "expected")]  # fmt: skip
NO_CHAIN = [("dreamer", None), ("extended", None), ("dreamer", "issued")]


@pytest.mark.parametrize(("method", "train_actions"), CHAIN)
def test_per_episode_delays_refuse_agents_that_model_the_age_chain(method, train_actions):
    agent = _agent(method, train_actions)
    assert agent.uses_age_chain
    with pytest.raises(ValueError, match="per_episode") as err:
        Loop(agent, delayed_envs(_env("per_episode"), 2), LOOP)
    named = f"training belief {agent.train_belief!r}, inference belief {agent.infer_belief!r}"
    for text in (named, "action_mode='per_message'", "'dreamer' or 'extended'"):
        assert text in str(err.value)
    Loop(agent, delayed_envs(_env("per_message"), 2), LOOP)  # the same agent is fine there


@pytest.mark.parametrize(("method", "train_actions"), NO_CHAIN)
def test_per_episode_delays_keep_agents_that_assume_the_issued_action(method, train_actions):
    agent = _agent(method, train_actions)
    assert not agent.uses_age_chain
    Loop(agent, delayed_envs(_env("per_episode"), 2), LOOP)
