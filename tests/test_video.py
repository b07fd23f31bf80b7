"""Evaluation videos: ``Loop.rollout`` against ``Loop.evaluate`` and the delay law, the GIF
frames pixel by pixel, and the CLI's errors."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from delayjax.delays import DelayConfig, DelayedEnv, uniform
from delayjax.dreamer import Dreamer, preset
from delayjax.envs import LinearEnv, VectorEnv
from delayjax.methods import delayed_dreamer
from delayjax.training import Loop, LoopConfig, delayed_envs
from experiments import flags, plot, video

ENV = LinearEnv(action_size=2, episode_length=10)
OBS = (2 * ENV.action_size + 1,)  # [x, u, t]


def _loop_config():
    return LoopConfig(num_envs=2, train_ratio=16, capacity=64, blocks_per_chunk=4)


def test_rollout_rewards_add_up_to_the_evaluation_returns():
    agent = Dreamer(preset("debug", batch_size=2, batch_length=8), OBS, 2)
    loop = Loop(agent, VectorEnv(ENV, 2), _loop_config())
    state, _ = loop.chunk(loop.init(jax.random.key(0)))
    env, key = VectorEnv(ENV, 3), jax.random.key(5)
    rec = jax.device_get(loop.rollout(state, env, key, 14))
    returns = np.asarray(loop.evaluate(state, env, key, 14))
    before = np.concatenate([np.zeros((1, 3), bool), np.cumsum(rec["done"], 0)[:-1] > 0])
    np.testing.assert_allclose((rec["reward"] * ~before).sum(0), returns, rtol=1e-6)
    assert rec["obs"].shape == (14, 3, *OBS) and "executed" not in rec
    assert np.abs(rec["action"]).max() <= 1.0 and np.abs(rec["action"]).max() > 0


def test_delayed_rollout_executes_pending_issued_actions():
    dmax = 3
    config = DelayConfig(obs_delay=uniform(2), action_delay=uniform(dmax))
    agent = delayed_dreamer(
        preset("debug", batch_size=2, batch_length=8), OBS, 2,
        method="expected", dmax_obs=2, dmax_action=dmax, K=2,
    )  # fmt: skip
    loop = Loop(agent, delayed_envs(DelayedEnv(ENV, config), 2), _loop_config())
    state, _ = loop.chunk(loop.init(jax.random.key(1)))
    rec = jax.device_get(
        loop.rollout(state, delayed_envs(DelayedEnv(ENV, config), 2), jax.random.key(2), 9)
    )
    issued, executed = rec["action"], rec["executed"]
    for t in range(9):
        for n in range(2):
            # the executed action is one of the last dmax + 1 issued (zeros before the first)
            past = [issued[t - d, n] if t >= d else np.zeros(2) for d in range(dmax + 1)]
            assert min(np.abs(executed[t, n] - p).max() for p in past) < 1e-6, (t, n)
    assert not np.allclose(executed, issued)  # delays happened
    assert rec["true_obs"].shape == rec["obs"].shape


def test_frames_draw_both_panels_and_both_action_bars(tmp_path):
    rng = np.random.default_rng(3)
    T, H, W = 4, 20, 40
    seen, true = (rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8) for _ in range(2))
    issued = np.array([[1.0], [-1.0], [0.5], [0.0]])
    executed = np.array([[-1.0], [1.0], [0.0], [0.5]])
    images = video.frames(seen, issued, true, executed)
    s = video.SCALE
    width = 2 * W * s
    assert images[0].size == (width, H * s + 2 * video.BAR_HEIGHT)
    for t, img in enumerate(images):
        px = np.asarray(img)
        # the enlarged pixel at the bottom-right corner of each panel (text is drawn on top rows)
        np.testing.assert_array_equal(px[H * s - 1, W * s - 1], true[t, H - 1, W - 1])
        np.testing.assert_array_equal(px[H * s - 1, 2 * W * s - 1], seen[t, H - 1, W - 1])
        for value, row, colour in (
            (issued[t, 0], 0, (80, 140, 255)),
            (executed[t, 0], 1, (255, 150, 60)),
        ):
            y = H * s + row * video.BAR_HEIGHT + video.BAR_HEIGHT // 2
            right, left = px[y, width - 4], px[y, 60]  # past the label's text
            assert tuple(right) == (colour if value > 0.9 else (20, 20, 20)), (t, row)
            assert tuple(left) == (colour if value < -0.9 else (20, 20, 20)), (t, row)
    path = video.write_gif(images, tmp_path / "v.gif")
    with Image.open(path) as gif:
        assert gif.n_frames == T and gif.size == images[0].size
    one = video.frames(seen, issued)  # undelayed: one panel, one bar
    assert one[0].size == (W * s, H * s + 2 * video.BAR_HEIGHT)


def test_video_of_a_proprio_run_or_a_bad_flag_is_a_clear_error(tmp_path, capsys):
    saved = vars(flags.parse_args(["--task", "cartpole_balance", "--obs", "proprio"]))
    (tmp_path / "config.json").write_text(json.dumps({"flags": saved}))
    row = dict(schema=1, frames=8, updates=0, elapsed_s=1.0, fps=1.0, ups=0.0,
               train_return=None, episodes=[0.0], updates_done=[0.0], dyn_loss=[1.0])  # fmt: skip
    (tmp_path / "metrics.jsonl").write_text(json.dumps(row) + "\n")
    out = tmp_path / "out"
    assert plot.main([str(tmp_path), "--out", str(out), "--keys", "dyn_loss", "--video"]) == 2
    assert "a video needs pixels" in capsys.readouterr().err
    assert plot.main([str(tmp_path), "--video-steps", "0", "--video"]) == 2
    assert "--video-steps must be >= 1" in capsys.readouterr().err


def test_rollout_is_jittable_for_vmapped_seeds():
    agent = Dreamer(preset("debug", batch_size=2, batch_length=8), OBS, 2)
    loop = Loop(agent, VectorEnv(ENV, 2), _loop_config(), seeds=2)
    state = loop.init(jax.random.key(0))
    rec = loop.rollout(state, VectorEnv(ENV, 1), jax.random.key(1), 3)
    assert rec["action"].shape == (3, 1, 2) and jnp.isfinite(rec["action"]).all()
