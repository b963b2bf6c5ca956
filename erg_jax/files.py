"""The files erg_jax reads and writes: TOML read with a named error, and atomic writes (a
file or a folder appears complete or not at all).

Every TOML file erg_jax reads (configs, sweep files, tuning problems, tuned controllers,
ranges) is parsed by :func:`parse_toml` (or read by :func:`read_toml`): invalid TOML is a
:class:`~erg_jax.errors.ConfigError` naming the file and what the parser found.

Every result erg_jax writes goes through these, so an interrupted run never
leaves a half-written file where a complete one is expected. A file is
written next to its destination under a hidden temporary name, flushed to
disk and renamed over the destination (``os.replace`` is atomic on one file
system); a folder is filled under a hidden temporary name beside it and
renamed into place, replacing an existing one.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable, Iterator
from typing import IO

__all__ = ["parse_toml", "read_toml", "write_bytes", "write_text", "write_json", "write_with", "replace_folder", "jsonable"]


def parse_toml(text: str, source: str | None = None) -> dict:
    """The table of TOML ``text`` read from ``source`` (a file name, for the message); invalid
    TOML raises :class:`~erg_jax.errors.ConfigError` naming the file and the parser's finding."""
    import tomllib

    from erg_jax.errors import ConfigError

    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("<file>", source, f"is not valid TOML: {e}", source) from None


def read_toml(path, what: str = "TOML file", key: str = "FILE") -> tuple[dict, str]:
    """(table, text) of the TOML file ``path``; a missing file is a ConfigError of ``key``
    (the argument that named it) saying it must be an existing ``what``."""
    from erg_jax.errors import ConfigError

    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError(key, str(path), f"must be an existing {what}")
    text = path.read_text()
    return parse_toml(text, str(path)), text


def write_with(path, write: Callable[[IO[bytes]], None]) -> pathlib.Path:
    """Write ``path`` atomically: ``write(fh)`` fills a binary file handle."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; the result is an ordinary file
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def write_bytes(path, data: bytes) -> pathlib.Path:
    return write_with(path, lambda fh: fh.write(data))


def write_text(path, text: str) -> pathlib.Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path, obj, **kw) -> pathlib.Path:
    """``obj`` as indented JSON (``kw`` as for :func:`json.dumps`), with a final newline."""
    kw.setdefault("indent", 2)
    return write_text(path, json.dumps(obj, **kw) + "\n")


@contextlib.contextmanager
def replace_folder(path) -> Iterator[pathlib.Path]:
    """``with replace_folder(out) as tmp:`` fill ``tmp``; on success it replaces ``out``
    (an existing folder is removed only then), on any error it is removed and
    ``out`` is left as it was."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; the result is an ordinary folder
    try:
        yield tmp
        if path.exists():
            old = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
            os.replace(path, old / path.name)  # move aside first: the rename below cannot replace a folder
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def jsonable(x):
    """``x`` as its JSON file reads back: dicts and lists of plain values (numpy arrays, scalars and
    tuples converted; a non-finite float as None; anything else by its str)."""
    import json

    import numpy as np

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(w) for k, w in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(w) for w in v]
        if isinstance(v, np.ndarray):
            return plain(v.tolist())
        if isinstance(v, (np.floating, float)):
            return None if not np.isfinite(v) else float(v)
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.bool_):
            return bool(v)
        return v

    return json.loads(json.dumps(plain(x), default=str))
