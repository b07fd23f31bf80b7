"""DreamerV3 learns a real task: the README's quick start, run as a test, ends clearly above a
uniformly random policy measured in the same run, by the score line's own margin.

Why this configuration (``benchmarks/results/quickstart.md`` has the measurements): the quick
start trains the undelayed agent (``--method oracle``, the debug model) on MJX
cartpole_swingup from proprioception, a random policy scoring about 40 there. One seed's run
moves with the last bits of the arithmetic, and so with the CPU: on a 2-core AMD EPYC (AVX2) the
old one-seed quick start stayed on the 75 plateau that every seed reaches first and ended at 75.1,
where an AVX-512 machine reached 123.6. Measured over 11 runs on five instruction-set paths, a
seed leaves that plateau between 4k and 14k frames and may fall back to it later (2 of 36 seeds
were on it at 16k frames). So the quick start trains 2 vmapped seeds for 16k frames and is
judged by their mean, which ended 125.5 to 162.9 against the threshold of 89.2.

Why the cache: the run is the README's command exactly, at XLA's default optimisation level
and with the per-user compilation cache (not the suite's), so after ``.ci/run``'s quick start it
loads its programs instead of compiling them.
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

from experiments import quickstart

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


def test_the_readme_and_the_cpu_note_name_the_same_quick_start():
    assert tuple(quick_start()) == quickstart.FLAGS


def test_the_quick_start_ends_clearly_above_a_random_policy(tmp_path):
    """Runs the README's main job, or, in ``.ci/run``, reads the one it has just run (the same
    command; two cores need about two minutes for a second run even from the cache)."""
    flags = quick_start()
    assert "--eval-episodes" in flags and "--seeds" in flags  # seeds judged by their mean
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
    seeds = int(flags[flags.index("--seeds") + 1])
    episodes = int(flags[flags.index("--eval-episodes") + 1])
    frames = int(flags[flags.index("--frames") + 1])
    final = json.loads((run / "evaluation.json").read_text())
    agent = np.asarray(final["returns"], np.float64)  # [seeds, episodes] of the last evaluation
    random = np.asarray(json.loads((run / "random_policy.json").read_text())["returns"])
    assert agent.shape == (seeds, episodes) and random.shape == (episodes,)
    assert final["frames"] >= frames
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    np.testing.assert_allclose(rows[-1]["eval_return"], agent.mean(-1), rtol=1e-9)
    assert "random policy: evaluation return" in stdout  # the same numbers, announced

    # The margin, from its definition here (experiments.scores computes the same): the agent's
    # mean must exceed the random policy's by three standard errors of the difference of the
    # means (the agent's: its seeds' episode variances; one-sided p < 0.002 for a policy no
    # better than random) and by at least 50 (5% of the task's range), so that a real but
    # negligible gain does not count as learning. Measured: benchmarks/results/quickstart.md.
    var_agent = sum(np.var(row, ddof=1) / row.size for row in agent) / seeds**2
    se = np.sqrt(var_agent + np.var(random, ddof=1) / random.size)
    margin = max(3 * se, 50.0)
    learned = agent.mean() > random.mean() + margin
    assert stdout.strip().splitlines()[-1].endswith("learning.") == learned  # the line agrees
    assert learned, (agent.mean(-1), random.mean(), margin)
