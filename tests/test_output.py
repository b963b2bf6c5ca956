"""Where a command's output goes: every default run folder is ignored by git (the evidence
folders the docs cite are not), and the progress printer says nothing when asked for quiet."""

import shutil
import subprocess

import pytest

from erg_jax import output

from paths import REPO as ROOT


def _ignored(path: str) -> bool:
    return subprocess.run(["git", "-C", str(ROOT), "check-ignore", "-q", path]).returncode == 0


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
def test_every_default_run_folder_is_ignored_and_no_evidence_folder_is():
    """.gitignore against output.RUN_FOLDERS, by git itself (a default folder missing from
    .gitignore, as results/guide/ and results/estimate/ were, fails here)."""
    for command in output.RUN_FOLDERS:
        folder = output.results_folder(command, "some-run")
        assert _ignored(f"{folder}/manifest.json"), f"{folder} (erg-jax {command}'s default) is not in .gitignore"
    for command in output.EVIDENCE_FOLDERS:
        folder = output.results_folder(command)
        assert not _ignored(f"{folder}/x.json"), f"{folder} holds what the docs cite: it must not be ignored"


def test_results_folders_and_the_printer(capsys):
    assert str(output.results_folder("sweep", "exp1-kappa")) == "results/sweeps/exp1-kappa"
    assert str(output.results_folder("study")) == "results/studies"
    with pytest.raises(KeyError, match="'replay': no default results folder"):
        output.results_folder("replay")
    output.printer()("a", 1)
    output.printer(quiet=True)("b")
    captured = capsys.readouterr()
    assert captured.err == "a 1\n" and captured.out == ""
