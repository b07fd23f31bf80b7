"""DreamerV3 learns a real task: the README's quick start, run as a test, ends clearly above a
uniformly random policy measured in the same run.

Why this task: the quick start trains the undelayed agent (``--method oracle``, the debug
model) on MJX cartpole_swingup from proprioception for 16,000 frames; a random policy scores
about 40 there, and the agent 124 (README; 165 before a rounding change in the GRU). The issue
asked for cartpole_balance, but a random policy scores 357 ± 36 there (the pole starts upright)
and the debug agent needs far more
than a test's budget to leave it: 448 ± 81 over 3 seeds after 30,000 frames and 7 minutes on
this 2-core machine (``benchmarks/results/learning-cpu.md`` has the long curves of both tasks).

Why the cache: the run is the README's command exactly, at XLA's default optimisation level
and with the per-user compilation cache (not the suite's), so after ``.ci/run``'s quick start it
loads its programs instead of compiling them (about 2 minutes instead of 3.6 on two cores).
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import shlex
import subprocess
import sys

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def quick_start() -> list[str]:
    """The flags of the README's main job (``python -m experiments.train FLAGS``)."""
    text = README.read_text()
    block = text[text.index("## Quick start") :].split("```bash\n", 1)[1]
    main_job = block.splitlines()[0].split(" && ", 1)[1]
    argv = shlex.split(main_job)
    assert argv[:3] == ["python", "-m", "experiments.train"], main_job
    return argv[3:]


def _user_environment() -> dict[str, str]:
    """The environment a user's shell would give the quick start: without the suite's own
    compilation cache and its optimisation level 0 (tests/conftest.py)."""
    env = dict(os.environ)
    for name in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        env.pop(name, None)
    flags = re.sub(r"--xla_backend_optimization_level=\d+", "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = flags.strip()
    if not env["XLA_FLAGS"]:
        del env["XLA_FLAGS"]
    return env


def _ci_quick_start(flags: list[str]) -> tuple[pathlib.Path, str] | None:
    """The run directory and output of the quick start that ``.ci/run`` ran just before the
    suite (``DELAYJAX_QUICKSTART_RUN``, ``DELAYJAX_QUICKSTART_STDOUT``), if it names them; its
    saved flags must be those of the README's command."""
    run, out = (os.environ.get(f"DELAYJAX_QUICKSTART_{k}") for k in ("RUN", "STDOUT"))
    if not run or not out:
        return None
    run = pathlib.Path(run)
    saved = json.loads((run / "config.json").read_text())["flags"]
    for flag, value in zip(flags[::2], flags[1::2], strict=True):
        key = flag.removeprefix("--").replace("-", "_")
        assert saved[key] == type(saved[key])(value), (key, saved[key], value)
    return run, pathlib.Path(out).read_text()


def test_the_quick_start_ends_clearly_above_a_random_policy(tmp_path):
    """Runs the README's main job, or, in ``.ci/run``, reads the one it has just run (the same
    command; two cores need about two minutes for a second run even from the cache)."""
    flags = quick_start()
    assert "--eval-episodes" in flags and "--seeds" not in flags  # one seed, many episodes
    ci = _ci_quick_start(flags)
    if ci is None:
        done = subprocess.run(
            [sys.executable, "-m", "experiments.train", *flags, "--logdir", str(tmp_path),
             "--progress", "off"],
            capture_output=True, text=True, timeout=900, check=False, env=_user_environment(),
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]
        run, stdout = tmp_path, done.stdout
    else:
        run, stdout = ci
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    agent = np.asarray(rows[-1]["eval_return"], np.float64)  # [1 seed] mean over episodes
    random = np.asarray(json.loads((run / "random_policy.json").read_text())["returns"])
    episodes = int(flags[flags.index("--eval-episodes") + 1])
    assert agent.shape == (1,) and random.shape == (episodes,)
    assert "random policy: evaluation return" in stdout  # the same numbers, announced
    assert stdout.strip().splitlines()[-1].endswith("learning.")

    # The margin: the agent's mean must exceed the random policy's by three standard errors of
    # the random mean (one-sided, p < 0.002 that a policy no better than random gets there over
    # these episodes) and by at least 50 (5% of the task's range), so that a real but negligible
    # gain does not count as learning. Measured: 123.6 against 39.2 (123.8 before 6750702,
    # 165.0 before 501e775).
    sem = random.std(ddof=1) / np.sqrt(random.size)
    margin = max(3 * sem, 50.0)
    assert agent[0] > random.mean() + margin, (agent, random.mean(), random.std(ddof=1))
