"""The model-free agents (``delayjax.baselines``): their losses against float64 numpy built from
the networks' own outputs, DCAC's partial trajectory resampling against the policy's density,
the loop's replay records against the environment, and SAC learning a cheap task."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.baselines import DCAC, MemorylessSAC, SACConfig
from delayjax.baselines import dcac as dcac_math
from delayjax.delays.wrapper import DelayConfig, DelayedEnv
from delayjax.envs.linear import LinearEnv
from delayjax.training import Loop, LoopConfig, delayed_envs

OBS, A = (5,), 2
TINY = dict(batch_size=6, hidden=(16, 16))


def _window_batch(rng: np.random.Generator, agent, L: int, B: int) -> dict:
    """A random replay batch of ``B`` windows of ``L`` records (no zeros)."""
    batch = dict(
        obs=rng.normal(size=(B, L, *OBS)).astype(np.float32),
        action=rng.uniform(-0.9, 0.9, size=(B, L, A)).astype(np.float32),
        reward=rng.normal(size=(B, L)).astype(np.float32),
        first=rng.random((B, L)) < 0.1,
        last=rng.random((B, L)) < 0.15,
        terminal=np.zeros((B, L), bool),
    )
    batch["last"][:2, 0] = (True, False)  # masked and unmasked windows both occur
    batch["terminal"] = batch["last"] & (rng.random((B, L)) < 0.5)
    if isinstance(agent, DCAC):
        n = agent.buffer_size
        batch.update(
            action_buffer=rng.uniform(-0.9, 0.9, size=(B, L, n, A)).astype(np.float32),
            age=rng.integers(0, agent.dmax_obs + 1, size=(B, L)).astype(np.int32),
            executed_age=rng.integers(0, agent.dmax_action + 1, size=(B, L)).astype(np.int32),
        )
    return {k: jnp.asarray(v) for k, v in batch.items()}


def _noisy(params, rng):
    return jax.tree.map(lambda p: p + 0.1 * rng.normal(size=p.shape).astype(np.float32), params)


def _tanh_gaussian_log_prob(mean, log_std, action):
    u = np.arctanh(np.clip(action, -1 + 1e-12, 1 - 1e-12))
    std = np.exp(log_std)
    log_n = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.sum(log_n - np.log1p(-(action**2)), axis=-1)


# -- memoryless ------------------------------------------------------------------------------


def test_memoryless_critic_loss_against_numpy():
    rng = np.random.default_rng(0)
    agent = MemorylessSAC(SACConfig(**TINY, gamma=0.9, reward_scale=2.0), OBS, A)
    state = agent.init(jax.random.key(1))
    target = dict(state.target, critic=_noisy(state.target["critic"], rng))
    batch = _window_batch(rng, agent, 2, 6)
    alpha, key = 0.3, jax.random.key(2)
    loss, _ = agent.critic_loss(state.params, target, alpha, batch, key)

    # The same sample of a_1 ~ pi(.|x_1), then the soft target by hand.
    a1, lp1 = agent.policy(state.params, batch["obs"][:, 1], key)
    nq = np.asarray(agent.critic.apply({"params": target["critic"]}, batch["obs"][:, 1], a1))
    q = np.asarray(
        agent.critic.apply(
            {"params": state.params["critic"]}, batch["obs"][:, 0], batch["action"][:, 0]
        )
    )
    r1, term1 = np.asarray(batch["reward"][:, 1], np.float64), np.asarray(batch["terminal"][:, 1])
    y = 2.0 * r1 + 0.9 * (1 - term1) * (nq.min(-1) - alpha * np.asarray(lp1, np.float64))
    mask = ~np.asarray(batch["last"][:, 0])
    want = (0.5 * ((q - y[:, None]) ** 2).sum(-1) * mask).sum() / mask.sum()
    assert mask.sum() > 0 and not mask.all()
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)


def test_memoryless_update_changes_every_part_and_keeps_the_targets_close():
    rng = np.random.default_rng(3)
    agent = MemorylessSAC(SACConfig(**TINY, tau=0.01), OBS, A)
    state = agent.init(jax.random.key(0))
    batch = _window_batch(rng, agent, 2, 6)
    new, metrics = jax.jit(agent.train)(state, batch, jax.random.key(4))
    for part in ("actor", "critic"):
        moved = jax.tree.map(
            lambda a, b: float(jnp.abs(a - b).max()), new.params[part], state.params[part]
        )
        assert max(jax.tree.leaves(moved)) > 0
    # Polyak with tau = 0.01: the target moves 1% of the way to the updated critic.
    want = jax.tree.map(
        lambda t, p: 0.99 * t + 0.01 * p, state.target["critic"], new.params["critic"]
    )
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), new.target["critic"], want
    )
    assert float(new.log_alpha) != float(state.log_alpha)
    assert int(new.updates) == 1
    assert all(np.isfinite(float(v)) for v in metrics.values())


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="window"):
        SACConfig(window=1)
    with pytest.raises(ValueError, match="gamma"):
        SACConfig(gamma=1.5)
    with pytest.raises(ValueError, match="windows of 2"):
        MemorylessSAC(SACConfig(window=3), OBS, A)
    with pytest.raises(ValueError, match="needs delays"):
        DCAC(SACConfig(), OBS, A, 0, 0)


# -- dcac ------------------------------------------------------------------------------------


def _dcac(**kw) -> DCAC:
    return DCAC(SACConfig(**TINY, window=4, **kw), OBS, A, dmax_obs=2, dmax_action=1)


def test_dcac_resampling_draws_each_action_from_the_policy_at_the_resampled_step():
    rng = np.random.default_rng(5)
    agent = _dcac()
    params = agent.init(jax.random.key(0)).params
    batch = _window_batch(rng, agent, 4, 6)
    window = {k: batch[k][0] for k in ("action_buffer", "age", "executed_age")}
    buffers, log_prob = agent.resample(params, batch["obs"][0], window, jax.random.key(7))
    buffers, log_prob = np.asarray(buffers, np.float64), np.asarray(log_prob, np.float64)
    n = agent.buffer_size
    actions = buffers[-1, n - 3 :]  # a^pi_0 .. a^pi_2 sit in the last buffer's newest slots
    for j in range(3):
        # rows 0..j-1 of the window's resampled actions fill buffer j's newest j slots
        np.testing.assert_array_equal(buffers[j, n - j :], actions[:j])
        np.testing.assert_array_equal(
            buffers[j, : n - j], np.asarray(window["action_buffer"][j])[: n - j]
        )
        rest = dict(
            action_buffer=jnp.asarray(buffers[j], jnp.float32),
            age=window["age"][j],
            executed_age=window["executed_age"][j],
        )
        x = agent.inputs(batch["obs"][0, j], rest)
        mean, log_std = (
            np.asarray(v, np.float64) for v in agent.actor.apply({"params": params["actor"]}, x)
        )
        want = _tanh_gaussian_log_prob(mean, log_std, actions[j])
        np.testing.assert_allclose(log_prob[j], want, rtol=2e-3, atol=2e-3)
    assert log_prob[3] == 0.0


def test_dcac_critic_loss_against_numpy_from_the_resampled_windows():
    rng = np.random.default_rng(8)
    agent = _dcac(gamma=0.8, reward_scale=3.0)
    state = agent.init(jax.random.key(1))
    target = dict(state.target, critic=_noisy(state.target["critic"], rng))
    batch = _window_batch(rng, agent, 4, 6)
    alpha, key = 0.2, jax.random.key(9)
    loss, metrics = agent.critic_loss(state.params, target, alpha, batch, key)

    rest, log_prob = agent._resampled(state.params, batch["obs"], batch, key)
    boot = np.asarray(
        agent.critic.apply({"params": target["critic"]}, agent.inputs(batch["obs"], rest))
    )
    boot = boot.min(-1).astype(np.float64)
    x0 = agent.inputs(
        batch["obs"][:, 0], {k: batch[k][:, 0] for k in ("action_buffer", "age", "executed_age")}
    )
    v = np.asarray(agent.critic.apply({"params": state.params["critic"]}, x0), np.float64)
    lp, r = np.asarray(log_prob, np.float64), np.asarray(batch["reward"], np.float64)
    term = np.asarray(batch["terminal"], np.float64)
    total, count = 0.0, 0
    for b in range(6):
        ns = int(
            dcac_math.n_star(
                batch["age"][b], batch["executed_age"][b], batch["first"][b], batch["last"][b]
            )
        )
        if ns < 0:
            continue
        y = sum(0.8**j * (3.0 * r[b, j + 1] - alpha * lp[b, j]) for j in range(ns + 1))
        y += 0.8 ** (ns + 1) * (1 - term[b, ns + 1]) * boot[b, ns + 1]
        total += 0.5 * ((v[b] - y) ** 2).sum()
        count += 1
    assert count > 0
    np.testing.assert_allclose(float(loss), total / count, rtol=1e-4)
    assert 0 <= float(metrics["n_star"]) <= 2


def test_dcac_actor_gradient_flows_through_the_resampled_buffers():
    """With the entropy term off, the objective is gamma^{n*+1} V(x^pi_{n*+1}): it depends on the
    actor only through the actions in the resampled buffer, so a nonzero gradient proves the
    backpropagation through the buffer."""
    rng = np.random.default_rng(10)
    agent = _dcac()
    state = agent.init(jax.random.key(2))
    batch = _window_batch(rng, agent, 4, 6)
    batch = dict(batch, first=jnp.zeros_like(batch["first"]), last=jnp.zeros_like(batch["last"]))
    batch["age"] = jnp.full_like(batch["age"], 2)  # every window has n* >= 1
    grads = jax.grad(
        lambda p: agent.actor_loss(dict(state.params, actor=p), 0.0, batch, jax.random.key(3))[0]
    )(state.params["actor"])
    assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grads)) > 1e-6


# -- the loop --------------------------------------------------------------------------------


def _linear_envs(num_envs: int, obs_pmf, act_pmf, length: int = 12):
    env = DelayedEnv(LinearEnv(action_size=1, episode_length=length), DelayConfig(obs_pmf, act_pmf))
    return delayed_envs(env, num_envs)


def test_the_replay_holds_the_agents_view_in_dreamer_order():
    """Record k holds x_k and the action issued after it, so x_{k+1}'s buffer ends with a_k,
    and the reward that arrived with x_k."""
    envs = _linear_envs(3, [0.5, 0.5], [0.3, 0.7])
    agent = DCAC(SACConfig(batch_size=4, window=3, hidden=(8,)), (3,), 1, 1, 1)
    config = LoopConfig(
        num_envs=3, train_ratio=4, capacity=40, blocks_per_chunk=30, train_start=1000
    )
    loop = Loop(agent, envs, config, fused=True)
    state, _ = loop.chunk(loop.init(jax.random.key(0)))
    data = jax.device_get(state.replay.data)
    steps = int(state.replay.write)
    assert steps >= 20
    same_episode = ~data["first"][:, 1:steps] & ~data["last"][:, : steps - 1]
    buffers_end = data["action_buffer"][:, 1:steps, -1]
    issued = np.clip(data["action"][:, : steps - 1], -1, 1)
    np.testing.assert_allclose(buffers_end[same_episode], issued[same_episode], atol=1e-6)
    assert same_episode.sum() > 20
    # a held observation's age is in range and the firsts carry no reward
    assert data["age"][:, :steps].max() <= 1
    assert np.all(data["reward"][:, :steps][data["first"][:, :steps]] == 0)


def test_the_loop_refuses_a_mismatched_environment():
    envs = _linear_envs(2, [0.5, 0.5], [1.0])
    agent = DCAC(SACConfig(**TINY, window=3), (3,), 1, 2, 1)
    with pytest.raises(ValueError, match="dmax_obs=2"):
        Loop(agent, envs, LoopConfig(num_envs=2, train_ratio=6))
    with pytest.raises(TypeError, match="delayed_envs"):
        Loop(agent, LinearEnv(), LoopConfig(num_envs=2, train_ratio=6))


def test_memoryless_sac_learns_the_linear_task():
    """Reward x[0] - 0.1 mean(x^2) with x' = 0.9 x + u: pushing u -> +1 earns about 5 a step
    once x settles, a random policy about 0. Undelayed (all delays 0)."""
    envs = _linear_envs(8, [1.0], [1.0], length=20)
    agent = MemorylessSAC(SACConfig(batch_size=64, hidden=(64, 64), lr=1e-3, gamma=0.9), (3,), 1)
    config = LoopConfig(
        num_envs=8, train_ratio=64, capacity=2000, blocks_per_chunk=100, train_start=8
    )
    loop = Loop(agent, envs, config, fused=True)
    state = loop.init(jax.random.key(0))
    eval_envs = _linear_envs(16, [1.0], [1.0], length=20)
    before = float(loop.evaluate(state, eval_envs, jax.random.key(1), 25).mean())
    for _ in range(12):
        state, _ = loop.chunk(state)
    after = float(loop.evaluate(state, eval_envs, jax.random.key(1), 25).mean())
    assert after > before + 30 and after > 40, (before, after)


# -- pixels ----------------------------------------------------------------------------------


def test_a_dcac_update_from_pixels_trains_the_encoder_through_the_critic_only():
    rng = np.random.default_rng(11)
    agent = DCAC(
        SACConfig(batch_size=2, window=3, hidden=(8,), features=4, depth=4), (64, 64, 3), A, 1, 1
    )
    state = agent.init(jax.random.key(0))
    batch = _window_batch(rng, agent, 3, 2)
    batch["obs"] = jnp.asarray(rng.integers(0, 256, size=(2, 3, 64, 64, 3)), jnp.uint8)
    no = jnp.zeros((2, 3), bool)
    batch.update(first=no, last=no, age=jnp.ones((2, 3), jnp.int32))  # both windows have n* >= 0
    new, metrics = jax.jit(agent.train)(state, batch, jax.random.key(1))
    moved = jax.tree.map(
        lambda a, b: float(jnp.abs(a - b).max()), new.params["encoder"], state.params["encoder"]
    )
    assert max(jax.tree.leaves(moved)) > 0
    # the actor's loss does not reach the encoder: its gradient w.r.t. it is exactly zero
    grads = jax.grad(lambda p: agent.actor_loss(p, 0.1, batch, jax.random.key(2))[0])(state.params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["encoder"]))
    assert np.isfinite(float(metrics["loss"]))


# -- dtrpo -----------------------------------------------------------------------------------


def _gae_reference(reward, last, terminal, value, boot, gamma, lam):
    """A_t = sum_l (gamma lam)^l delta_{t+l} within x_t's episode, delta from the definition:
    delta_s = r_{s+1} + gamma (1 - terminal_{s+1}) V(x_{s+1}) - V(x_s), stopping after the step
    whose next state ends the episode; invalid (x_t last) steps get 0."""
    T = len(reward)
    r = np.append(reward[1:], boot["reward"])
    nl = np.append(last[1:], boot["last"])
    nt = np.append(terminal[1:], boot["terminal"])
    v_next = np.append(value[1:], boot["value"])
    adv = np.zeros(T)
    for t in range(T):
        if last[t]:
            continue
        total, scale = 0.0, 1.0
        for s in range(t, T):
            delta = r[s] + gamma * (1 - nt[s]) * v_next[s] - value[s]
            total += scale * delta
            if nl[s]:
                break
            scale *= gamma * lam
        adv[t] = total
    return adv, adv + value


def test_dtrpo_advantages_against_the_definition():
    from delayjax.baselines import DTRPO, TRPOConfig

    rng = np.random.default_rng(12)
    agent = DTRPO(TRPOConfig(rollout=9, gamma=0.9, lam=0.8), OBS, A, 1, 1)
    last = np.array([0, 0, 1, 0, 0, 0, 1, 0, 0], bool)  # a terminal, then a time limit
    terminal = np.array([0, 0, 1, 0, 0, 0, 0, 0, 0], bool)
    reward = rng.normal(size=9)
    reward[[0, 3, 7]] = 0.0  # the first observations of episodes carry no reward
    value = rng.normal(size=9)
    boot = dict(value=rng.normal(), reward=rng.normal(), last=False, terminal=False)
    rollout = dict(
        reward=jnp.asarray(reward, jnp.float32),
        last=jnp.asarray(last),
        terminal=jnp.asarray(terminal),
    )
    adv, target, valid = agent.advantages(
        rollout, jnp.asarray(value, jnp.float32), {k: jnp.asarray(v) for k, v in boot.items()}
    )
    want_adv, want_target = _gae_reference(reward, last, terminal, value, boot, 0.9, 0.8)
    np.testing.assert_array_equal(np.asarray(valid), ~last)
    np.testing.assert_allclose(np.asarray(adv), want_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(target)[~last], want_target[~last], rtol=1e-5, atol=1e-5)


def test_dtrpo_learns_the_linear_task_within_its_trust_region():
    from delayjax.baselines import DTRPO, TRPOConfig

    envs = _linear_envs(8, [0.5, 0.5], [0.5, 0.5], length=20)
    config = TRPOConfig(
        rollout=32, hidden=(32, 32), belief_width=16, flow_blocks=2, value_steps=10, belief_steps=5
    )
    agent = DTRPO(config, (3,), 1, 1, 1)
    loop = Loop(agent, envs, LoopConfig(num_envs=8, train_ratio=1, blocks_per_chunk=5), fused=True)
    state = loop.init(jax.random.key(0))
    eval_envs = _linear_envs(16, [0.5, 0.5], [0.5, 0.5], length=20)
    before = float(loop.evaluate(state, eval_envs, jax.random.key(1), 25).mean())
    kls, belief = [], []
    for _ in range(6):
        state, m = loop.chunk(state)
        kls.append(float(m["trpo_kl"]))
        belief.append(float(m["belief_loss"]))
    after = float(loop.evaluate(state, eval_envs, jax.random.key(1), 25).mean())
    assert max(kls) <= config.max_kl * 1.0001 and min(kls) > 0
    assert belief[-1] < belief[0]
    assert after > before + 20, (before, after)


def test_a_model_free_loop_state_round_trips_through_a_checkpoint(tmp_path):
    from delayjax.checkpoint import Checkpoints

    envs = _linear_envs(2, [0.5, 0.5], [0.5, 0.5])
    agent = DCAC(SACConfig(batch_size=4, window=3, hidden=(8,)), (3,), 1, 1, 1)
    config = LoopConfig(num_envs=2, train_ratio=4, capacity=30, blocks_per_chunk=12)
    loop = Loop(agent, envs, config, seeds=2, fused=True)
    state, _ = loop.chunk(loop.init(jax.random.key(0)))
    assert int(state.train.updates[0]) > 0
    saved = jax.device_get(state)
    checkpoints = Checkpoints(tmp_path / "ckpt")
    checkpoints.save(1, state, {"run": 1})
    restored = jax.device_get(checkpoints.restore(jax.eval_shape(loop.init, jax.random.key(0))))
    leaves, tree = jax.tree.flatten(saved)
    again, tree_again = jax.tree.flatten(restored)
    assert tree == tree_again
    for a, b in zip(leaves, again, strict=True):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
