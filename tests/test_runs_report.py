"""``experiments.runs``, ``experiments.plot`` and ``experiments.report`` on synthetic run logs."""

from __future__ import annotations

import json
import pathlib
import re
import sys

import numpy as np
import pytest

from experiments import plot, report, runs

PNG = b"\x89PNG\r\n\x1a\n"


def _make_run(root, name, rng, *, method, task="finger_spin", action_delay="uniform:4", seeds=3,
              n=11, K=4, model="exact", done=True, train_ratio=64.0, per_row=10):  # fmt: skip
    """A run directory with random metrics; returns its rows. ``grad_var`` is absent on row 0,
    ``train_return`` null there, ``eval_return`` on every third row and the last; ``updates`` grows
    by ``per_row`` a row from 0."""
    path = root / name
    path.mkdir(parents=True)
    config = dict(task=task, method=method, K=K, execution_model=model, obs="pixels")
    config.update(obs_delay="uniform:8", action_delay=action_delay, frames=1000 * n, seeds=seeds)
    config.update(train_ratio=train_ratio)
    (path / "config.json").write_text(json.dumps(config, indent=1))
    rows = []
    for i in range(n):
        row = dict(
            schema=1,
            frames=1000 * (i + 1),
            updates=per_row * i,
            elapsed_s=3.5 * (i + 1),
            loss=rng.normal(5.0, 1.0, seeds).tolist(),
            dyn_loss=rng.lognormal(0.0, 0.5, seeds).tolist(),
            train_return=None if i == 0 else rng.uniform(0, 1000, seeds).tolist(),
        )
        if i > 0:
            row["grad_var"] = rng.lognormal(-3.0, 1.0, seeds).tolist()
        if i % 3 == 2 or i == n - 1:
            row["eval_return"] = rng.uniform(0, 1000, seeds).tolist()
        rows.append(row)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if done:
        (path / "done").write_text("")
    return rows


def _tables(text):
    """The markdown tables of a report: a list of {(row, column): cell text}."""
    tables, header = [], None
    for line in text.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] == "method":
            header = cells[1:]
            tables.append({})
        elif header is not None and not cells[0].startswith("---"):
            tables[-1].update(
                {(cells[0], col): c for col, c in zip(header, cells[1:], strict=True)}
            )
    return tables


def _cell(values, spec):
    values = np.asarray(values, np.float64)
    if values.size == 1:
        return f"{values.mean():{spec}}"
    return f"{values.mean():{spec}} ± {values.std(ddof=1):{spec}}"


def _tail(rows, key):
    vals = np.array([r[key] for r in rows if r.get(key) is not None])
    return vals[-max(1, len(vals) // 5) :].mean(0)


# -- runs ------------------------------------------------------------------------------------


def test_load_series_and_final_match_what_was_written(tmp_path):
    rng = np.random.default_rng(11)
    rows = _make_run(tmp_path, "r", rng, method="expected", K=2)
    run = runs.load_run(tmp_path / "r")
    assert run.config["K"] == 2 and len(run.rows) == len(rows) and run.name == "r"
    frames, values = runs.series(run, "dyn_loss")
    assert frames.dtype.kind == "i" and values.dtype == np.float64
    np.testing.assert_array_equal(frames, [r["frames"] for r in rows])
    np.testing.assert_array_equal(values, [r["dyn_loss"] for r in rows])
    # Absent (grad_var) and null (train_return) rows are skipped.
    for key in ("grad_var", "train_return"):
        frames, values = runs.series(run, key)
        assert values.shape == (len(rows) - 1, 3)
        np.testing.assert_array_equal(frames, [r["frames"] for r in rows[1:]])
        np.testing.assert_array_equal(values, [r[key] for r in rows[1:]])
    frames, values = runs.series(run, "eval_return")
    np.testing.assert_array_equal(frames, [3000, 6000, 9000, 11000])
    np.testing.assert_array_equal(runs.final(run, "eval_return"), rows[-1]["eval_return"])
    np.testing.assert_array_equal(runs.final(run, "grad_var"), rows[-1]["grad_var"])
    frames, values = runs.series(run, "pred_kl_d")
    assert frames.shape == (0,) and values.shape == (0, 3)
    with pytest.raises(KeyError, match="pred_kl_d"):
        runs.final(run, "pred_kl_d")
    assert runs.is_finished(tmp_path / "r") and not runs.is_finished(tmp_path)


def test_load_errors_name_the_file_and_line(tmp_path):
    rng = np.random.default_rng(12)
    with pytest.raises(FileNotFoundError, match="missing"):
        runs.load_run(tmp_path / "missing")
    _make_run(tmp_path, "r", rng, method="latent")
    metrics = tmp_path / "r" / "metrics.jsonl"
    lines = metrics.read_text().splitlines()
    metrics.write_text("\n".join([*lines[:2], '{"frames": 3000, "loss": [1.0', *lines[3:]]) + "\n")
    with pytest.raises(ValueError, match=r"metrics\.jsonl: line 3: malformed JSON"):
        runs.load_run(tmp_path / "r")
    metrics.write_text("\n".join([*lines[:4], "[1, 2]"]) + "\n")
    with pytest.raises(ValueError, match=r"line 5: expected a JSON object"):
        runs.load_run(tmp_path / "r")
    metrics.unlink()
    with pytest.raises(FileNotFoundError, match=r"metrics\.jsonl"):
        runs.load_run(tmp_path / "r")
    (tmp_path / "r" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"config\.json: malformed JSON"):
        runs.load_run(tmp_path / "r")
    (tmp_path / "r" / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"config\.json"):
        runs.load_run(tmp_path / "r")


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("uniform:4", 4),
        ("uniform:0", 0),
        ("constant:2", 2),
        ("geometric:6:0.35", 6),
        ("pmf:0.2,0.5,0.3", 2),
        ("pmf:1", 0),
        (" uniform:8 ", 8),
    ],
)
def test_dmax_of_each_spec_form(spec, expected):
    assert runs.dmax(spec) == expected


@pytest.mark.parametrize(
    "spec",
    ["uniform", "uniform:", "uniform:x", "uniform:-1", "normal:3", "geometric:6",
     "geometric:6:1.5", "pmf:", "pmf:0.5,,0.5", "constant:1:2", ""],
)  # fmt: skip
def test_dmax_rejects_bad_specs(spec):
    with pytest.raises(ValueError, match="bad delay spec"):
        runs.dmax(spec)


def test_labels_and_their_order():
    def run(**config):
        return runs.Run(pathlib.Path("x"), config, [])

    assert runs.label(run(method="dreamer", K=4, execution_model="exact")) == "dreamer"
    assert runs.label(run(method="expected", K=2, execution_model="exact")) == "expected K=2"
    assert (
        runs.label(run(method="expected", K=2, execution_model="paper")) == "expected K=2 (paper)"
    )
    assert runs.label(run(method="latent")) == "latent"
    with pytest.raises(ValueError, match="method"):
        runs.label(run(task="finger_spin"))
    ordered = [
        "oracle", "memoryless", "dcac", "dtrpo", "dreamer", "extended", "latent",
        "expected K=2", "expected K=2 (paper)", "expected K=4", "expected K=10", "zzz",
    ]  # fmt: skip
    shuffled = [str(x) for x in np.random.default_rng(0).permutation(ordered)]
    assert sorted(shuffled, key=runs.label_order) == ordered


def test_tables_order_every_method_of_the_trainer():
    from experiments import flags

    assert runs.METHOD_ORDER == flags.METHODS


# -- report ----------------------------------------------------------------------------------


def _root(tmp_path, rng):
    """Two tasks x action delays 2 and 4 (finger_spin only for 2), several methods; dreamer on
    finger_spin a≤4 split over two runs (2 + 3 seeds); one unfinished run."""
    root = tmp_path / "root"
    written = {}
    specs = [
        ("oracle", "finger_spin", "uniform:4", "oracle", {}),
        ("dreamer-a", "finger_spin", "uniform:4", "dreamer", dict(seeds=2)),
        ("dreamer-b", "finger_spin", "uniform:4", "dreamer", dict(seeds=3, per_row=12)),
        ("latent", "finger_spin", "uniform:4", "latent", {}),
        ("expected-K2", "finger_spin", "uniform:4", "expected", dict(K=2)),
        ("expected-K1", "finger_spin", "constant:4", "expected", dict(K=1, seeds=1)),
        ("dreamer-a2", "finger_spin", "pmf:0.5,0.25,0.25", "dreamer", {}),
        ("expected-a2", "finger_spin", "uniform:2", "expected", dict(K=4, train_ratio=512)),
        ("walker", "walker_walk", "uniform:4", "dreamer", dict(seeds=4)),
    ]
    for name, task, spec, method, extra in specs:
        written[name] = _make_run(
            root, name, rng, method=method, task=task, action_delay=spec, **extra
        )
    _make_run(root, "running", rng, method="extended", done=False)
    return root, written


def test_report_tables_match_numpy_and_bold_the_best(tmp_path, capsys):
    rng = np.random.default_rng(13)
    root, w = _root(tmp_path, rng)
    assert report.main([str(root)]) == 0
    text = capsys.readouterr().out
    returns, losses, budget = _tables(text)

    def ret(*names):
        return np.concatenate([w[n][-1]["eval_return"] for n in names])

    expected = {
        ("oracle", "finger_spin a≤4"): ret("oracle"),
        ("oracle", "finger_spin a≤2"): ret("oracle"),  # undelayed: in every column of its task
        ("dreamer", "finger_spin a≤4"): ret("dreamer-a", "dreamer-b"),  # 5 pooled seeds
        ("latent", "finger_spin a≤4"): ret("latent"),
        ("expected K=1", "finger_spin a≤4"): ret("expected-K1"),  # one seed: just the mean
        ("expected K=2", "finger_spin a≤4"): ret("expected-K2"),
        ("dreamer", "finger_spin a≤2"): ret("dreamer-a2"),
        ("expected K=4", "finger_spin a≤2"): ret("expected-a2"),
        ("dreamer", "walker_walk a≤4"): ret("walker"),
    }
    assert expected[("dreamer", "finger_spin a≤4")].size == 5
    rows = ["oracle", "dreamer", "latent", "expected K=1", "expected K=2", "expected K=4"]
    cols = ["finger_spin a≤2", "finger_spin a≤4", "walker_walk a≤4"]
    assert set(returns) == {(r, c) for r in rows for c in cols}
    for col in cols:
        in_col = {r: v for (r, c), v in expected.items() if c == col}
        contenders = [r for r in in_col if r != "oracle"]  # the oracle is never bold
        best = max(contenders, key=lambda r, in_col=in_col: in_col[r].mean())
        for r in rows:
            if r not in in_col:
                assert returns[r, col] == "-"
                continue
            cell = _cell(in_col[r], ".1f")
            assert returns[r, col] == (f"**{cell}**" if r == best else cell), (r, col)
    assert "±" not in returns["expected K=1", "finger_spin a≤4"]
    # Row order of the table: oracle first, then dreamer, latent, expected by K.
    first = text.split("## Dynamics")[0].splitlines()
    order = [line.split("|")[1].strip() for line in first if line.startswith("| ")]
    assert order == ["method", "---", *rows]

    # Losses: last-fifth means per seed, then mean ± std over (pooled) seeds; lowest bold.
    for key in ("dyn_loss", "grad_var"):
        col = f"finger_spin a≤4 {key}"
        tails = {
            "oracle": _tail(w["oracle"], key),
            "dreamer": np.concatenate([_tail(w["dreamer-a"], key), _tail(w["dreamer-b"], key)]),
            "latent": _tail(w["latent"], key),
            "expected K=1": _tail(w["expected-K1"], key),
            "expected K=2": _tail(w["expected-K2"], key),
        }
        best = min((r for r in tails if r != "oracle"), key=lambda r: tails[r].mean())
        for r, v in tails.items():
            cell = _cell(v, ".3g")
            assert losses[r, col] == (f"**{cell}**" if r == best else cell), (r, col)
        assert losses["expected K=4", col] == "-"
        walker = _cell(_tail(w["walker"], key), ".3g")
        assert losses["dreamer", f"walker_walk a≤4 {key}"] == f"**{walker}**"

    # Budget: the last row's updates (mean over a cell's runs: 100 and 120) and train ratio.
    assert budget["dreamer", "finger_spin a≤4"] == "110 updates, ratio 64"
    assert budget["expected K=4", "finger_spin a≤2"] == "100 updates, ratio 512"
    assert budget["oracle", "finger_spin a≤2"] == "100 updates, ratio 64"
    assert budget["latent", "walker_walk a≤4"] == "-"
    assert set(budget) == set(returns)


def test_budget_ratio_text_of_each_kind_of_run():
    def run(**config):
        return runs.Run(pathlib.Path("x"), config, [])

    assert report.ratio_text(run(method="dreamer", train_ratio=64.0)) == "ratio 64"
    assert report.ratio_text(run(method="dcac", train_ratio=256.0)) == "ratio 256"
    assert report.ratio_text(run(method="dtrpo", train_ratio=1.0)) == "on-policy"
    assert report.ratio_text(run(method="latent")) == "ratio ?"
    table = report.budget_table(
        [runs.Run(pathlib.Path("x"), dict(method="dcac", task="t", action_delay="uniform:2",
                                          train_ratio=8.0), [dict(frames=10, updates=None)])]
    )  # fmt: skip
    assert "| dcac | ? updates, ratio 8 |" in table


def test_report_skips_and_names_unfinished_runs(tmp_path, capsys):
    root, _ = _root(tmp_path, np.random.default_rng(14))
    assert report.main([str(root)]) == 0
    captured = capsys.readouterr()
    assert "running" in captured.err and "skipped" in captured.err
    assert re.search(r"skipped \(unfinished\): \S*running", captured.out)
    assert "- runs: 9 finished" in captured.out and "11,000" in captured.out
    assert "extended" not in captured.out.split("## Final")[1]


def test_report_out_writes_markdown_and_figures(tmp_path, capsys):
    root, _ = _root(tmp_path, np.random.default_rng(15))
    out = tmp_path / "out" / "table.md"
    assert report.main([str(root), "--out", str(out)]) == 0
    text = out.read_text()
    links = re.findall(r"!\[[^]]*\]\(([^)]+)\)", text)
    # 3 columns x (dyn_loss, grad_var, eval_return, train_return).
    assert len(links) == 12 and "table_finger_spin_a4_dyn_loss.png" in links
    for link in links:
        data = (out.parent / link).read_bytes()
        assert data.startswith(PNG) and len(data) > 1000
    assert f"wrote {out}" in capsys.readouterr().out


def test_report_errors(tmp_path, capsys):
    assert report.main([str(tmp_path)]) == 2
    assert "no finished run" in capsys.readouterr().err
    _make_run(tmp_path, "half", np.random.default_rng(16), method="dreamer", done=False)
    assert report.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no finished run" in err and "half" in err
    assert report.main([str(tmp_path / "nope")]) == 2
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "half" / "done").write_text("")
    (tmp_path / "half" / "metrics.jsonl").write_text('{"frames": 1}\n{oops\n')
    assert report.main([str(tmp_path)]) == 2
    assert "line 2" in capsys.readouterr().err


# -- plot ------------------------------------------------------------------------------------


def test_plot_cli_writes_pngs_and_skips_missing_keys(tmp_path, capsys):
    rng = np.random.default_rng(17)
    _make_run(tmp_path, "a", rng, method="dreamer")
    _make_run(tmp_path, "b", rng, method="dreamer", seeds=1)  # same label, one seed
    _make_run(tmp_path, "c", rng, method="expected", K=2)
    dirs = [str(tmp_path / n) for n in "abc"]
    out = tmp_path / "plots"
    assert plot.main([*dirs, "--out", str(out), "--keys", "dyn_loss", "pred_kl_d"]) == 0
    captured = capsys.readouterr()
    assert "pred_kl_d" in captured.err and f"wrote {out / 'dyn_loss.png'}" in captured.out
    assert sorted(p.name for p in out.iterdir()) == ["dyn_loss.png"]
    assert plot.main([*dirs, "--out", str(out)]) == 0
    for key in plot.DEFAULT_KEYS:
        data = (out / f"{key}.png").read_bytes()
        assert data.startswith(PNG) and len(data) > 1000
    assert plot.main([*dirs, "--out", str(out), "--keys", "nothing"]) == 2
    assert "nothing to plot" in capsys.readouterr().err
    assert plot.main([str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err


def test_plot_curves_and_legend_labels(tmp_path):
    rng = np.random.default_rng(18)
    for name in ("a", "b", "c"):
        _make_run(tmp_path, name, rng, method="latent" if name == "c" else "dreamer", seeds=1)
    loaded = [runs.load_run(tmp_path / n) for n in "abc"]
    assert plot.legend_labels(loaded) == ["dreamer (a)", "dreamer (b)", "latent"]
    path = plot.plot_curves(loaded, "eval_return", tmp_path / "sub" / "e.png", title="t")
    assert path == tmp_path / "sub" / "e.png" and path.read_bytes().startswith(PNG)
    with pytest.raises(ValueError, match="pred_kl_d"):
        plot.plot_curves(loaded, "pred_kl_d", tmp_path / "x.png")


def test_without_matplotlib_plot_fails_and_report_writes_only_markdown(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setitem(sys.modules, "matplotlib.backends.backend_agg", None)
    _make_run(tmp_path / "root", "a", np.random.default_rng(19), method="dreamer")
    assert plot.main([str(tmp_path / "root" / "a"), "--out", str(tmp_path / "p")]) == 2
    assert 'pip install -e ".[plot]"' in capsys.readouterr().err
    out = tmp_path / "t.md"
    assert report.main([str(tmp_path / "root"), "--out", str(out)]) == 0
    assert 'pip install -e ".[plot]"' in capsys.readouterr().err
    assert "| dreamer |" in out.read_text() and "## Curves" not in out.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root", "t.md"]
