"""What a person reads while ``experiments.train`` runs: the return on every summary line (the
latest finished episodes', carried over, or a marked estimate before any has ended), the legend,
the time left and the plan's evaluation sentence."""

from __future__ import annotations

import argparse
import io
import json
import re

import numpy as np
import pytest

from experiments import build, flags, job, quickstart, rows, rundir, schema
from experiments.progress import format_duration, time_left


def test_latest_returns_carry_each_seeds_last_finished_episodes():
    rng = np.random.default_rng(11)
    seeds = 3
    carried = np.full(seeds, np.nan)
    want = [None] * seeds
    for _ in range(6):
        interval = rows.Interval()
        episodes = rng.integers(0, 3, seeds).astype(float) * (rng.random(seeds) < 0.5)
        returns = rng.uniform(0, 1000, seeds)
        m = dict(loss=np.ones(seeds), updates_done=np.ones(seeds), episodes=episodes,
                 return_sum=returns * episodes, length_sum=500 * episodes)  # fmt: skip
        interval.add(m, frames=10, seconds=1.0)
        carried = rows.latest_returns(carried, interval)
        for s in range(seeds):
            if episodes[s] > 0:
                want[s] = returns[s]  # the mean of this interval's episodes of seed s
        for s in range(seeds):
            assert (want[s] is None) == bool(np.isnan(carried[s]))
            if want[s] is not None:
                assert carried[s] == pytest.approx(want[s])


def test_running_returns_scale_the_episodes_in_progress():
    rng = np.random.default_rng(12)
    ret = rng.uniform(0, 50, (2, 5))
    length = rng.integers(0, 40, (2, 5))
    length[0, 1] = 0  # an episode that has just started counts as one step
    want = [np.mean([ret[s, n] / max(length[s, n], 1) * 500 for n in range(5)]) for s in range(2)]
    np.testing.assert_allclose(rows.running_returns(ret, length, 500), want)
    np.testing.assert_allclose(rows.running_returns(ret[1], length[1], 500), want[1:])  # [N]


def _row(latest, running, train_return=None):
    interval = rows.Interval()
    episodes = np.zeros(2) if train_return is None else np.ones(2)
    rsum = np.zeros(2) if train_return is None else np.asarray(train_return)
    interval.add(dict(loss=np.ones(2), updates_done=np.ones(2), episodes=episodes,
                      return_sum=rsum, length_sum=episodes * 500), 64, 1.0)  # fmt: skip
    row = rows.report_row(interval, 64, 8, 3.0, 2, {}, None, latest, running)
    schema.validate(json.loads(json.dumps(row)), 2)
    return row


def test_summary_line_shows_the_latest_return_or_a_marked_estimate():
    rng = np.random.default_rng(13)
    running = rng.uniform(0, 100, 2)
    before = _row(np.array([np.nan, np.nan]), running)
    assert before["latest_return"] is None and before["train_return"] is None
    line = rows.summary_line(before, 8)
    assert re.search(r"return\s+~(\S+)", line).group(1) == f"{running.mean():.1f}"
    half = _row(np.array([rng.uniform(0, 100), np.nan]), running)  # one seed has none yet
    assert half["latest_return"] is None and f"~{running.mean():.1f}" in rows.summary_line(half, 8)
    carried = rng.uniform(100, 900, 2)
    later = _row(carried, running)  # no episode ended in this interval: carried over
    assert later["train_return"] is None and later["latest_return"] == pytest.approx(carried)
    assert re.search(r"return\s+(\S+)", rows.summary_line(later, 8)).group(1) == (
        f"{carried.mean():.1f}"
    )
    old = dict(later, train_return=[1.0, 2.0])
    del old["latest_return"], old["running_return"]  # a row written before the fields
    assert re.search(r"return\s+(\S+)", rows.summary_line(old, 8)).group(1) == "1.5"
    assert "left 2:05" in rows.summary_line(later, 8, 125.4)


def test_time_left_leaves_the_first_chunk_out_once_others_are_measured():
    rng = np.random.default_rng(14)
    costs = rng.uniform(1, 100, 7).tolist()
    assert time_left(costs, 9) == pytest.approx(9 * np.mean(costs[1:]))
    assert time_left(costs[:1], 9) == pytest.approx(9 * costs[0])  # one chunk so far: it
    assert np.isnan(time_left([], 9))


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class _CompileClock:
    """Stands in for ``runtime.CompileClock``: the fake loop adds its compile seconds."""

    current = None

    def __init__(self):
        self.total = 0.0
        _CompileClock.current = self

    def install(self):
        return self

    def remove(self):
        pass


class _TimedLoop:
    """Six chunks of known wall and compile seconds; a report (two chunks) takes 20 s of
    diagnostics; the two envs' episodes end in the third chunk."""

    SECONDS = (500.0, 60.0, 90.0, 70.0, 80.0, 100.0)
    COMPILE = (400.0, 0.0, 0.0, 30.0, 0.0, 0.0)
    DIAGNOSE = 20.0

    class _State:
        def __init__(self, n, ret, length):
            self.train = argparse.Namespace(updates=np.asarray(8 * n))
            self.episode_return, self.episode_length = ret, length

    def __init__(self, clock, rng):
        self.clock, self.calls = clock, 0
        self.config = argparse.Namespace(diag_steps=8)
        self.running = [(rng.uniform(1, 60, 2), rng.integers(20, 400, 2)) for _ in range(6)]
        self.finished = rng.uniform(100, 900, 2)  # the two episodes that end in chunk 2

    def init(self, key):
        return self._State(0, np.zeros(2), np.zeros(2, int))

    def chunk(self, state):
        i = self.calls
        self.calls += 1
        self.clock.now += self.SECONDS[i]
        _CompileClock.current.total += self.COMPILE[i]
        ended = 2.0 if i == 2 else 0.0
        m = dict(loss=np.ones(1), dyn_loss=np.ones(1), rec_loss=np.ones(1),
                 updates_done=np.full(1, 8.0), episodes=np.full(1, ended),
                 return_sum=np.full(1, self.finished.sum() if ended else 0.0),
                 length_sum=np.full(1, 1000.0 * ended))  # fmt: skip
        return self._State(self.calls, *self.running[i]), m

    def diagnose(self, state, key):
        self.clock.now += self.DIAGNOSE
        return dict(grad_var=np.ones(1), pred_kl_1=np.ones(1), pred_kl_d=np.ones(1))


def test_every_summary_line_shows_a_return_and_the_time_left(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(job, "CompileClock", _CompileClock)
    monkeypatch.setattr(job, "full_config", lambda *a: {"flags": {}})
    monkeypatch.setattr(rundir.RunDir, "save", lambda self, *a: None)
    clock, rng = _Clock(), np.random.default_rng(15)
    loop = _TimedLoop(clock, rng)
    argv = ["--preset", "debug", "--logdir", str(tmp_path), "--eval-every", "0"]
    args = flags.parse_args([*argv, "--progress", "on"])
    plan = build.Plan(chunks=6, chunks_per_report=2, blocks_per_chunk=1, frames_per_chunk=56)
    info = build.RunParts("debug", None, plan, None, 0, 500)
    assert job.run(loop, args, info, [], clock=clock) == 0
    captured = capsys.readouterr()
    out = captured.out.splitlines()
    lines = [x for x in out if x.startswith("frames ")]
    legend = [i for i, x in enumerate(out) if x.startswith("legend: ")]
    assert len(lines) == 3 and len(legend) == 1 and out[legend[0] + 1] == lines[0]
    assert "~" in out[legend[0]] and "500 agent steps" in out[legend[0]]
    shown = [re.search(r"return\s+(\S+)", x).group(1) for x in lines]
    ret, length = loop.running[1]  # the state after the first report's last chunk
    estimate = np.mean(ret / length * 500)
    finished = f"{loop.finished.mean():.1f}"
    assert shown == [f"~{estimate:.1f}", finished, finished]  # the last one carried over
    # Seconds per chunk with its report's diagnostics, less compilation: 100 (the first, left
    # out), 80, 90, 60, 80, 120; after chunk 1: 4 chunks x 80 s; after chunk 3: 2 x 230 / 3.
    left = [re.search(r"left (\S+)", x).group(1) for x in lines]
    assert left == [format_duration(320.0), format_duration(460.0 / 3), "0:00"]
    assert left[:2] == ["5:20", "2:33"]
    logged = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    for row in logged:
        schema.validate(row, 1)
    assert [r["latest_return"] is None for r in logged] == [True, False, False]
    assert [r["train_return"] is None for r in logged] == [True, False, True]
    assert logged[2]["latest_return"] == pytest.approx([loop.finished.mean()])
    last_ret, last_len = loop.running[5]
    assert logged[2]["running_return"] == pytest.approx([np.mean(last_ret / last_len * 500)])
    bar = {x.split(" frames")[0].split("] ")[-1]: x for x in captured.err.split("\r\x1b[K")}
    first = np.mean(loop.running[0][0] / loop.running[0][1] * 500)
    assert f"return ~{first:.1f}" in bar["56/336"] and f"return {finished}" in bar["336/336"]


def _plan_for(argv):
    args = flags.parse_args(argv)
    # the plan of the run: the block size needs the library (one env step a block here)
    return args, build.make_plan(args, 1)


def test_the_plan_says_how_often_evaluation_runs():
    args, plan = _plan_for(list(quickstart.FLAGS))
    assert (plan.reports, plan.chunks_per_report * plan.frames_per_chunk) == (32, 512)
    assert job.evaluation_text(args, plan) == (
        "evaluation: 16 episodes per seed (mean action) every 10 reports (5,120 frames) and "
        "after the last, 4 in all; a random policy's return is measured first."
    )
    rng = np.random.default_rng(16)
    for _ in range(20):
        every, reports = int(rng.integers(1, 12)), int(rng.integers(1, 40))
        plan = build.Plan(reports, 1, 1, 16)
        args = flags.parse_args(["--preset", "debug", "--eval-every", str(every)])
        # the reports that HostLoop._report evaluates after: report % every == 0 or the last
        count = sum(1 for r in range(1, reports + 1) if r % every == 0 or r == reports)
        text = job.evaluation_text(args, plan)
        assert f", {count} in all;" in text, (every, reports, text)
        if 1 < every < reports:
            assert f"every {every} reports ({every * 16:,} frames) and after the last" in text
    off = flags.parse_args(["--preset", "debug", "--eval-every", "0"])
    assert job.evaluation_text(off, plan).startswith("evaluation: none (--eval-every 0)")
    quiet = flags.parse_args(["--preset", "debug", "--no-random-baseline"])
    assert "no random-policy baseline (--no-random-baseline)" in job.evaluation_text(quiet, plan)


def test_the_bar_shows_a_text_return_as_it_is():
    from experiments.progress import Progress

    bar = Progress(100, stream=io.StringIO(), enabled=True)
    assert "return ~45.3" in bar.update(10, 1, {"return": "~45.3", "loss": 2.0})
