"""The package's layout: one installed package, layers that import only the layers below
them, and no import cycle between modules (function-level imports included)."""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Bottom to top: a module may import its own layer and the layers before it, never after.
LAYERS = (
    ("domain", ("dcuav.common.domain",)),
    ("net", ("dcuav.common.net",)),
    ("uav", ("dcuav.uav",)),
    ("gcu", ("dcuav.gcu",)),
    ("recording", ("dcuav.common.recording",)),
    ("runtime", ("dcuav.common.runtime",)),
    ("commands", ("dcuav.common.cli", "dcuav.common.bench")),
    ("api", ("dcuav",)),
)


def _layer(module: str) -> int:
    """The index in LAYERS of the longest prefix that names `module`'s layer."""
    best, found = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, found = len(prefix), i
    assert found is not None, f"{module} belongs to no layer"
    return found


def _modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file."""
    found = {"dcuav": ROOT / "__init__.py"}
    for top in ("common", "gcu", "uav", "scenarios"):
        for path in (ROOT / top).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(("dcuav", *parts))] = path
    return found


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that `path` imports anywhere (top level or in a function)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name.startswith("dcuav"):
                out.add(name)
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: _imports(p, modules) - {m} for m, p in modules.items()}


def test_every_import_goes_down_the_layers():
    wrong = [
        f"{m} ({LAYERS[_layer(m)][0]}) imports {dep} ({LAYERS[_layer(dep)][0]})"
        for m, deps in _graph().items()
        for dep in deps
        if _layer(dep) > _layer(m) and not m.startswith(dep + ".")  # a package's own parent
    ]
    assert not wrong, "\n".join(sorted(wrong))


def test_no_import_cycle():
    graph = _graph()
    # A package's __init__ is imported by its children whether or not they name it: only
    # the edges the code writes count, and a parent package imports none of its children.
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for dep in sorted(graph[m]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep) :] + [dep]))
            elif dep not in state:
                visit(dep, [*stack, dep])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


def test_the_layer_check_sees_a_wrong_import(tmp_path):
    """The checker itself: an upward import in a module is found (it can fail)."""
    modules = _modules()
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from dcuav.common.runtime.launch import run_multiprocess\n")
    deps = _imports(bad, modules)
    assert deps == {"dcuav.common.runtime.launch"}
    assert _layer("dcuav.common.runtime.launch") > _layer("dcuav.common.domain.model")


def test_the_old_top_level_names_are_not_importable(tmp_path):
    """Installed, dcuav is the only top-level name: `common`, `uav`, `gcu` and `scenarios`
    do not import outside the repository, `dcuav.common` and the console script do."""
    code = (
        "import importlib.util as u, dcuav.common.cli\n"
        "print([n for n in ('common', 'uav', 'gcu', 'scenarios') if u.find_spec(n)])\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.slow
def test_the_wheel_holds_one_top_level_package(tmp_path):
    """The wheel built from pyproject.toml installs `dcuav` (with the scenarios) and nothing
    else at the top of site-packages."""
    hook = f"from setuptools import build_meta; print(build_meta.build_wheel({str(tmp_path)!r}))"
    proc = subprocess.run(
        [sys.executable, "-c", hook], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = tmp_path.glob("dcuav-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
    tops = {n.split("/", 1)[0] for n in names}
    assert tops == {
        "dcuav",
        wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info",
    }
    assert "dcuav/__init__.py" in names and "dcuav/common/domain/model.py" in names
    assert "dcuav/scenarios/case2.toml" in names
    assert not [n for n in names if n.startswith(("dcuav/tests/", "dcuav/docs/"))]
