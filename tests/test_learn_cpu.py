"""``experiments.learn_cpu``: its cells (``learn_cells``), its statistics and its report
(``learn_report``, ``pilot``) on synthetic run logs; ``experiments.dreamerv3_scores`` against
the DreamerV3 paper's table."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy import stats

from experiments import dreamerv3_scores, grid, learn_cells, learn_report, pilot

PNG = b"\x89PNG\r\n\x1a\n"


def _flag(flags, name):
    return flags[flags.index(name) + 1]


def test_the_cells_are_the_issues():
    oracle = {c.name: c.flags for c in learn_cells.all_cells(["oracle"])}
    delayed = {c.name: c.flags for c in learn_cells.all_cells(["delayed"])}
    assert sorted(oracle) == ["oracle/cartpole_balance-oracle", "oracle/cartpole_swingup-oracle"]
    task = "delayed/cartpole_swingup"
    assert sorted(delayed) == sorted(
        [f"{task}-oracle"]
        + [f"{task}-a4-{m}" for m in ("dreamer", "latent", "expected-K2", "expected-K4")]
        + [f"{task}-a4-{m}" for m in ("memoryless", "dcac")]
    )
    assert learn_cells.all_cells(["oracle", "delayed"]) == [
        *learn_cells.all_cells(["oracle"]),
        *learn_cells.all_cells(["delayed"]),
    ]
    frames = {"oracle": learn_cells.ORACLE_FRAMES, "delayed": learn_cells.DELAYED_FRAMES}
    for name, flags in {**oracle, **delayed}.items():
        assert _flag(flags, "--frames") == str(frames[name.split("/")[0]]), name
        assert _flag(flags, "--seeds") == "3" and _flag(flags, "--obs") == "proprio", name
        assert _flag(flags, "--preset") == "debug" and "--delay-mode" not in flags  # per message
        model_free = _flag(flags, "--method") in ("memoryless", "dcac")
        assert ("--train-ratio" in flags) != model_free, name
        if "oracle" not in name:
            assert _flag(flags, "--obs-delay") == "uniform:8", name
            assert _flag(flags, "--action-delay") == "uniform:4", name
        if _flag(flags, "--method") == "expected":
            extra = learn_cells.EXPECTED[int(_flag(flags, "--K"))]
            assert list(flags[-2 - len(extra) : -2]) == list(extra), name  # before --K k


@pytest.mark.parametrize("machine", ["cpu", "card"])
def test_the_pilot_is_oracle_dreamer_and_expected_k1_per_task_and_delay(machine):
    pilot_cells = learn_cells.all_cells(["pilot"], machine)
    names = [c.name for c in pilot_cells]
    expect = []
    extra = learn_cells.PILOT_EXTRA[machine]
    for first, method in ((True, "dreamer"), (False, "expected-K1")):
        for task in learn_cells.PILOT_TASKS:
            mine = [f"oracle/{task}-oracle"] if first else []
            mine += [f"o{o}/{task}-a{a}-{method}" for o, a in learn_cells.PILOT_DELAYS]
            expect += [f"pilot/{n}" for n in mine] + [f"pilot/x/{n}" for n in mine if extra]
            if first and learn_cells.ORACLE_EXTRA[machine]:
                expect.append(f"pilot/x2/oracle/{task}-oracle")
    # oracle and dreamer (which choose the cells) with their extra seeds on every task first
    assert names == expect
    seeds = learn_cells.PILOT_SEEDS[machine] + extra
    oracle_seeds = seeds + learn_cells.ORACLE_EXTRA[machine]
    assert (seeds, oracle_seeds) == {"cpu": (3, 5), "card": (3, 3)}[machine]
    for cell in pilot_cells:
        f = cell.flags
        more, more2 = cell.name.startswith("pilot/x/"), cell.name.startswith("pilot/x2/")
        seeds = extra if more else learn_cells.PILOT_SEEDS[machine]
        seeds = learn_cells.ORACLE_EXTRA[machine] if more2 else seeds
        assert _flag(f, "--seeds") == str(seeds)
        assert ("--seed" in f) == (more or more2)
        if more or more2:
            assert _flag(f, "--seed") == ("100" if more else "200")
        assert _flag(f, "--frames") == str(learn_cells.PILOT_FRAMES[machine])
        assert _flag(f, "--preset") == {"cpu": "debug", "card": "size1m"}[machine]
        assert _flag(f, "--obs") == "proprio" and _flag(f, "--train-ratio") == "64"
        assert ("--num-envs" in f) == (machine == "cpu")
        if "oracle" in cell.name:
            assert "--obs-delay" not in f and _flag(f, "--method") == "oracle"
            continue
        obs = cell.name.split("/")[-2][1:]
        act = cell.name.split("-a")[-1].split("-")[0]
        assert _flag(f, "--obs-delay") == f"uniform:{obs}"
        assert _flag(f, "--action-delay") == f"uniform:{act}"
        assert (int(obs), int(act)) in learn_cells.PILOT_DELAYS
        if _flag(f, "--method") == "expected":
            assert _flag(f, "--K") == "1" and "--execution-model" not in f  # the project's


def test_the_table_needs_the_pilots_choice_then_runs_every_row(monkeypatch):
    monkeypatch.setattr(learn_cells, "TABLE_CELLS", ())
    with pytest.raises(ValueError, match="run --parts pilot first"):
        learn_cells.all_cells(["table"])
    monkeypatch.setattr(
        learn_cells, "TABLE_CELLS", (("cartpole_balance", 4, 2), ("finger_spin", 8, 4))
    )
    cells = learn_cells.all_cells(["table"])
    table = {c.name: c.flags for c in cells}
    assert len(table) == len(cells)  # no run twice
    for task, o, a in learn_cells.TABLE_CELLS:
        rows = {
            f"{task}-oracle": ("oracle", "oracle"),
            **{f"{task}-a{a}-{m}": (f"o{o}", m) for m in
               ("dreamer", "extended", "latent", "memoryless", "dcac", "dtrpo")},
            **{f"{task}-a{a}-expected-K{k}": (f"o{o}", "expected") for k in (1, 2, 4)},
            f"{task}-a{a}-expected-K2-paper": (f"o{o}-paper", "expected"),
        }  # fmt: skip
        for name, (folder, method) in rows.items():
            name = name.removesuffix("-paper")
            parts = {n: f for n, f in table.items()
                     if re.fullmatch(rf"table/(x\d+/)?{folder}/{name}", n)}  # fmt: skip
            for n in parts:
                table.pop(n)
            # 5 fresh seeds in all, in runs of distinct base seeds away from the pilot's
            seeds = {int(_flag(f, "--seed")): int(_flag(f, "--seeds")) for f in parts.values()}
            assert sum(seeds.values()) == learn_cells.TABLE_SEEDS == 5, name
            starts = sorted(seeds)
            assert starts == [1000 + 100 * j for j in range(len(starts))], name
            assert f"table/{folder}/{name}" in parts  # the first part has no xJ/
            for j in range(1, len(starts)):
                assert f"table/x{j}/{folder}/{name}" in parts
            # a part of the expected rows finishes within a working stretch
            assert len(parts) == (1 if method != "expected" else 5 if "K4" in name else 3), name
            for f in parts.values():
                assert _flag(f, "--method") == method, name
                assert _flag(f, "--frames") == str(learn_cells.TABLE_FRAMES["cpu"])
                model_free = method in ("memoryless", "dcac", "dtrpo")
                assert ("--train-ratio" in f) != model_free, name
                if method != "oracle":
                    assert _flag(f, "--obs-delay") == f"uniform:{o}"
                    assert _flag(f, "--action-delay") == f"uniform:{a}"
                paper, k4 = folder.endswith("-paper"), name.endswith("-K4")
                assert ("--execution-model" in f) == (paper or k4), name
                if k4:
                    assert _flag(f, "--execution-model") == "collapsed"
                if paper:
                    assert _flag(f, "--execution-model") == "paper"
                    assert _flag(f, "--prior") == "open_loop"
    assert table == {}  # no other cell
    # the rows of one run first (a working stretch ends on them), then the parts
    first = [c.name.rsplit("-", 1)[-1] for c in cells[:5]]
    assert first == ["oracle", "dreamer", "latent", "extended", "K1"]


def test_publish_keeps_the_per_seed_files_and_restore_lets_the_grid_skip(tmp_path):
    root, results, name = tmp_path / "runs", tmp_path / "results", "pilot/o8/t-a4-dreamer"
    cell = root / name
    (cell / "checkpoints" / "10").mkdir(parents=True)
    for file in learn_cells.KEPT:
        (cell / file).write_text(f"{file} of the cell")
    (cell / "events.out").write_text("tensorboard")
    learn_cells.publish(root, results, name)
    kept = sorted(p.name for p in (results / name).iterdir())
    assert kept == sorted(learn_cells.KEPT)  # no checkpoints, no event files
    assert (results / name / "metrics.jsonl").read_text() == "metrics.jsonl of the cell"
    fresh = tmp_path / "fresh"
    unfinished = "pilot/o8/t-a4-expected-K1"
    (results / unfinished).mkdir(parents=True)  # a published cell without its marker
    assert learn_cells.restore(results, fresh, [name, unfinished]) == [name]
    assert grid.status(fresh / name) == "done"
    assert not (fresh / unfinished).exists()
    assert learn_cells.restore(results, fresh, [name]) == []  # already there


@pytest.mark.parametrize("shift", [-40.0, -3.0, 0.5, 3.0, 40.0])
def test_compare_is_welchs_statistic(shift):
    rng = np.random.default_rng(int(shift * 10) % 97)
    a, b = rng.normal(500 + shift, 2.0, 3), rng.normal(500, 3.0, 3)
    diff, se, p, verdict = learn_report.compare(a, b)
    ref = stats.ttest_ind(a, b, equal_var=False)
    np.testing.assert_allclose(diff / se, ref.statistic, rtol=1e-12)
    np.testing.assert_allclose(p, ref.pvalue, rtol=1e-9)
    significant = ref.pvalue < 0.05
    assert verdict == ("unresolved" if not significant else "holds" if diff > 0 else "reversed")


def test_ordering_tests_each_pair_and_the_best_of_each_side():
    finals = {
        "dreamer": np.array([100.0, 110, 120]),
        "latent": np.array([300.0, 310, 320]),
        "expected K=2": np.array([305.0, 250, 360]),
        "expected K=4 (collapsed)": np.array([330.0, 335, 340]),
        "memoryless": np.array([50.0, 60, 70]),
        "dcac": np.array([80.0, 90, 100]),
    }
    lines = learn_report.ordering(finals)
    assert len(lines) == 5
    assert lines[0].startswith("- expected K=2 above latent: -5.0 ± ") and "unresolved" in lines[0]
    assert lines[1].startswith("- expected K=4 (collapsed) above latent: +25.0 ± ")
    assert lines[2].startswith("- latent above dreamer: +200.0 ± 8.2 ") and "holds" in lines[2]
    assert lines[3].startswith("- expected K=4 (collapsed) above expected K=2: +30.0")
    assert (
        lines[4].startswith("- expected K=4 (collapsed) above dcac: +245.0") and "holds" in lines[4]
    )
    del finals["expected K=4 (collapsed)"]
    assert len(learn_report.ordering(finals)) == 3  # its pairs are left out


def test_dreamerv3_scores_reproduce_the_papers_table():
    """The mean of the last three bins (470k-490k) is the paper's Table 11 score at 500k
    (DreamerV3, Hafner et al., DMC proprio), up to the rounding of the bins and the table."""
    table = {"cartpole_balance": 990, "cartpole_swingup": 852, "finger_spin": 931,
             "walker_stand": 964}  # fmt: skip
    for task, score in table.items():
        curve = np.asarray(dreamerv3_scores.CURVES[task])
        assert curve.shape == (49, 2) and (curve[:, 1] >= 0).all()
        assert abs(curve[-3:, 0].mean() - score) < 0.6, task


def test_dreamerv3_scores_at_picks_the_bin_at_or_below():
    at = dreamerv3_scores.at
    assert at("cartpole_swingup", 9_999) is None and at("walker_walk", 100_000) is None
    assert at("cartpole_swingup", 10_000) == (
        10_000,
        *dreamerv3_scores.CURVES["cartpole_swingup"][0],
    )
    assert at("cartpole_swingup", 109_999)[0] == 100_000
    assert at("cartpole_balance", 10**7)[0] == 490_000


def _run(root, name, rng, *, method, task, K=None, action_delay="uniform:4", n=6, random=True,
         done=True):  # fmt: skip
    path = root / name
    path.mkdir(parents=True)
    config = dict(task=task, method=method, K=K, execution_model="exact", obs="proprio",
                  obs_delay="uniform:8", action_delay=action_delay, frames=20_000 * n, seeds=3,
                  train_ratio=64.0)  # fmt: skip
    (path / "config.json").write_text(json.dumps({"flags": config}))
    rows = [
        dict(schema=1, frames=20_000 * (i + 1), updates=100 * i, elapsed_s=30.0 * (i + 1),
             dyn_loss=rng.lognormal(0, 0.3, 3).tolist(), grad_var=rng.lognormal(0, 1, 3).tolist(),
             eval_return=rng.uniform(0, 1000, 3).tolist())
        for i in range(n)
    ]  # fmt: skip
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if random:
        returns = rng.uniform(0, 100, 8).tolist()
        (path / "random_policy.json").write_text(json.dumps({"returns": returns}))
    if done:
        (path / "done").write_text("")
    return rows


def test_the_report_from_synthetic_runs(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "runs"
    balance = _run(root, "oracle/cartpole_balance-oracle", rng, method="oracle",
                   task="cartpole_balance")  # fmt: skip
    _run(root, "oracle/cartpole_swingup-oracle", rng, method="oracle", task="cartpole_swingup", n=2)
    _run(root, "delayed/cartpole_swingup-oracle", rng, method="oracle", task="cartpole_swingup")
    rows = {}
    for m, K in [("dreamer", None), ("latent", None), ("expected", 2), ("expected", 4),
                 ("memoryless", None), ("dcac", None)]:  # fmt: skip
        name = f"delayed/cartpole_swingup-a4-{m}" + (f"-K{K}" if K else "")
        short = K == 4  # stopped early: the table reads every cell at its 80k frames
        rows[name] = _run(root, name, rng, method=m, task="cartpole_swingup", K=K, random=False,
                          n=4 if short else 6, done=not short)  # fmt: skip
    out = tmp_path / "results" / "learning-cpu.md"
    start = learn_cells.datetime.datetime(2026, 12, 18, 13, 0, tzinfo=learn_cells.datetime.UTC)
    learn_cells.log_invocation(root, ["--jobs", "2"], start)
    text = learn_report.write_report(root, out, ["--report-only"])
    assert out.read_text() == text
    assert "  - `python -m experiments.learn_cpu --jobs 2`: 2026-12-18T13:00:00+00:00 to " in text
    assert "- this report: `python -m experiments.learn_cpu --report-only`" in text

    line = next(x for x in text.splitlines() if x.startswith("| cartpole_balance |"))
    cols = [c.strip() for c in line.strip("|").split("|")]
    last = np.asarray(balance[-1]["eval_return"])
    random = json.loads((root / "oracle/cartpole_balance-oracle/random_policy.json").read_text())
    random = np.asarray(random["returns"])
    ref = dreamerv3_scores.CURVES["cartpole_balance"][11]  # 120k frames: the 120k bin
    assert cols == [
        "cartpole_balance", "120,000", f"{last.mean():.1f} ± {last.std(ddof=1):.1f}", "900.0",
        "yes" if last.mean() >= 900 else "no", f"{random.mean():.1f} ± {random.std(ddof=1):.1f}",
        f"{ref[0]:.1f} ± {ref[1]:.1f} at 120,000", "180 s",
    ]  # fmt: skip

    assert (
        "Evaluation return at 80,000 frames, the last evaluation every cell reached (stopped "
        in text
    )
    assert "for time: `cartpole_swingup-a4-expected-K4` (80,000));" in text
    assert "unfinished (not shown)" not in text
    finals = {"latent": rows["delayed/cartpole_swingup-a4-latent"][3]["eval_return"]}
    finals["dreamer"] = rows["delayed/cartpole_swingup-a4-dreamer"][3]["eval_return"]
    diff, se, p, verdict = learn_report.compare(
        *map(np.asarray, (finals["latent"], finals["dreamer"]))
    )
    assert (
        f"- latent above dreamer: {diff:+.1f} ± {se:.1f} (s.e.), p = {p:.2f}: **{verdict}**" in text
    )
    assert "| expected K=4 |" in text and "| dcac |" in text and "| oracle |" in text
    figures = out.with_suffix("")
    pngs = sorted(p.name for p in figures.glob("*.png"))
    assert {"oracle_cartpole_balance.png", "delayed_cartpole_swingup_a4_eval_return.png"} <= set(
        pngs
    )
    for name in pngs:
        assert (figures / name).read_bytes()[:8] == PNG
        assert f"(learning-cpu/{name})" in text

    notes = f"{learn_cells.NOTES}\n\nThe curves say so.\n"
    out.write_text(text + "\n" + notes)
    again = learn_report.write_report(root, out, ["--report-only"])
    assert again.endswith("\n\n" + notes) and again.count(learn_cells.NOTES) == 1


def test_slope_is_the_least_squares_fit_of_the_second_half(tmp_path):
    rng = np.random.default_rng(7)
    rows = _run(tmp_path, "r", rng, method="oracle", task="cartpole_swingup", n=8)
    run = learn_report.load_run(tmp_path / "r")
    rate, seconds = learn_report.slope(run)
    x = np.array([r["frames"] for r in rows[3:]], np.float64)  # frames >= 80k of 160k
    y = np.array([np.mean(r["eval_return"]) for r in rows[3:]])
    ref = ((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum()
    np.testing.assert_allclose(rate, ref, rtol=1e-9)
    np.testing.assert_allclose(seconds, 30.0 / 20_000)


def _pilot_runs(root, rng, task, obs, act, oracle_level, dreamer_level, n=5, short=None):
    """Pilot runs of one candidate: evaluation returns drawn around the given levels (3
    seeds); ``short`` stops that method's run an evaluation early."""
    made = {}
    names = {"oracle": f"pilot/oracle/{task}-oracle",
             "dreamer": f"pilot/o{obs}/{task}-a{act}-dreamer",
             "expected": f"pilot/o{obs}/{task}-a{act}-expected-K1"}  # fmt: skip
    levels = {"oracle": oracle_level, "dreamer": dreamer_level, "expected": dreamer_level + 10}
    for method, name in names.items():
        if (root / name).exists():
            continue
        k = 1 if method == "expected" else None
        rows = _run(root, name, rng, method=method, task=task, K=k, action_delay=f"uniform:{act}",
                    n=n - (method == short))  # fmt: skip
        for row in rows:
            row["eval_return"] = rng.normal(levels[method], 15.0, 3).tolist()
        (root / name / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        made[method] = rows
    return made


def test_the_pilot_judges_each_candidate_by_its_rule(tmp_path):
    rng = np.random.default_rng(11)
    root = tmp_path / "runs"
    hurt = _pilot_runs(root, rng, "cartpole_balance", 8, 4, 800.0, 400.0, short="dreamer")
    more = _run(
        root,
        "pilot/x/o8/cartpole_balance-a4-dreamer",
        rng,
        method="dreamer",
        task="cartpole_balance",
        n=5,
    )  # more seeds of the same cell
    oracle2 = _run(root, "pilot/x2/oracle/cartpole_balance-oracle", rng, method="oracle",
                   task="cartpole_balance", n=5)  # fmt: skip
    for row in oracle2:
        row["eval_return"] = rng.normal(800.0, 15.0, 3).tolist()
    path = root / "pilot/x2/oracle/cartpole_balance-oracle/metrics.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in oracle2))
    _pilot_runs(root, rng, "cartpole_balance", 4, 2, 800.0, 795.0)  # the same oracle
    _pilot_runs(root, rng, "walker_stand", 8, 4, 150.0, 50.0)
    finished = learn_report.report.find_runs(root)[0]
    runs = {str(p.relative_to(root)): learn_report.load_run(p) for p in finished}
    by_cell = pilot.candidates(runs)
    assert list(by_cell) == [pilot.Candidate("cartpole_balance", 4, 2),
                             pilot.Candidate("cartpole_balance", 8, 4),
                             pilot.Candidate("walker_stand", 8, 4)]  # fmt: skip
    verdicts = {c: pilot.judge(c, r) for c, r in by_cell.items()}
    v = verdicts[pilot.Candidate("cartpole_balance", 8, 4)]
    assert v.frames == 80_000  # dreamer stopped an evaluation early: all read at 80k
    oracle = np.asarray(hurt["oracle"][3]["eval_return"] + oracle2[3]["eval_return"])
    dreamer = np.asarray(hurt["dreamer"][3]["eval_return"] + more[3]["eval_return"])  # pooled
    np.testing.assert_array_equal(v.oracle, oracle)
    ref = stats.ttest_ind(oracle, dreamer, equal_var=False)
    assert v.gap[0] == pytest.approx(oracle.mean() - dreamer.mean())
    assert v.gap[2] == pytest.approx(ref.pvalue, rel=1e-9) and ref.pvalue < 0.05
    random = [
        json.loads((root / f"pilot/{m}/random_policy.json").read_text())["returns"]
        for m in ("o8/cartpole_balance-a4-dreamer", "x/o8/cartpole_balance-a4-dreamer",
                  "o8/cartpole_balance-a4-expected-K1")
    ]  # fmt: skip
    np.testing.assert_array_equal(v.methods["dreamer"], dreamer)
    np.testing.assert_array_equal(v.random, random[0] + random[1] + random[2])
    assert v.learns and v.hurts and v.chosen  # random returns are below 100 here
    v = verdicts[pilot.Candidate("cartpole_balance", 4, 2)]
    assert v.learns and not v.hurts and not v.chosen and v.frames == 100_000
    np.testing.assert_array_equal(
        v.oracle, hurt["oracle"][-1]["eval_return"] + oracle2[-1]["eval_return"]
    )
    v = verdicts[pilot.Candidate("walker_stand", 8, 4)]
    assert v.hurts and not v.learns and not v.chosen  # 150 is not 200 above a random < 100

    out = tmp_path / "results" / "learning-cpu.md"
    text = learn_report.write_report(root, out, ["--report-only"])
    row = next(x for x in text.splitlines() if x.startswith("| cartpole_balance, obs U[0, 8]"))
    assert row.endswith("| yes | yes | - | **yes** |") and "| 80,000 |" in row
    assert "Chosen: cartpole_balance, obs U[0, 8], act U[0, 4]." in text
    for task in ("cartpole_balance", "walker_stand"):
        assert (out.with_suffix("") / f"pilot_{task}.png").read_bytes()[:8] == PNG
        assert f"(learning-cpu/pilot_{task}.png)" in text

    # a cell's physics ceiling, where the fidelity command wrote one beside the results
    gains = {"executed-vs-issued": {"present": [0.5, 0.1]},
             "all_paths-vs-latent": {"present": [0.25, 0.05]}}  # fmt: skip
    ceiling = tmp_path / "ceilings" / "walker_stand-proprio" / "obs8-act4" / "ceiling.json"
    ceiling.parent.mkdir(parents=True)
    ceiling.write_text(json.dumps({"gains": gains}))
    text = learn_report.write_report(root, out, ["--report-only"])
    row = next(x for x in text.splitlines() if x.startswith("| walker_stand, obs U[0, 8]"))
    assert row.endswith("| 0.5 ± 0.1; 0.25 ± 0.05 | **no** |")
    row = next(x for x in text.splitlines() if x.startswith("| cartpole_balance, obs U[0, 8]"))
    assert row.endswith("| - | **yes** |")  # no ceiling for this cell


def test_the_table_tests_the_papers_ordering_on_each_chosen_cell(tmp_path, monkeypatch):
    monkeypatch.setattr(learn_cells, "TABLE_CELLS", (("cartpole_balance", 4, 2),))
    rng = np.random.default_rng(5)
    root = tmp_path / "runs"
    cell = "table/o4/cartpole_balance-a2"
    specs = {  # row: (run directories, method, K, execution model, mean return)
        "oracle": (["table/oracle/cartpole_balance-oracle"], "oracle", None, "exact", 900.0),
        "dreamer": ([f"{cell}-dreamer"], "dreamer", None, "exact", 300.0),
        "extended": ([f"{cell}-extended"], "extended", None, "exact", 310.0),
        "latent": ([f"{cell}-latent"], "latent", None, "exact", 500.0),
        # a row run in two parts, pooled
        "expected K=1": ([f"{cell}-expected-K1", "table/x1/o4/cartpole_balance-a2-expected-K1"],
                         "expected", 1, "exact", 520.0),
        "expected K=2": ([f"{cell}-expected-K2"], "expected", 2, "exact", 700.0),
        "expected K=4 (collapsed)": ([f"{cell}-expected-K4"], "expected", 4, "collapsed", 710.0),
        "expected K=2 (paper)": (["table/o4-paper/cartpole_balance-a2-expected-K2"], "expected",
                                 2, "paper", 690.0),
        "memoryless": ([f"{cell}-memoryless"], "memoryless", None, "exact", 200.0),
        "dcac": ([f"{cell}-dcac"], "dcac", None, "exact", 250.0),
        "dtrpo": ([f"{cell}-dtrpo"], "dtrpo", None, "exact", 150.0),
    }  # fmt: skip
    finals = {}
    for row, (paths, method, k, model, level) in specs.items():
        parts = []
        for path in paths:
            rows = _run(root, path, rng, method=method, task="cartpole_balance", K=k,
                        action_delay="uniform:2", n=10)  # fmt: skip
            config = json.loads((root / path / "config.json").read_text())
            config["flags"]["execution_model"] = model
            (root / path / "config.json").write_text(json.dumps(config))
            for r in rows:
                r["eval_return"] = rng.normal(level, 10.0, 3).tolist()
            (root / path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
            # a seed's score: its evaluations at 180k and 200k, the last fifth of 200k frames
            parts.append(np.mean([r["eval_return"] for r in rows[-2:]], axis=0))
        finals[row] = np.concatenate(parts)
    # a cell of another task or delay is not this table's
    _run(root, "table/o8/cartpole_balance-a4-dreamer", rng, method="dreamer",
         task="cartpole_balance", n=5)  # fmt: skip
    out = tmp_path / "results" / "learning-cpu.md"
    text = learn_report.write_report(root, out, ["--report-only"])
    assert "## Table: cartpole_balance, observation U[0, 4], action U[0, 2], per message" in text
    assert "the mean of its evaluations over the last fifth of 200,000 frames" in text
    assert "| cartpole_balance a≤2 |" in text and "a≤4" not in text
    per_seed = next(x for x in text.splitlines() if x.startswith("Per seed: "))
    assert f"dtrpo {', '.join(f'{v:.0f}' for v in finals['dtrpo'])}" in per_seed
    assert per_seed.index("dtrpo") < per_seed.index("dreamer") < per_seed.index("expected K=1")
    assert f"expected K=1 {', '.join(f'{v:.0f}' for v in finals['expected K=1'])};" in per_seed
    assert finals["expected K=1"].size == 6
    pairs = [("expected K=1", "latent"), ("latent", "dreamer"), ("expected K=2", "expected K=1"),
             ("expected K=4 (collapsed)", "expected K=2"),
             ("expected K=2", "expected K=2 (paper)"),
             ("expected K=4 (collapsed)", "dcac")]  # fmt: skip
    # the random policy of the delayed task: the delayed runs', not the undelayed oracle's
    rand = np.concatenate([
        json.loads((root / path / "random_policy.json").read_text())["returns"]
        for paths, method, *_ in specs.values() if method != "oracle" for path in paths
    ])  # fmt: skip
    random = f"Random policy: {rand.mean():.1f} ± {rand.std(ddof=1):.1f} ({rand.size} episodes)"
    assert random in text
    diff, se, p, _ = learn_report.compare(finals["oracle"], finals["dreamer"])
    line = f"- oracle above dreamer (the loss the delays cause, to recover): {diff:+.1f} ± {se:.1f}"
    assert line in text, line
    for a, b in pairs:  # the best model-based row against the best model-free one last
        diff, se, p, _ = learn_report.compare(finals[a], finals[b])
        line = f"- {a} above {b}: {diff:+.1f} ± {se:.1f} (s.e.), p = {p:.2f}"
        assert line in text, line
    assert (out.with_suffix("") / "table_o4_cartpole_balance_a2_eval_return.png").exists()


def test_the_cost_table_takes_compilation_out_and_divides_by_dreamer_per_seed(tmp_path):
    def run(method, elapsed, compile_s, frames, seeds=1):
        rows = [dict(frames=frames // 2, elapsed_s=elapsed / 2, compile_s=compile_s),
                dict(frames=frames, elapsed_s=elapsed, compile_s=0.0)]  # fmt: skip
        return learn_report.Run(tmp_path, dict(method=method, K=None, seeds=seeds), rows)

    lines = learn_report.cost_table([run("latent", 700.0, 100.0, 50_000, seeds=2),
                                     run("dreamer", 400.0, 100.0, 50_000, seeds=4)])  # fmt: skip
    # dreamer: (400 - 100) / 50k frames = 60 s per 10k, 15 per seed; latent: 600 / 5 = 120 for
    # its 2 seeds, 60 per seed: 4 times dreamer's
    assert lines[2:] == ["| dreamer | 4 | 400 s | 100 s | 60 | 1.00 |",
                         "| latent | 2 | 700 s | 100 s | 120 | 4.00 |"]  # fmt: skip
    two = [run("dreamer", 1800.0, 0.0, 10), run("latent", 5400.0, 0.0, 10)]
    assert learn_report.process_hours(two) == pytest.approx(2.0)


def test_a_pilot_seed_returns_the_mean_of_its_evaluations_in_the_last_fifth(tmp_path):
    rng = np.random.default_rng(2)
    rows = _run(tmp_path, "r", rng, method="dreamer", task="cartpole_balance", n=10)  # 20k..200k
    run = learn_report.load_run(tmp_path / "r")
    values = np.array([r["eval_return"] for r in rows])  # [10, 3]
    # at 200k: the evaluations after 160k (180k, 200k); at 150k: those after 120k (140k)
    np.testing.assert_allclose(pilot.tail_returns(run, 200_000), values[8:].mean(0))
    np.testing.assert_allclose(pilot.tail_returns(run, 150_000), values[6])
    assert pilot.tail_returns(run, 10_000).size == 0


def test_wall_seconds_add_the_processes_of_a_resumed_run(tmp_path):
    rows = [dict(frames=f, elapsed_s=e) for f, e in
            [(1, 10.0), (2, 50.0), (3, 5.0), (4, 30.0), (5, 2.0)]]  # fmt: skip
    run = learn_report.Run(tmp_path, dict(method="dreamer"), rows)
    assert learn_report.wall_seconds(run) == 50.0 + 30.0 + 2.0  # resumed twice


def test_the_command_line_lists_the_pilot_and_refuses_a_report_without_results(tmp_path, capsys):
    from experiments import learn_cpu

    root = tmp_path / "runs"
    assert learn_cpu.main(["--dry-run", "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "== cell 1/" in out and "pilot/oracle/cartpole_balance-oracle: new" in out
    assert not root.exists()  # a dry run makes nothing
    missing = tmp_path / "none"
    assert learn_cpu.main(["--report-only", "--results", str(missing), "--root", str(root)]) == 2
    assert f"{missing} holds no runs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        learn_cpu.main(["--parts", "everything"])
    assert "invalid choice: 'everything'" in capsys.readouterr().err
