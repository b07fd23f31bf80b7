"""The README's Python examples run as written, its quick start is the one CI runs, and the
metrics table of docs/experiments.md (moved there from the README) matches the schema."""

from __future__ import annotations

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"
EXPERIMENTS = README.parent / "docs" / "experiments.md"


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README shows a Python example"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})


def test_readme_documents_the_metrics_schema():
    """The metrics table moved from the README to docs/experiments.md; it is checked there."""
    from experiments import schema

    text = EXPERIMENTS.read_text()
    assert schema.markdown() in text, "the metrics table of docs/experiments.md is out of date"


def test_ci_runs_the_readme_quick_start_as_written():
    text = README.read_text()
    block = text[text.index("## Quick start") :].split("```bash\n", 1)[1].split("```", 1)[0]
    install, tests = block.strip().splitlines()
    main_job = install.split(" && ", 1)[1]
    assert main_job.startswith("python -m experiments.train ")
    ci = (README.parent / ".ci" / "run").read_text()
    assert main_job + " | tee" in ci and tests == "pytest"
    assert "--frames 16000" in main_job and "^score after 16,0" in ci
    assert "--seeds 2" in main_job  # the quick start is judged by the mean of its seeds
