"""The package's layers: data flows one way, and a lower layer never imports a higher one.

Read from the source (every ``import`` and ``from ... import``, also those inside
functions), not from what happens to be imported at run time.
"""

import ast
import pathlib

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
BASE = {"errors", "files", "fields", "provenance"}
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


def test_every_module_is_listed_in_the_package_docstring():
    import erg_jax

    missing = []
    for name, path in _modules():
        parts = name.split(".")
        if name in ("erg_jax", "erg_jax.__main__"):
            continue
        if path.name == "__init__.py":  # a subpackage: named as erg_jax.law
            wanted = f"``{name}``"
        else:
            wanted = f"``{parts[-1]}``"
        if wanted not in erg_jax.__doc__:
            missing.append(name)
    assert not missing, f"modules not described in erg_jax/__init__.py: {missing}"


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
    assert not missing, f"commands not in erg_jax/app/cli.py's docstring: {missing}"


def test_the_public_api_resolves_without_starting_jax():
    import subprocess
    import sys

    code = ("import sys, erg_jax; assert 'jax' not in sys.modules, 'import erg_jax imported jax'; "
            "names = erg_jax.__all__; [getattr(erg_jax, n) for n in names]; "
            "assert callable(erg_jax.Controller.from_file) and callable(erg_jax.evaluate); print(len(names))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
