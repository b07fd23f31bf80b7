"""The README's main command exists, validates its input and exits cleanly."""

from __future__ import annotations

import subprocess
import sys

import pytest

from experiments import train


def test_train_defaults_describe_the_recipe_run(capsys):
    assert train.main(["--task", "finger_spin", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "task finger_spin" in out and "observation delay 0..8" in out
    assert "environment: MJX finger_spin, fast physics, obs pixels (64, 64, 3), 2 actions" in out
    assert "500 agent steps per episode, 16 envs" in out
    assert "preset size12m, 10,491,078 parameters, bfloat16 compute, batch 16x64" in out
    assert "train ratio 512 (8 updates per 1 env steps)" in out
    # 1M frames: 31,250 env steps of 16 envs x 2 frames, in 101 chunks of 312 env steps
    assert "plan: 101 chunks of 9,984 frames and 2496 updates each" in out
    assert "obs: uint8[64,64,3]" in out and "deter: bfloat16[2048]" in out


def test_debug_preset_defaults_are_a_short_cpu_run(capsys):
    assert train.main(["--task", "walker_walk", "--preset", "debug", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "6 actions" in out and "4 envs" in out and "preset debug" in out
    assert "train ratio 32 (2 updates per 1 env steps)" in out
    # 4000 frames = 500 env steps of 4 envs x 2 frames; a line every ~500 frames (62 env steps)
    assert "plan: 9 chunks of 496 frames and 124 updates each" in out
    assert "float32 compute" in out


def test_unknown_methods_and_bad_K_are_clear_errors(capsys):
    with pytest.raises(SystemExit) as err:
        train.main(["--method", "sac", "--dry-run"])
    assert err.value.code == 2
    assert "invalid choice: 'sac'" in capsys.readouterr().err
    assert train.main(["--method", "expected", "--K", "0", "--dry-run"]) == 2
    assert "--K must be >= 1" in capsys.readouterr().err


def test_delayed_method_describes_its_agent_and_replay(capsys):
    argv = ["--task", "cartpole_balance", "--obs", "proprio", "--preset", "debug"]
    assert train.main([*argv, "--method", "expected", "--K", "2", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "method expected (K=2, exact model, estimated online delay pmf)" in out
    assert "action_buffer: float32[12,1]" in out and "valid: bool[]" in out
    assert train.main([*argv, "--method", "latent", "--true-pmf", "--dry-run"]) == 0
    assert "method latent (true delay pmf)" in capsys.readouterr().out
    assert train.main(["--seeds", "0", "--dry-run"]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err


def test_bad_action_repeat_is_a_clear_error(capsys):
    assert train.main(["--task", "walker_walk", "--action-repeat", "0"]) == 2
    assert "action_repeat must be in 1..1000, got 0" in capsys.readouterr().err


def test_bad_delay_spec_is_a_clear_error(capsys):
    assert train.main(["--action-delay", "uniform:-3"]) == 2
    assert "bad delay spec 'uniform:-3'" in capsys.readouterr().err


def test_unknown_task_lists_the_valid_ones(capsys):
    with pytest.raises(SystemExit) as err:
        train.main(["--task", "finger_spn"])
    assert err.value.code == 2
    assert "walker_run" in capsys.readouterr().err


def test_module_entry_point_runs():
    done = subprocess.run(
        [sys.executable, "-m", "experiments.train", "--task", "walker_walk", "--dry-run"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "task walker_walk" in done.stdout
