"""The README's Python example runs as written."""

from __future__ import annotations

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README shows a Python example"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})


def test_readme_documents_the_metrics_schema():
    from experiments import schema

    assert schema.markdown() in README.read_text(), "README's metrics table is out of date"
