"""``experiments.delays``: the table from synthetic run logs, and its errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import delays


def _write(root, name, rows):
    (root / name).mkdir(parents=True)
    with (root / name / "metrics.jsonl").open("w") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")


def _rows(rng, n=10, seeds=3, evals=(4, 9)):
    rows = []
    for i in range(n):
        row = dict(
            frames=1000 * (i + 1),
            elapsed_s=36.0 * (i + 1),
            dyn_loss=rng.random(seeds).tolist(),
            grad_var=rng.random(seeds).tolist(),
            pred_kl_d=rng.random(seeds).tolist(),
        )
        if i in evals:
            row["eval_return"] = rng.random(seeds).tolist()
        rows.append(row)
    return rows


def test_summary_uses_the_last_fifth_and_the_last_evaluation(tmp_path):
    rng = np.random.default_rng(0)
    rows = _rows(rng)
    _write(tmp_path, "expected-K2", rows)
    s = delays.summarise(delays.load(tmp_path / "expected-K2"))
    np.testing.assert_allclose(s["dyn_loss"], np.mean([r["dyn_loss"] for r in rows[-2:]], 0))
    np.testing.assert_allclose(s["eval_return"], rows[9]["eval_return"])
    assert s["frames"] == 10_000 and s["hours"] == pytest.approx(0.1)
    text = delays.table(tmp_path, ["expected-K2"])
    mean, std = np.mean(rows[9]["eval_return"]), np.std(rows[9]["eval_return"], ddof=1)
    assert f"| expected-K2 | 10,000 | {mean:.3g} ± {std:.2g} |" in text


def test_report_without_runs_and_unknown_run_names_are_errors(tmp_path, capsys):
    assert delays.main(["report", "--root", str(tmp_path)]) == 2
    assert "no run with metrics.jsonl" in capsys.readouterr().err
    assert delays.main(["run", "--root", str(tmp_path), "--only", "magic"]) == 2
    assert "unknown runs ['magic']" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match=r"metrics\.jsonl does not exist"):
        delays.load(tmp_path / "missing")


def test_report_writes_the_table(tmp_path):
    rng = np.random.default_rng(1)
    for name in ("dreamer", "latent"):
        _write(tmp_path, name, _rows(rng, seeds=1))
    out = tmp_path / "delays.md"
    assert delays.main(["report", "--root", str(tmp_path), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.count("\n") == 4 and "| dreamer |" in text and "| latent |" in text
