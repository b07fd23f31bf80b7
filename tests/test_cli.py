"""The README's main command exists, validates its input and exits cleanly."""

from __future__ import annotations

import subprocess
import sys

import pytest

from experiments import train


def test_train_defaults_exit_cleanly_and_say_what_is_missing(capsys):
    assert train.main(["--task", "finger_spin"]) == 0
    out = capsys.readouterr().out
    assert "task finger_spin" in out and "observation delay 0..8" in out
    assert "environment: MJX finger_spin, fast physics, obs pixels (64, 64, 3), 2 actions" in out
    assert "500 agent steps per episode" in out and "Not built yet" in out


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
        [sys.executable, "-m", "experiments.train", "--task", "walker_walk"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "task walker_walk" in done.stdout
