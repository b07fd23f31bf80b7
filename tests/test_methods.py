"""delayjax.methods: the registry builds each method's agent and training environment, and
refuses unknown names and options naming the valid ones."""

from __future__ import annotations

import pytest

from delayjax import methods
from delayjax.baselines import DCAC, DTRPO, MemorylessSAC
from delayjax.delays import DelayConfig, DelayedEnv, uniform
from delayjax.dreamer import DelayedDreamer, Dreamer
from delayjax.envs import LinearEnv, VectorEnv
from delayjax.training import Loop, LoopConfig

DELAY = DelayConfig(obs_delay=uniform(2), action_delay=uniform(1))
CLASSES = dict(
    oracle=Dreamer,
    memoryless=MemorylessSAC,
    dcac=DCAC,
    dtrpo=DTRPO,
    dreamer=DelayedDreamer,
    extended=DelayedDreamer,
    latent=DelayedDreamer,
    expected=DelayedDreamer,
)
DEBUG = methods.AgentOptions(obs="proprio", preset="debug")
#: The delay-aware methods as the paper describes them (Sec. 5.1): training belief, the belief
#: carrying the held posterior to the present (None: the posterior itself), action buffer seen.
PAPER_TABLE = dict(
    dreamer=("issued", None, False),
    extended=("issued", None, True),
    latent=("mode", "mode", False),
    expected=("expected", "expected", True),
)


def test_the_registry_lists_table_1_once_each():
    assert tuple(CLASSES) == methods.NAMES
    families = [methods.names(f) for f in methods.FAMILIES]
    assert sorted(sum(families, ())) == sorted(methods.NAMES)
    assert [m.name for m in methods.METHODS if not m.delayed] == ["oracle"]
    assert [m.name for m in methods.METHODS if m.models_chain] == ["latent", "expected"]


@pytest.mark.parametrize("name", list(CLASSES))
def test_each_method_builds_its_agent_and_a_loop_on_its_training_env(name):
    env = VectorEnv(LinearEnv(action_size=2), 2)
    agent = methods.make_agent(name, (5,), 2, DELAY, DEBUG)
    assert type(agent) is CLASSES[name] and agent.action_size == 2
    if isinstance(agent, DelayedDreamer):
        beliefs = (agent.train_belief, agent.infer_belief, agent.augmented)
        assert (beliefs, agent.dmax_obs, agent.dmax_action) == (PAPER_TABLE[name], 2, 1)
    if isinstance(agent, (DCAC, DTRPO)):
        assert (agent.dmax_obs, agent.dmax_action) == (2, 1)
    train_env = methods.training_env(name, env, DELAY)
    if name == "oracle":
        assert train_env is env
    else:
        assert isinstance(train_env.env, DelayedEnv) and not train_env.auto_reset
        assert train_env.env.config == DELAY and train_env.num_envs == 2
    ratio = 1.0 if name == "dtrpo" else 16.0
    Loop(agent, train_env, LoopConfig(num_envs=2, train_ratio=ratio, capacity=64))


def test_options_reach_the_agents():
    options = methods.AgentOptions(
        obs="proprio", preset="debug", K=2, model="paper", prior="open_loop", true_pmf=True,
        remat=True,
    )  # fmt: skip
    agent = methods.make_agent("expected", (5,), 2, DELAY, options)
    assert (agent.K, agent.model, agent.prior, agent.remat) == (2, "paper", "open_loop", True)
    assert not methods.make_agent("expected", (5,), 2, DELAY, DEBUG).remat
    assert agent.true_pmf == pytest.approx(tuple(DELAY.action_delay))
    assert methods.make_agent("dcac", (5,), 2, DELAY, DEBUG).config.window == DELAY.buffer_size + 1
    assert methods.make_agent("memoryless", (5,), 2, DELAY, DEBUG).config.window == 2
    full = methods.AgentOptions(obs="proprio")
    assert methods.make_agent("dcac", (5,), 2, DELAY, full).config.batch_size == 128
    assert methods.make_agent("memoryless", (5,), 2, DELAY, full).config.batch_size == 256
    sized = methods.AgentOptions(obs="proprio", sac_batch=7)
    assert methods.make_agent("memoryless", (5,), 2, DELAY, sized).config.batch_size == 7
    assert full.preset_name == "size1m" and methods.AgentOptions().preset_name == "size12m"


def test_unknown_names_and_options_are_clear_errors():
    with pytest.raises(ValueError, match="unknown method 'sac'; valid choices: oracle, memoryless"):
        methods.get("sac")
    with pytest.raises(ValueError, match="unknown family"):
        methods.names("planners")
    with pytest.raises(ValueError, match="unknown prior 'closed'; valid choices: closed_loop"):
        methods.AgentOptions(prior="closed")
    with pytest.raises(ValueError, match="unknown train_actions 'true'; valid choices: issued"):
        methods.AgentOptions(train_actions="true")
