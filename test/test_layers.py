"""The package's layers, read from its own import statements (module-level and deferred alike).

From the bottom: core (the model) < io (files, codecs, bags) < lockstep, parallel < diagnosis,
study < nodes < tools < commands < cli. A module may import its own layer or lower ones,
never a higher one; no two modules import each other, directly or round a loop; nothing
outside core/ touches a private (underscore) name of core/; and the ROS-free layers import no
rclpy when every one of their modules is loaded.
"""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "hiflpc_ros"
LAYERS = {"core": 0, "io": 1, "lockstep": 2, "parallel": 2, "diagnosis": 3, "study": 3,
          "nodes": 4, "tools": 5, "commands": 6, "cli": 7, "__init__": 8}
ROS_FREE = ("core", "io", "lockstep", "diagnosis")


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _layer(mod: str) -> int | None:
    parts = mod.split(".")
    if len(parts) == 1:
        return LAYERS["__init__"]
    return LAYERS.get(parts[1])


def _imports(mod: str, path: Path):
    """(imported module, names, line) of every import in a module, relative ones resolved."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, (), node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = tuple(a.name for a in node.names)
            if node.module is None or node.level and not node.module:
                for n in names:  # from . import x: x may be a module
                    yield f"{target}.{n}", (), node.lineno
            yield target, names, node.lineno


MODS = dict(_modules())


def _resolve(target: str) -> str | None:
    while target and target not in MODS:
        target = target.rpartition(".")[0]
    return target or None


def _graph():
    g = {}
    for mod, path in MODS.items():
        deps = set()
        for target, _, _ in _imports(mod, path):
            if target.startswith("hiflpc_ros") and (t := _resolve(target)) and t != mod:
                if not mod.startswith(t + ".") or t == "hiflpc_ros":  # a package's own parent
                    deps.add(t)
        g[mod] = deps
    return g


def test_every_module_has_a_layer():
    assert [m for m in MODS if _layer(m) is None] == []


def test_no_import_from_a_higher_layer():
    up = []
    for mod, path in MODS.items():
        for target, _, line in _imports(mod, path):
            t = _resolve(target) if target.startswith("hiflpc_ros") else None
            if t is None or t == "hiflpc_ros":
                continue
            if _layer(t) > _layer(mod):
                up.append(f"{path.relative_to(PKG.parent)}:{line} imports {t}")
    assert up == []


def test_no_import_loops():
    g = _graph()
    # package __init__ files re-export their modules: an edge into a package's own modules
    # from its __init__ is not a loop of the modules themselves
    state, loops = {}, []

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for d in sorted(g[m]):
            if d.startswith(m + ".") or m == "hiflpc_ros":
                continue
            if state.get(d) == 1:
                loops.append(stack[stack.index(d):] + [d])
            elif not state.get(d):
                visit(d, stack)
        stack.pop()
        state[m] = 2
    for m in sorted(g):
        if not state.get(m):
            visit(m, [])
    assert loops == []


def test_no_private_core_names_outside_core():
    bad = []
    for mod, path in MODS.items():
        if mod.startswith("hiflpc_ros.core"):
            continue
        for target, names, line in _imports(mod, path):
            if target.startswith("hiflpc_ros.core"):
                bad += [f"{path.name}:{line} {n}" for n in names if n.startswith("_")]
        src = path.read_text()
        for attr in ("sim._", "sensors._", "simulator._"):
            if attr in src:
                bad.append(f"{path.name}: '{attr}'")
    assert bad == []


def test_layering_test_sees_an_upward_import(tmp_path, monkeypatch):
    """The checks above are not vacuous: an upward import is reported."""
    fake = tmp_path / "hiflpc_ros" / "core"
    fake.mkdir(parents=True)
    (fake / "bad.py").write_text("from ..nodes import plant\n")
    found = list(_imports("hiflpc_ros.core.bad", fake / "bad.py"))
    assert ("hiflpc_ros.nodes", ("plant",), 1) in found
    assert _layer("hiflpc_ros.nodes.plant") > _layer("hiflpc_ros.core.bad")


@pytest.mark.parametrize("layer", ROS_FREE)
def test_ros_free_layers_import_no_rclpy(layer):
    code = (
        "import importlib, pkgutil, sys\n"
        f"import hiflpc_ros.{layer} as pkg\n"
        f"for m in pkgutil.walk_packages(pkg.__path__, 'hiflpc_ros.{layer}.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.'))\n"
        "assert not bad, bad\n"
        "print(len([m for m in sys.modules if m.startswith('hiflpc_ros.')]))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert int(res.stdout.split()[-1]) >= 3  # modules were really loaded
