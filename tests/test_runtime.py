"""Process settings of the command line: the persistent compilation cache's folder and its off
switches (the user's cache folder by default; the suite's own for the commands it starts)."""

import json
import os
import subprocess
import sys

import pytest

from erg_jax import runtime

from paths import REPO as ROOT


def test_the_cache_folder_is_chosen_in_one_order():
    """--no-cache, then ERG_JAX_CACHE (off or a folder), then JAX's own JAX_COMPILATION_CACHE_DIR,
    then $XDG_CACHE_HOME or ~/.cache. (A reversed order, letting JAX's variable win over
    ERG_JAX_CACHE=off, would start the cache the user turned off.)"""
    home = os.path.expanduser("~")
    assert runtime.cache_folder({}) == runtime.pathlib.Path(home, ".cache", "erg_jax", "jax")
    assert str(runtime.cache_folder({"XDG_CACHE_HOME": "/x"})) == "/x/erg_jax/jax"
    assert str(runtime.cache_folder({"XDG_CACHE_HOME": "/x", "JAX_COMPILATION_CACHE_DIR": "/j"})) == "/j"
    assert str(runtime.cache_folder({"ERG_JAX_CACHE": "/e", "JAX_COMPILATION_CACHE_DIR": "/j"})) == "/e"
    for env in ({"ERG_JAX_CACHE": "off"}, {"ERG_JAX_CACHE": "OFF", "JAX_COMPILATION_CACHE_DIR": "/j"}):
        assert runtime.cache_folder(env) is None, env
    assert runtime.cache_folder({"ERG_JAX_CACHE": "/e"}, no_cache=True) is None


@pytest.mark.subprocess
def test_the_command_line_turns_it_on_in_the_users_folder_and_off_with_no_cache(tmp_path):
    """In a fresh process as `erg-jax` starts it: the cache in $XDG_CACHE_HOME/erg_jax/jax, for
    JAX (already imported, as by a program that calls cli.main) and for child processes (the
    environment); --no-cache leaves both without one."""
    code = ("import json, os, sys, jax; from erg_jax.app import cli; cli.main(sys.argv[1:]); "
            "print(json.dumps([os.environ.get('JAX_COMPILATION_CACHE_DIR'), jax.config.jax_compilation_cache_dir]))")
    env = {k: v for k, v in os.environ.items() if k not in ("ERG_JAX_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env.update(XDG_CACHE_HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    for argv, want in ((["describe", "erg.e_term"], str(tmp_path / "erg_jax" / "jax")),
                       (["--no-cache", "describe", "erg.e_term"], None)):
        out = subprocess.run([sys.executable, "-c", code, *argv], env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout.splitlines()[-1]) == [want, want], (argv, out.stdout)
