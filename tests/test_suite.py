"""The suite's own rule for its marks: a test that starts a child process (``subprocess.run``,
``Popen`` and the like) is marked ``subprocess``, so ``-m "not subprocess"`` leaves them all
out. Read from the source, as tests/test_layers.py reads imports."""

import ast
import pathlib

TESTS = pathlib.Path(__file__).resolve().parent
STARTERS = {"run", "Popen", "call", "check_call", "check_output"}


def unmarked_starters(source: str) -> list[str]:
    """The test functions of ``source`` that call ``subprocess.<starter>`` without the
    ``pytest.mark.subprocess`` decorator."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.FunctionDef) and node.name.startswith("test_")):
            continue
        starts = any(isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute) and c.func.attr in STARTERS
                     and isinstance(c.func.value, ast.Name) and c.func.value.id == "subprocess"
                     for c in ast.walk(node))
        marked = any(isinstance(d, ast.Attribute) and d.attr == "subprocess" and ast.unparse(d) == "pytest.mark.subprocess"
                     for d in node.decorator_list)
        if starts and not marked:
            found.append(node.name)
    return found


def test_every_test_that_starts_a_process_is_marked_subprocess():
    offenders = {p.name: unmarked_starters(p.read_text()) for p in sorted(TESTS.rglob("test_*.py"))}
    assert not {k: v for k, v in offenders.items() if v}, offenders
    assert sum("pytest.mark.subprocess" in p.read_text() for p in TESTS.rglob("test_*.py")) >= 5


def test_the_rule_finds_a_planted_unmarked_test():
    planted = ("import subprocess, sys, pytest\n\n"
               "def test_child():\n    subprocess.run([sys.executable, '-c', 'pass'])\n\n"
               "@pytest.mark.subprocess\ndef test_marked():\n    subprocess.Popen(['true']).wait()\n\n"
               "def test_patched(monkeypatch):\n    monkeypatch.setattr(subprocess, 'run', None)\n")
    assert unmarked_starters(planted) == ["test_child"]
