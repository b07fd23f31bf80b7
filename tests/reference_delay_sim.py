"""An independent, event-by-event reference of the delayed environment, in plain Python.

It keeps explicit message lists (issue time, payload, arrival time) instead of the wrapper's
fixed-size shift registers, a full per-call history instead of a release queue, and cumulative
reward differencing instead of summing carried rewards. It replays delay draws it is given, so a
run of ``DelayedEnv`` can be checked step by step. The wrapped system is a numpy float64 copy of
``LinearEnv`` with ``init_scale = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LinearSystem:
    """numpy twin of ``delayjax.envs.LinearEnv`` started at ``x = 0``."""

    action_size: int
    episode_length: int
    decay: float
    terminal_bound: float | None

    def reset(self) -> dict:
        x = np.zeros(self.action_size)
        return dict(
            x=x, obs=self._obs(x, np.zeros_like(x), 0), reward=0.0, done=False, truncated=False, t=0
        )

    def _obs(self, x, u, t):
        return np.concatenate([x, u, [float(t)]])

    def step(self, s: dict, u: np.ndarray) -> dict:
        x = self.decay * s["x"] + u
        t = s["t"] + 1
        terminal = self.terminal_bound is not None and abs(x[0]) > self.terminal_bound
        time_up = t >= self.episode_length
        return dict(
            x=x,
            obs=self._obs(x, u, t),
            reward=float(x[0] - 0.1 * np.mean(x**2)),
            done=bool(terminal or time_up),
            truncated=bool(time_up and not terminal),
            t=t,
        )


@dataclass
class Message:
    sent_at: int  # in-episode step at which the message was created
    arrives_at: int
    payload: dict


@dataclass
class Episode:
    env: dict
    actions_sent: list[Message] = field(default_factory=list)
    obs_sent: list[Message] = field(default_factory=list)
    executing: Message | None = None
    holding: Message | None = None
    issued: list[np.ndarray] = field(default_factory=list)
    t0: int = 0  # global time of the episode's step 0
    final_step: int | None = None  # L, once the environment has ended
    k: int = 0


class ReferenceDelaySim:
    """Replays ``DelayedEnv`` semantics; call ``step(action, action_delay, obs_delay)``."""

    def __init__(self, system: LinearSystem, dmax_obs: int, dmax_action: int):
        self.system = system
        self.dmax_obs = dmax_obs
        self.dmax_action = dmax_action
        self.n_buffer = dmax_obs + dmax_action
        self.history: list[dict | None] = []
        self.done = False
        self._new_episode()

    def _new_episode(self) -> None:
        env = self.system.reset()
        default = np.zeros(self.system.action_size)
        ep = Episode(env=env)
        # The default action counts as issued at step -1 and already received.
        ep.executing = Message(sent_at=-1, arrives_at=-1, payload=dict(action=default))
        first = Message(
            sent_at=0,
            arrives_at=0,
            payload=dict(
                obs=env["obs"], cum_reward=0.0, last=env["done"], terminal=False, report=0
            ),
        )
        ep.obs_sent.append(first)
        ep.holding = first
        self.ep = ep

    def buffer(self) -> np.ndarray:
        """The last N issued actions, oldest first, zero-padded before the episode."""
        pad = [np.zeros(self.system.action_size)] * self.n_buffer
        recent = (pad + self.ep.issued)[len(pad + self.ep.issued) - self.n_buffer :]
        return np.array(recent).reshape(self.n_buffer, self.system.action_size)

    def observation(self) -> dict:
        ep = self.ep
        return dict(
            latest=ep.holding.payload["obs"],
            age=ep.k - ep.holding.sent_at,
            action_buffer=self.buffer(),
            executed_age=ep.holding.payload["report"],
        )

    def step(self, action: np.ndarray, action_delay: int, obs_delay: int) -> dict:
        ep = self.ep
        k = ep.k
        obs_before = self.observation()
        buffer_before = self.buffer()
        # The agent sends a_k.
        ep.actions_sent.append(Message(k, k + action_delay, dict(action=np.asarray(action))))
        ep.issued.append(np.asarray(action, dtype=np.float64))
        # The executor takes every message that has arrived and keeps the newest-issued one.
        for msg in ep.actions_sent:
            if msg.arrives_at <= k and msg.sent_at > ep.executing.sent_at:
                ep.executing = msg
        executed = ep.executing.payload["action"]
        executed_age = k - ep.executing.sent_at
        env_before = ep.env
        env_running = not env_before["done"]
        # Record k (DreamerV3 convention), valid while the env still has an observation o_k.
        valid = ep.final_step is None or k <= ep.final_step
        record = dict(
            valid=valid,
            obs=env_before["obs"],
            reward=0.0 if k == 0 else env_before["reward"],
            first=k == 0,
            last=env_before["done"],
            terminal=env_before["done"] and not env_before["truncated"],
            action=np.asarray(action),
            executed_age=executed_age,
            obs_age=obs_before["age"],
            action_buffer=buffer_before,
            step=k,
        )
        # When the agent has every message this record is made of (global time): o_k here,
        # o_{k+1} (carrying the executor's report e_k) below.
        sent_k = [m.arrives_at for m in ep.obs_sent if m.sent_at == k]
        record["_known_at"] = ep.t0 + (sent_k[0] if sent_k else k)
        self.history.append(record)
        if env_running:
            ep.env = self.system.step(env_before, executed)
            if ep.env["done"]:
                ep.final_step = k + 1
            cum = ep.obs_sent[-1].payload["cum_reward"] + ep.env["reward"]
            record["_known_at"] = max(record["_known_at"], ep.t0 + k + 1 + obs_delay)
            ep.obs_sent.append(
                Message(
                    k + 1,
                    k + 1 + obs_delay,
                    dict(
                        obs=ep.env["obs"],
                        cum_reward=cum,
                        last=ep.env["done"],
                        terminal=ep.env["done"] and not ep.env["truncated"],
                        report=executed_age,
                    ),
                )
            )
        # The agent takes the newest-sent observation that has arrived by step k + 1.
        before = ep.holding
        for msg in ep.obs_sent:
            if msg.arrives_at <= k + 1 and msg.sent_at > ep.holding.sent_at:
                ep.holding = msg
        reward = ep.holding.payload["cum_reward"] - before.payload["cum_reward"]
        ep.k = k + 1
        n = len(self.history) - 1
        released = self.history[n - self.dmax_obs] if n - self.dmax_obs >= 0 else None
        if released is not None and released["valid"]:
            assert released["_known_at"] <= n + 1, "a record is released before it could arrive"
        truth = dict(
            executed_action=executed,
            executed_age=executed_age,
            env_stepped=env_running,
            true_obs=ep.env["obs"],
        )
        if self.done:  # this call starts the next episode; its action is ignored
            self._new_episode()
            self.ep.t0 = n + 1
            out = dict(obs=self.observation(), reward=0.0, done=False, terminal=False, first=True)
            truth["true_obs"] = self.ep.env["obs"]
        else:
            out = dict(
                obs=self.observation(),
                reward=reward,
                done=ep.holding.payload["last"],
                terminal=ep.holding.payload["terminal"],
                first=False,
            )
        self.done = out["done"]
        out.update(record=released, info=truth)
        return out
