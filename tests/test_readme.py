"""The README is a front door that works: its commands run as written, its links resolve, it stays short.

The workflow test runs the README's code blocks in a temporary copy of ``configs/`` and ``sweeps/``
(the package from this checkout, the suite's compilation cache shared through
``JAX_COMPILATION_CACHE_DIR``, XLA at its default level as a user runs it):

- the first command's ``erg-jax`` part (sweep, viz, report: the main job), after its set-up part
  (``python3 -m venv``, ``pip install``), which needs the network and is what CI's fresh clone runs;
- the workflow's steps 2 (report), 5 (the ``Controller`` block) and 6 (``franka --dry-run``), each
  block exactly as written, ``erg-jax`` run as ``python -m erg_jax``;
- not steps 1 and 3, whose commands are the first command's sweep and viz again (step 3 with
  ``--worst 3``): they cost about 40 CPU-seconds more and test nothing the first command did not;
- not ``rerun`` (the viewer, a GUI) and not step 4's ``erg-jax tune``: the tune alone costs about
  70 CPU-seconds, over the suite's budget for this test. Its problem file is loaded and validated
  instead, and the ``tuned.toml`` that steps 5 and 6 read is the tune's base config's controller
  (``erg_jax.export_tuned``, as ``erg-jax export configs/exp6.toml`` writes it); ``tests/batch/search/test_tune.py`` and ``tests/app/test_cli_batch.py`` test
  the tuner itself.

The whole workflow, every step, took 146 CPU-seconds from an empty compilation cache on the 2-core
machine (2026-12-25, the machine shared); this test about 95.

The test command (the second block) is the suite itself: it is checked to be the line ``.ci/run``
runs. Planted to see these fail: a flag the CLI does not have in the first command (the sweep exits
2, named in the failure), a README of 262 lines and one with a 210-character line, a ``.ci/run``
whose install line differs from the README's (``pip install -q``), and a link to a missing page and
a missing heading (``test_the_link_check_can_fail``).
"""

from __future__ import annotations

import pathlib
import re
import shlex
import shutil
import subprocess
import sys

import pytest

from paths import REPO

README = REPO / "README.md"


def blocks(text: str, section: str | None = None) -> list[tuple[str, str]]:
    """The fenced code blocks ``(language, body)`` of ``text``, of one ``## section`` if named."""
    if section is not None:
        parts = re.split(r"^## ", text, flags=re.M)
        text = next(p for p in parts if p.startswith(section))
    return re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.M | re.S)


def erg_jax_argv(line: str) -> list[str]:
    """``erg-jax ARGS`` (or ``.venv/bin/erg-jax ARGS``) as this interpreter's ``python -m erg_jax ARGS``."""
    words = shlex.split(line)
    assert words[0] in ("erg-jax", ".venv/bin/erg-jax"), line
    return [sys.executable, "-m", "erg_jax", *words[1:]]


def run(argv: list[str], cwd: pathlib.Path, env: dict) -> str:
    r = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{' '.join(argv)} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout + r.stderr


@pytest.fixture
def workspace(tmp_path, default_opt_env) -> tuple[pathlib.Path, dict]:
    """A folder with the repository's configs/ and sweeps/, where the README's relative paths resolve."""
    root = tmp_path
    for name in ("configs", "sweeps"):
        shutil.copytree(REPO / name, root / name)
    return root, dict(default_opt_env)


@pytest.mark.subprocess
def test_the_readme_workflow_runs_as_written(workspace):
    root, env = workspace
    text = README.read_text()
    setup = blocks(text, "Set up")
    first = setup[0][1].strip()
    commands = first.split(" && ")
    assert commands[:2] == ["python3 -m venv .venv", ".venv/bin/pip install -e ."], commands
    for command in commands[2:]:
        run(erg_jax_argv(command), root, env)
    out = root / "results" / "quickstart"
    for name in ("report.md", "report.html", "safety_performance.png", "summary.json", "metrics.parquet"):
        assert (out / name).is_file(), name
    assert list((out / "viz").glob("*.rrd")), "the first command writes the worst rollout's recording"
    assert "viz/" in (out / "report.html").read_text(), "the report links the recording"

    steps = blocks(text, "The workflow")
    ran = []
    for lang, body in steps:
        if lang == "python":
            ran.append(run([sys.executable, "-c", body], root, env))
            continue
        assert lang == "bash", lang
        for line in body.strip().splitlines():
            words = shlex.split(line)
            if words[0] == "rerun":  # the viewer: a GUI
                continue
            if words[:2] in (["erg-jax", "sweep"], ["erg-jax", "viz"]):
                assert " ".join(words[2:4]) in first, f"{line!r} is not the first command's (see the docstring)"
                continue  # the first command's, run above
            if words[:2] == ["erg-jax", "tune"]:
                from erg_jax.batch.search import problem

                problem.load(root / words[2])  # checked, not run (see the module docstring)
                import erg_jax

                dest = root / words[words.index("--out") + 1] / "tuned.toml"
                erg_jax.export_tuned(erg_jax.load_config(root / "configs" / "exp6.toml").controller, dest)
                continue
            ran.append(run(erg_jax_argv(line), root, env))
    assert "applied reference" in ran[-2], "the Controller block printed its result"
    assert "SIMULATED Panda" in ran[-1] and "completed" in ran[-1], ran[-1][-2000:]


def test_the_test_command_is_what_ci_runs():
    command = blocks(README.read_text(), "Set up")[1][1].strip()
    assert command == "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/python -m pytest -q"
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert command in ci, \
        f".ci/run does not run the README's test command {command!r}"


def test_the_readme_is_short():
    lines = README.read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines (at most ~250)"
    inside, long = False, []
    for i, line in enumerate(lines, 1):
        if line.startswith("```"):
            inside = not inside
        elif not inside and not line.startswith("|") and len(line) > 200:
            long.append(i)
    assert not long, f"README.md lines over 200 characters outside tables and code: {long}"


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces as hyphens."""
    s = re.sub(r"[`*_]", "", heading.strip().lower())
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def test_every_link_of_the_readme_and_the_docs_resolves():
    pages = [README, REPO / "CHANGELOG.md", *sorted((REPO / "docs").glob("*.md"))]
    anchors = {}
    broken = []
    for page in pages:
        text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.M | re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue  # a web address
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                broken.append(f"{page.relative_to(REPO)}: {target} (no such file)")
                continue
            if anchor:
                if dest not in anchors:
                    anchors[dest] = {slug(h) for h in re.findall(r"^#+ (.*)$", dest.read_text(), flags=re.M)}
                if anchor not in anchors[dest]:
                    broken.append(f"{page.relative_to(REPO)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


def test_the_link_check_can_fail(tmp_path, monkeypatch):
    """A page linking a missing page and a missing heading is caught (the check above, on a planted page)."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("[a](docs/missing.md) [b](#nowhere)\n# Here\n")
    (tmp_path / "CHANGELOG.md").write_text("")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "README", tmp_path / "README.md")
    with pytest.raises(AssertionError, match="missing.md.*\n.*nowhere"):
        test_every_link_of_the_readme_and_the_docs_resolves()
