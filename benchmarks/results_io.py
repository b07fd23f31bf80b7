"""Reads benchmark results for the report scripts: pytest-benchmark ``--benchmark-json`` files
and the ``DELAYJAX_BENCH_JSONL`` stream of ``benchmarks/conftest.py`` (one entry per line)."""

from __future__ import annotations

import json


def load(paths: list[str]) -> tuple[list[dict], dict]:
    """The benchmark entries of every file (later entries win on equal name and batch) and a header
    (machine, commit, date) from the first JSON file, empty for streams."""
    benches, header = {}, {}
    for path in paths:
        with open(path) as f:
            text = f.read()
        if path.endswith(".jsonl"):
            entries = [json.loads(line) for line in text.splitlines() if line.strip()]
        else:
            data = json.loads(text)
            header = header or data
            entries = data["benchmarks"]
        # one benchmark name may be run at several batch sizes (DELAYJAX_BENCH_NUM_ENVS)
        benches.update({(b["fullname"], b["extra_info"].get("num_envs")): b for b in entries})
    return list(benches.values()), header


def header_line(header: dict, benches: list[dict]) -> str:
    """One line naming the machine (or the streamed device), commit and date."""
    machine = header.get("machine_info", {})
    devices = sorted({b["device"] for b in benches if "device" in b})
    where = ", ".join(devices) or (
        f"{machine.get('node', '?')}, {machine.get('cpu', {}).get('brand_raw', '?')}"
    )
    commit = header.get("commit_info", {}).get("id", "?")[:7]
    when = header.get("datetime") or max((b.get("datetime", "?") for b in benches), default="?")
    return f"Machine: {where}; commit {commit}; {when}"


def print_table(paths: list[str], rows) -> None:
    """Prints the header line of ``paths``' results, a blank line and ``rows(benches)``, the
    table's lines."""
    benches, header = load(paths)
    print(header_line(header, benches))
    print()
    print("\n".join(rows(benches)))
