"""Markdown tables of ``benchmarks/profile_loop.py``'s JSONs: the rates of each method's whole
loop, its device time per loop scope, and the top ops of each.

    python benchmarks/report_loop_profile.py loop-oracle.json loop-expected-K2.json
"""

from __future__ import annotations

import json
import pathlib
import sys

from delayjax import methods

#: The official code's whole loop on an H100 (docs/design.md §9).
OFFICIAL = (21.7, 43.4)


def label(result: dict) -> str:
    args = result["args"]
    if not methods.get(args["method"]).merges:
        return args["method"]
    return f"{args['method']} K={args['K']} ({args['model']})"


def rates_table(results: list[dict]) -> list[str]:
    lines = [
        "| method | updates / s | policy steps / s | chunk (s) | compile (s) | device |",
        "|---|---:|---:|---:|---:|---|",
        f"| official DreamerV3 (H100) | {OFFICIAL[0]} | {OFFICIAL[1]} | - | - | H100 |",
    ]
    for r in results:
        chunk = sorted(r["chunk_s"])[len(r["chunk_s"]) // 2]
        lines.append(
            f"| {label(r)} | {r['updates_per_s']:.1f} | {r['policy_steps_per_s']:.1f} "
            f"| {chunk:.2f} | {r['compile_s']:.0f} | {r['device']} |"
        )
    return lines


def scope_table(results: list[dict]) -> list[str]:
    traced = [r for r in results if "scopes" in r]
    scopes = sorted({s for r in traced for s in r["scopes"]})
    lines = [
        "| method | " + " | ".join(scopes) + " | device total |",
        "|---|" + "---:|" * (len(scopes) + 1),
    ]
    for r in traced:
        total = r["device_us"] or 1.0
        cells = [f"{r['scopes'].get(s, 0.0) / 1e3:.0f} ms ({r['scopes'].get(s, 0.0) / total:.0%})"
                 for s in scopes]  # fmt: skip
        lines.append(f"| {label(r)} | " + " | ".join(cells) + f" | {total / 1e3:.0f} ms |")
    return lines


def top_table(result: dict, n: int = 15) -> list[str]:
    lines = ["| op | scope | ms | calls | share |", "|---|---|---:|---:|---:|"]
    for op in result.get("top", [])[:n]:
        lines.append(f"| `{op['op']}` | {op['scope']} | {op['us'] / 1e3:.1f} | {op['calls']:,} "
                     f"| {op['share']:.1%} |")  # fmt: skip
    return lines


def main(argv: list[str] | None = None) -> int:
    paths = sys.argv[1:] if argv is None else argv
    if not paths:
        print("usage: report_loop_profile.py RESULT.json ...", file=sys.stderr)
        return 2
    results = [json.loads(pathlib.Path(p).read_text()) for p in paths]
    out = ["### Rates", "", *rates_table(results), ""]
    if any("scopes" in r for r in results):
        out += ["### Device time per loop scope (one traced chunk)", "", *scope_table(results), ""]
    for r in results:
        if r.get("top"):
            out += [f"### Top ops: {label(r)}", "", *top_table(r), ""]
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
