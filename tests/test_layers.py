"""The package's layers: data flows one way, and a lower layer never imports a higher one.

Read from the source (every ``import`` and ``from ... import``, also those inside
functions), not from what happens to be imported at run time.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent / "erg_jax"

#: layer → the layers it may import (besides itself)
ALLOWED = {
    "base": set(),
    "law": {"base"},
    "sim": {"base", "law"},
    "config": {"base", "law", "sim"},
    "batch": {"base", "law", "sim", "config", "deploy"},  # tune exports its choice as a tuned file
    "deploy": {"base", "law"},  # a robot integration needs the law only, not the config or the simulator
    "app": {"base", "law", "sim", "config", "batch", "deploy"},
}
BASE = {"errors", "files", "fields", "memo", "output", "provenance", "runtime"}
SUBPACKAGES = {"law", "sim", "config", "batch", "deploy", "app"}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "erg_jax" or len(parts) == 1 or parts[1] == "__main__":
        return None  # outside the package, or its entry points (the root re-exports lazily)
    if parts[1] in SUBPACKAGES:
        return parts[1]
    if parts[1] in BASE:
        return "base"
    raise AssertionError(f"{module}: not in any layer; add it to a subpackage or to BASE in this test")


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        name = ".".join(rel.parts)
        if name.endswith(".__init__"):
            name = name[: -len(".__init__")]
        yield name, path


def _imports(name: str, path: pathlib.Path):
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield node.lineno, mod
            for a in node.names:  # `from erg_jax import sim` names a subpackage
                yield node.lineno, f"{mod}.{a.name}"


def test_every_module_has_a_layer():
    names = [n for n, _ in _modules() if n not in ("erg_jax", "erg_jax.__main__")]
    assert {_layer(n) for n in names} <= set(ALLOWED)
    for sub in SUBPACKAGES:
        assert (ROOT / sub / "__init__.py").is_file(), sub


def test_lower_layers_never_import_higher_ones():
    bad = []
    for name, path in _modules():
        own = _layer(name)
        if own is None:
            continue
        for line, mod in _imports(name, path):
            try:
                other = _layer(mod)
            except AssertionError:
                continue  # `from erg_jax.x import Name` also yields "erg_jax.x.Name"
            if other is not None and other != own and other not in ALLOWED[own]:
                bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {own} imports {mod} ({other})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_the_check_catches_an_upward_import(tmp_path):
    """The reader itself: an upward import written into a module is found."""
    path = tmp_path / "dsm.py"
    path.write_text("def f():\n    from erg_jax.batch import sweep\n    from ..app import cli\n")
    found = list(_imports("erg_jax.law.dsm", path))
    assert (2, "erg_jax.batch.sweep") in found and (3, "erg_jax.app.cli") in found
    assert _layer("erg_jax.batch.sweep") not in ALLOWED["law"] | {"law"}


def _graph(sources: dict[str, pathlib.Path]) -> dict[str, set[str]]:
    """module → the package modules it imports (at module level or inside functions)."""
    return {name: {m for _, m in _imports(name, path) if m in sources and m != name} for name, path in sources.items()}


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles: strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _private_uses(name: str, path: pathlib.Path, modules: set[str]) -> list[str]:
    """Another package module's ``_private`` names used by module ``name``: ``from m import _x``
    and ``alias._x`` where ``alias`` names a package module (``from erg_jax.a import m``,
    ``import erg_jax.a.m as m``)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    aliases, bad = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                base = package.split(".")
                mod = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
            if not mod.startswith("erg_jax"):
                continue
            for a in node.names:
                if f"{mod}.{a.name}" in modules:
                    aliases[a.asname or a.name] = f"{mod}.{a.name}"
                elif a.name.startswith("_") and not a.name.startswith("__") and mod != name:
                    bad.append(f"{path.name}:{node.lineno}: from {mod} import {a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name in modules and a.asname:
                    aliases[a.asname] = a.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__") and aliases[node.value.id] != name):
            bad.append(f"{path.name}:{node.lineno}: {aliases[node.value.id]}.{node.attr}")
    return bad


def test_no_import_circle_inside_the_package():
    circles = _circles(_graph(dict(_modules())))
    assert not circles, "import circles (each module imports, directly or not, the others):\n" + "\n".join(
        " <-> ".join(c) for c in circles)


def test_no_module_uses_another_modules_private_name():
    sources = dict(_modules())
    bad = [b for name, path in sources.items() for b in _private_uses(name, path, set(sources))]
    assert not bad, "private names used across modules (make the seam public or remove it):\n" + "\n".join(bad)


def test_the_checks_catch_a_planted_circle_and_a_planted_private(tmp_path):
    """The readers themselves: a circle of two modules inside a layer, and a private name
    imported from another module or read through its module alias, are found."""
    (tmp_path / "a.py").write_text("from erg_jax.batch import b\n")
    (tmp_path / "b.py").write_text("def f():\n    from erg_jax.batch import a\n")
    (tmp_path / "c.py").write_text("from erg_jax.batch import b\n")
    planted = {f"erg_jax.batch.{m}": tmp_path / f"{m}.py" for m in "abc"}
    assert _circles(_graph(planted)) == [["erg_jax.batch.a", "erg_jax.batch.b"]]
    (tmp_path / "d.py").write_text("from erg_jax.batch.sweep import _Progress\nfrom erg_jax.batch.search import tune\n"
                                   "def f():\n    return tune._scores, tune.run, _own\n")
    found = _private_uses("erg_jax.batch.d", tmp_path / "d.py", {"erg_jax.batch.search.tune", "erg_jax.batch.d"})
    assert found == ["d.py:1: from erg_jax.batch.sweep import _Progress", "d.py:4: erg_jax.batch.search.tune._scores"]


#: inside a layer, its floors from the bottom: a module may import modules of its own floor and of
#: those below it, never of a floor above. A floor is named by folders (``batch.adversary``: every
#: module in it) or single modules (``law.dsm``); a module belongs to the longest name that holds it.
FLOORS = {
    "law": [("law",), ("law.predict",), ("law.dsm", "law.governor")],
    "sim": [("sim",), ("sim.step",), ("sim.rollout", "sim.metrics")],
    "batch": [("batch",), ("batch.results",), ("batch.adversary", "batch.sweep"),
              ("batch.search", "batch.guide", "batch.replay")],
    "app": [("app",), ("app.bench",), ("app.cli",)],
}
#: the most modules one folder of the package may hold (its __init__ not counted)
MAX_MODULES = 12


def _floor(module: str) -> tuple[str, int] | None:
    """(layer, floor index) of a package module, by the longest floor name that holds it."""
    parts = module.split(".")
    if len(parts) < 3 or parts[1] not in FLOORS:
        return None
    rel = ".".join(parts[1:])
    best = None
    for i, names in enumerate(FLOORS[parts[1]]):
        for n in names:
            if (rel == n or rel.startswith(n + ".")) and (best is None or len(n) > len(best[0])):
                best = (n, i)
    return None if best is None else (parts[1], best[1])


def _floor_violations(sources) -> list[str]:
    bad = []
    for name, path in sources.items():
        own = _floor(name)
        if own is None:
            continue
        for line, mod in _imports(name, path):
            other = _floor(mod) if mod in sources else None
            if other is not None and other[0] == own[0] and other[1] > own[1]:
                bad.append(f"{path.name}:{line}: {name} (floor {own[1]}) imports {mod} (floor {other[1]})")
    return bad


def test_inside_a_layer_no_import_runs_up_a_floor():
    bad = _floor_violations(dict(_modules()))
    assert not bad, "imports up a floor:\n" + "\n".join(bad)


def test_every_module_of_a_layer_with_floors_is_on_one():
    lost = [n for n, _ in _modules() if n.split(".")[1:2] and n.split(".")[1] in FLOORS
            and n.count(".") >= 2 and _floor(n) is None]
    assert not lost, lost


def test_the_floor_check_catches_a_planted_upward_import(tmp_path):
    """The core of the batch layer importing the tuner (floor 0 -> 3), and the law's geometry
    importing the DSM, are found; the tuner importing the evaluator is not a violation."""
    (tmp_path / "evaluate.py").write_text("def f():\n    from erg_jax.batch.search import tune\n")
    (tmp_path / "geometry.py").write_text("from erg_jax.law import dsm\n")
    (tmp_path / "tune.py").write_text("from erg_jax.batch import evaluate\n")
    (tmp_path / "dsm.py").write_text("")
    planted = {f"erg_jax.{m}": tmp_path / f"{m.rsplit('.', 1)[1]}.py"
               for m in ("batch.evaluate", "law.geometry", "batch.search.tune", "law.dsm")}
    found = _floor_violations(planted)
    assert found == ["evaluate.py:2: erg_jax.batch.evaluate (floor 0) imports erg_jax.batch.search.tune (floor 3)",
                     "geometry.py:1: erg_jax.law.geometry (floor 0) imports erg_jax.law.dsm (floor 2)"], found


def test_no_folder_holds_more_than_a_dozen_modules():
    big = {}
    for folder in [ROOT, *(p for p in ROOT.rglob("*") if p.is_dir() and p.name != "__pycache__")]:
        n = len([p for p in folder.glob("*.py") if p.name != "__init__.py"])
        if n > MAX_MODULES:
            big[str(folder.relative_to(ROOT.parent))] = n
    assert not big, f"folders of more than {MAX_MODULES} modules (split them by role): {big}"


def test_every_module_is_described_in_its_folders_docstring():
    """Each subpackage's ``__init__`` says what the folder is for and names each of its modules
    and subfolders (the package's own docstring names the layers)."""
    import importlib

    missing = []
    for name, path in _modules():
        if name in ("erg_jax", "erg_jax.__main__"):
            continue
        parent = name.rsplit(".", 1)[0]
        doc = importlib.import_module(parent).__doc__ or ""
        leaf = name.rsplit(".", 1)[1]
        if f"``{leaf}``" not in doc and f"``{leaf}/``" not in doc:
            missing.append(name)
    assert not missing, f"modules not described in their folder's __init__ docstring: {missing}"


def test_every_command_is_listed_in_the_cli_docstring():
    from erg_jax.app import cli

    parser_commands = set()
    import argparse

    real = argparse.ArgumentParser.parse_args
    try:  # collect the sub-commands main() defines, without running one
        def capture(self, args=None, namespace=None):
            for action in self._actions:
                if isinstance(action, argparse._SubParsersAction):
                    parser_commands.update(action.choices)
            raise SystemExit(0)

        argparse.ArgumentParser.parse_args = capture
        try:
            cli.main([])
        except SystemExit:
            pass
    finally:
        argparse.ArgumentParser.parse_args = real
    assert parser_commands, "no sub-commands found"
    missing = [c for c in parser_commands if f"erg-jax {c}" not in cli.__doc__ and f"``{c}``" not in cli.__doc__]
    assert not missing, f"commands not in erg_jax/app/cli/__init__.py's docstring: {missing}"


@pytest.mark.subprocess
def test_the_public_api_resolves_without_starting_jax():
    import subprocess
    import sys

    code = ("import sys, erg_jax; assert 'jax' not in sys.modules, 'import erg_jax imported jax'; "
            "names = erg_jax.__all__; [getattr(erg_jax, n) for n in names]; "
            "assert callable(erg_jax.Controller.from_file) and callable(erg_jax.evaluate); print(len(names))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
