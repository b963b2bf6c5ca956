"""Where a command's output goes: its default results folder, and its progress messages.

Every command that writes a results folder names it by :func:`results_folder` unless the
user gives ``--out``: ``results/<folder of the command>/<name>``, the folders listed in
:data:`RUN_FOLDERS` (run outputs, ignored by git: ``.gitignore`` lists each, a test checks
it) and :data:`EVIDENCE_FOLDERS` (measurements the documentation cites, kept in the
repository). Messages about a run's progress go through :func:`printer`, silent when the
caller asks for quiet.
"""

from __future__ import annotations

import pathlib
import sys
from collections.abc import Callable

__all__ = ["RESULTS", "RUN_FOLDERS", "EVIDENCE_FOLDERS", "results_folder", "printer"]

#: the folder every default results folder is in (relative to the working directory)
RESULTS = pathlib.Path("results")

#: command → the folder of ``results/`` its runs go to by default (run outputs: not tracked)
RUN_FOLDERS = {
    "run": "runs",
    "sweep": "sweeps",
    "falsify": "falsify",
    "estimate": "estimate",
    "tune": "tune",
    "guide": "guide",
    "drive": "drive",
}
#: command → the folder of ``results/`` its measurements go to by default (tracked: the docs cite them)
EVIDENCE_FOLDERS = {
    "bench": "bench",
    "study": "studies",
}


def results_folder(command: str, name: str | None = None) -> pathlib.Path:
    """``results/<folder of command>[/<name>]``: the default ``--out`` of ``command``
    (a key of :data:`RUN_FOLDERS` or :data:`EVIDENCE_FOLDERS`)."""
    folders = {**RUN_FOLDERS, **EVIDENCE_FOLDERS}
    if command not in folders:
        raise KeyError(f"{command!r}: no default results folder; commands with one: {sorted(folders)}")
    folder = RESULTS / folders[command]
    return folder if name is None else folder / name


def printer(quiet: bool = False, stream=None) -> Callable[..., None]:
    """``say(*parts)``: print a progress message to ``stream`` (default: standard error, so
    that a command's own result on standard output stays clean), flushed at once; does
    nothing when ``quiet``."""
    if quiet:
        return lambda *parts: None

    def say(*parts) -> None:
        print(*parts, file=sys.stderr if stream is None else stream, flush=True)

    return say
