"""Atomic writes: a result appears complete or not at all."""

import os
import stat

import pytest

from erg_jax import files


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = files.write_text(tmp_path / "a.json", "old")
    with pytest.raises(RuntimeError):
        def broken(fh):
            fh.write(b"half")
            raise RuntimeError("disk full")
        files.write_with(path, broken)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    files.write_json(path, {"x": 1})
    assert path.read_text() == '{\n  "x": 1\n}\n'
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~_umask()


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_a_folder_is_replaced_whole_or_not_at_all(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(KeyError):
        with files.replace_folder(out) as tmp:
            (tmp / "new.txt").write_text("new")
            raise KeyError("interrupted")
    assert sorted(p.name for p in out.iterdir()) == ["old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no temporary left behind
    with files.replace_folder(out) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o777 & ~_umask()


def test_a_toml_file_is_read_with_a_named_error(tmp_path):
    """The one TOML read: invalid TOML and a missing file are ConfigErrors naming the file."""
    from erg_jax.errors import ConfigError

    path = tmp_path / "x.toml"
    path.write_text("a = 1\n")
    assert files.read_toml(path) == ({"a": 1}, "a = 1\n")
    path.write_text("a = \n")
    with pytest.raises(ConfigError, match=rf"^{path}: <file> = '{path}': is not valid TOML: "):
        files.read_toml(path)
    with pytest.raises(ConfigError, match=r"^--ranges = '.*nope.toml': must be an existing TOML file of ranges$"):
        files.read_toml(tmp_path / "nope.toml", "TOML file of ranges", "--ranges")
