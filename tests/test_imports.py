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


def _runtime_edges(module: str) -> set[str]:
    """The project modules ``module`` imports when it is imported: module-level imports only
    (not those inside functions, nor ``TYPE_CHECKING`` blocks)."""
    out = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                visit(node.orelse)
            elif isinstance(node, (ast.If, ast.Try)):
                visit(node.body + getattr(node, "orelse", []) + getattr(node, "finalbody", []))
            elif isinstance(node, ast.Import):
                out.update(alias.name for alias in node.names if alias.name in SOURCES)
            elif isinstance(node, ast.ImportFrom):
                source = _resolve(module, node)
                for alias in node.names:
                    target = f"{source}.{alias.name}"
                    out.add(target if target in SOURCES else source)

    visit(SOURCES[module].body)
    return {m for m in out if m in SOURCES and m != module}


def import_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The cycles of a module graph, one per strongly connected component of two or more
    modules (Tarjan's algorithm), each as the sorted modules of its component."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            strong(v)
    return out


def test_the_cycle_finder_finds_a_circle_and_only_it():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert import_cycles(edges) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_the_library_has_no_import_circle():
    # a package's __init__ re-exports its submodules, which import their siblings directly
    library = {m: _runtime_edges(m) for m in SOURCES if _within(m, "delayjax")}
    assert not import_cycles(library), import_cycles(library)


_METHOD_NAMES = ("oracle", "memoryless", "dcac", "dtrpo", "dreamer", "extended", "latent",
                 "expected")  # fmt: skip


def method_name_comparisons(module: str, tree: ast.Module) -> list[str]:
    """``x == "latent"``, ``x != "oracle"``, ``x in ("dreamer", ...)`` in ``tree``: a comparison
    of a value with a string literal that names a method. Looking a name up in a table keyed
    by run labels (``"oracle" in finals``) is not one: it asks whether a row is there."""

    def literals(node: ast.expr) -> list[str]:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return [node.value]
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            return [v for e in node.elts for v in literals(e)]
        return []

    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            membership = all(isinstance(op, (ast.In, ast.NotIn)) for op in node.ops)
            if membership and not any(literals(side) for side in node.comparators):
                sides = []  # a key looked up in a container
            named = [v for side in sides for v in literals(side)]
            if any(v in _METHOD_NAMES for v in named):
                bad.append(f"{module}:{node.lineno}: {ast.unparse(node)}")
    return bad


def test_the_method_name_check_finds_each_form():
    source = ('a = m == "latent"\nb = "oracle" != m\nc = m in ("dcac", "x")\nd = m == "sac"\n'
              'e = "oracle" in rows\n')  # fmt: skip
    found = method_name_comparisons("x", ast.parse(source))
    assert [line.split(":")[1] for line in found] == ["1", "2", "3"]


def test_only_the_methods_module_compares_method_names_to_strings():
    """What a method is lives in ``delayjax.methods``; everything else asks its record."""
    bad = [
        line
        for module, tree in SOURCES.items()
        if module != "delayjax.methods"
        for line in method_name_comparisons(module, tree)
    ]
    assert not bad, bad


def test_importing_the_package_and_its_method_records_loads_no_jax():
    import subprocess
    import sys

    code = (
        "import sys, delayjax\n"
        "from delayjax import methods, options\n"
        "assert methods.get('expected').merges and options.BELIEFS\n"
        "print('jax' in sys.modules, 'delayjax.dreamer' in sys.modules)\n"
        "delayjax.Loop\n"
        "print('jax' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "True"]
