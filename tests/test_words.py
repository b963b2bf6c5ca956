"""Words for users: what a user reads speaks of the tool, never of how its work was organised.

Checked: README.md, CHANGELOG.md, docs/, configs/, sweeps/ (the sweep and problem files, their README
and the GPU scripts' comments) and every results/**/README.md, whole; and the comments and string
literals of erg_jax/ and tests/ (this file excepted: it spells the words it looks for). A hit is:

- an issue or pull-request number ("issue 12", "PR 3", or "#45": a # and one or two digits, so that a
  CSS colour such as #222 is not one): the reason for a piece of code or a figure belongs in the
  text itself, docs/architecture.md or CHANGELOG.md;
- a work-log word: "session", "lease", "was lent", "device time", "agent", "today", "yesterday",
  "this round", "round of work", "the layout before". The rule for "round": the word alone is
  allowed, because it is the tool's own term (a racing tuner's rounds, a CMA-ES generation, the
  interleaved rounds of a benchmark); only the phrases that date a piece of work are hits. Dates are
  allowed (a measured figure carries its date);
- a path outside the repository: "shared/", "/work/", ".library";
- a pointer to a README section by name (README "Speed") that is no heading of README.md: the
  measured detail lives in docs/, and a pointer should name the page.

In Python files only comments and string literals are read, and a string that is one bare word is
skipped (``scope="session"`` is pytest's API, not a work log). Planted to see it fail: each pattern
in a text (``test_the_check_finds_planted_words``), and a README line naming an issue, caught by
``test_what_users_read_has_no_work_log_words``.
"""

from __future__ import annotations

import io
import re
import tokenize

from paths import REPO

PATTERNS = {
    "an issue number": re.compile(r"\b(?:issues?|PR|pull request)s?\s*#?\d+|(?:^|[\s(])#\d{1,2}\b(?![;\w])", re.I),
    "a work-log word": re.compile(
        r"\bsessions?\b|\bleases?\b|\b(?:was|were) lent\b|\bdevice time\b|\bagents?\b|\btoday\b|\byesterday\b"
        r"|\bthis round\b|\bround of work\b|\bthe layout before\b", re.I),
    "a path outside the repository": re.compile(r"(?<![\w.-])shared/|/work/|\.library\b"),
}


#: a pointer into the README by section name (README "Speed"), and the README's sections
_README_SECTION = re.compile(r'README \\?"([^"\\]+)\\?"')


def readme_sections() -> set[str]:
    return {h.strip() for h in re.findall(r"^#+ (.*)$", (REPO / "README.md").read_text(), flags=re.M)}


def hits(text: str, sections: set[str] | None = None) -> list[tuple[int, str, str]]:
    """(line, kind, the matched words) of every hit in ``text``; ``sections``: the README's section
    names, against which a pointer like README "Speed" is checked (the guide's pages moved out of it)."""
    sections = readme_sections() if sections is None else sections
    out = []
    for i, line in enumerate(text.splitlines(), 1):
        for kind, pattern in PATTERNS.items():
            out += [(i, kind, m.group(0).strip()) for m in pattern.finditer(line)]
        out += [(i, "a README section that does not exist", m.group(0)) for m in _README_SECTION.finditer(line)
                if m.group(1) not in sections]
    return out


def python_prose(source: str) -> str:
    """The comments and string literals of a Python source, each at its own line number (the rest blanked)."""
    lines = [""] * (source.count("\n") + 2)
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT or tok.type == tokenize.STRING:
            if tok.type == tokenize.STRING and re.fullmatch(r"[rbuf]*(['\"]{1,3})\w+\1", tok.string, re.I):
                continue  # one bare word: an API name
            for k, part in enumerate(tok.string.splitlines()):
                lines[tok.start[0] - 1 + k] += " " + part
    return "\n".join(lines)


def user_files() -> list:
    files = [REPO / "README.md", REPO / "CHANGELOG.md", *(REPO / "docs").rglob("*.md"),
             *(REPO / "results").rglob("README.md")]
    for folder in ("configs", "sweeps"):
        files += [p for p in (REPO / folder).rglob("*") if p.is_file()]
    return sorted(files)


def code_files() -> list:
    return sorted(p for folder in ("erg_jax", "tests") for p in (REPO / folder).rglob("*.py")
                  if p.name != "test_words.py")


def report(files, read) -> list[str]:
    return [f"{p.relative_to(REPO)}:{line}: {kind}: {words!r}" for p in files for line, kind, words in hits(read(p))]


def test_what_users_read_has_no_work_log_words():
    found = report(user_files(), lambda p: p.read_text())
    assert not found, f"{len(found)} hits:\n" + "\n".join(found)


def test_the_package_and_tests_comments_have_no_work_log_words():
    found = report(code_files(), lambda p: python_prose(p.read_text()))
    assert not found, f"{len(found)} hits:\n" + "\n".join(found)


def test_the_check_finds_planted_words():
    planted = ("Measured in issue 44's layout.\nSee #45.\nThe session's GPU lease ran out.\nNo GPU was lent.\n"
               "The layout before this change.\nRead shared/paper/ and /work/main and .library/device.\n"
               "What this round of work did today.\n")
    kinds = [kind for _, kind, _ in hits(planted)]
    assert kinds.count("an issue number") == 2
    assert kinds.count("a work-log word") == 6
    assert kinds.count("a path outside the repository") == 3
    legit = ("A race adds people in rounds; two interleaved rounds of 200 updates.\nSee issues with the solver.\n"
             "The shared memory of a kernel; the results are shared by the workers.\nrelease the lock; silent.\n"
             "Measured 2026-12-24 on one H100.\ncolor: #222; background: #1f77b4\n")
    assert hits(legit) == []
    assert [k for _, k, _ in hits('see README "Speed" and README "Set up"', {"Set up"})] == \
        ["a README section that does not exist"]
    source = 'import pytest\n\n\n@pytest.fixture(scope="session")\ndef f(session):  # issue 7\n    return "a session"\n'
    assert [(line, words) for line, _, words in hits(python_prose(source))] == [(5, "issue 7"), (6, "session")]
