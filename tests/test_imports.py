"""The layering of the package, read from every module's imports with ``ast`` (nothing is
imported): the agent families are peers over the training layer, the library never reaches
into the experiments, and no private name crosses a module."""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("delayjax", "experiments", "benchmarks")


def _module(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _sources() -> dict[str, ast.Module]:
    return {
        _module(path): ast.parse(path.read_text(), str(path))
        for package in PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
    }


SOURCES = _sources()


def _resolve(module: str, node: ast.ImportFrom) -> str:
    """The absolute module of ``from ... import``, relative levels resolved."""
    if not node.level:
        return node.module or ""
    is_package = (ROOT / module.replace(".", "/") / "__init__.py").exists()
    base = module.split(".")[: len(module.split(".")) - node.level + is_package]
    return ".".join(base + ([node.module] if node.module else []))


def imports(module: str) -> list[tuple[str, str | None]]:
    """``(module, name)`` for every import of ``module``, including those inside functions and
    ``TYPE_CHECKING`` blocks (``name`` is ``None`` for ``import x``)."""
    out: list[tuple[str, str | None]] = []
    for node in ast.walk(SOURCES[module]):
        if isinstance(node, ast.Import):
            out += [(alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(module, node)
            out += [(source, alias.name) for alias in node.names]
    return out


def _targets(module: str) -> set[str]:
    """Every module ``module`` imports, ``from a import b`` counting as ``a`` and ``a.b``."""
    return {m for source, name in imports(module) for m in (source, f"{source}.{name}")}


def _within(target: str, package: str) -> bool:
    return target == package or target.startswith(package + ".")


def test_the_sources_are_found_and_parsed():
    assert {"delayjax", "delayjax.training.loop", "delayjax.dreamer.delayed"} <= set(SOURCES)
    assert ("delayjax.training.state", "LoopConfig") in imports("delayjax.training.loop")
    assert len(SOURCES) > 80


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("delayjax.dreamer", "delayjax.baselines"),
        ("delayjax.baselines", "delayjax.dreamer"),
        ("delayjax.training", "delayjax.dreamer"),
        ("delayjax.training", "delayjax.baselines"),
        ("delayjax", "experiments"),
        ("delayjax", "benchmarks"),
        ("delayjax", "tests"),
        ("experiments", "benchmarks"),
    ],
)
def test_no_import_runs_against_the_layers(package, forbidden):
    bad = sorted(
        f"{module} imports {target}"
        for module in SOURCES
        if _within(module, package)
        for target in _targets(module)
        if _within(target, forbidden)
    )
    assert not bad, bad


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_crossings(module: str, tree: ast.Module) -> list[str]:
    """``from m import _x``, and ``m._x`` on a name bound to a project module ``m``, in
    ``tree`` (the source of ``module``). A private module (``delayjax._checks``) is the
    package's own, so importing it is fine."""
    bad, aliases = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            source = _resolve(module, node)
            for alias in node.names:
                target = f"{source}.{alias.name}"
                ours = source.split(".")[0] in PACKAGES
                if ours and _private(alias.name) and target not in SOURCES:
                    bad.append(f"{module}: from {source} import {alias.name}")
                if target in SOURCES:
                    aliases[alias.asname or alias.name] = target
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname and alias.name in SOURCES:
                    aliases[alias.asname] = alias.name
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and _private(node.attr)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
        ):
            bad.append(f"{module}: {node.value.id}.{node.attr} ({aliases[node.value.id]})")
    return bad


def test_no_private_name_crosses_a_module():
    bad = [line for module, tree in SOURCES.items() for line in private_crossings(module, tree)]
    assert not bad, bad


def test_the_private_name_check_finds_both_forms():
    source = (
        "from delayjax.training import loop\n"
        "from delayjax.training.loop import _hidden, Loop\n"
        "from delayjax._checks import positive_int\n"
        "x = loop._secret + loop.Loop\n"
    )
    found = private_crossings("delayjax.example", ast.parse(source))
    assert found == [
        "delayjax.example: from delayjax.training.loop import _hidden",
        "delayjax.example: loop._secret (delayjax.training.loop)",
    ]


def _path(module: str) -> pathlib.Path:
    base = ROOT / module.replace(".", "/")
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


def test_no_source_file_is_over_about_500_lines():
    lines = {m: len(_path(m).read_text().splitlines()) for m in SOURCES}
    assert min(lines.values()) >= 0 and max(lines.values()) > 100
    long = {m: n for m, n in lines.items() if n > 520}
    assert not long, long
