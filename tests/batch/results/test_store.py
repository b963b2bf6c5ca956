"""The results store: manifests of the right command, fingerprints that refuse a mixed
resume (naming what changed), whole chunk files; the one list of violation names."""

import json
import pathlib
import types

import numpy as np
import pytest

from erg_jax import config
from erg_jax.batch import limits
from erg_jax.batch.results import store
from erg_jax.errors import ErgJaxError
from erg_jax.law.params import DSM_TERMS
from erg_jax.sim.rollout import VIOLATIONS
from paths import REPO as ROOT



def test_a_manifest_of_another_command_or_none_is_named(tmp_path):
    with pytest.raises(ErgJaxError, match="no manifest.json: not a sweep results folder"):
        store.manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"command": "erg-jax tune"}))
    with pytest.raises(ErgJaxError, match="a results folder of 'erg-jax tune', not of 'erg-jax sweep'"):
        store.manifest(tmp_path)
    assert store.manifest(tmp_path, "erg-jax tune") == {"command": "erg-jax tune"}


def _plan(chunk=4, n_chunks=2):
    return types.SimpleNamespace(chunk=chunk, n_chunks=n_chunks, n_pairs=6, n_params=2, n_scenarios=3,
                                 devices=("cpu",))


def test_resume_is_refused_across_any_change_and_the_change_is_named():
    cfg = config.load(ROOT / "configs" / "exp1.toml")
    fp = store.fingerprint("name = 'x'", cfg, _plan(), "jax", "float64", "cpu")
    store.check_resume("d", fp, json.loads(json.dumps(fp)))  # the same inputs: no error
    # the sweep file's values are compared, not its text: a comment or a blank line changes nothing
    store.check_resume("d", fp, store.fingerprint("# a note\nname = 'x'\n", cfg, _plan(), "jax", "float64", "cpu"))
    edited = config.load(ROOT / "configs" / "exp1.toml", ["erg.kappa_q=120.0"])
    cases = [
        (store.fingerprint("name = 'x'", edited, _plan(), "jax", "float64", "cpu"),
         r"base config changed: erg.kappa_q 115.0 -> 120.0"),
        (store.fingerprint("name = 'x'", cfg, _plan(chunk=2, n_chunks=3), "jax", "float64", "cpu"),
         r"chunk plan changed: chunk 4 -> 2; chunks 2 -> 3"),
        (store.fingerprint("name = 'y'", cfg, _plan(), "jax", "float64", "cpu"), r"sweep file changed: name 'x' -> 'y'"),
        (store.fingerprint("name = 'x'\n[parameters]\ncount = 8", cfg, _plan(), "jax", "float64", "cpu"),
         r"sweep file changed: parameters.count 'absent' -> 8"),
        (store.fingerprint("name = 'x'", cfg, _plan(), "mjx", "float32", "NVIDIA H100"),
         r"backend changed: 'jax' -> 'mjx'; device kind changed: 'cpu' -> 'NVIDIA H100'; dtype changed"),
    ]
    for new, message in cases:
        with pytest.raises(ErgJaxError, match="d: cannot --resume: .*" + message):
            store.check_resume("d", fp, new)
    other = dict(fp, versions={**fp["versions"], "jax": "0.0.1"})
    with pytest.raises(ErgJaxError, match=r"versions changed: jax '.*' -> '0.0.1'"):
        store.check_resume("d", fp, other)
    with pytest.raises(ErgJaxError, match="no fingerprint"):
        store.check_resume("d", None, fp)
    # a --process run joining a folder of other inputs: --force is refused there, so the advice differs
    with pytest.raises(ErgJaxError, match=r"d: cannot join it as --process 1/2: .*kappa_q.*; give this run another "
                                          r"--out \(every process of a folder runs the same sweep\)$"):
        store.check_resume("d", fp, cases[0][0], "join it as --process 1/2",
                           "give this run another --out (every process of a folder runs the same sweep)")
    assert set(fp["versions"]) == {"jax", "jaxlib", "mujoco", "mujoco-mjx", "erg_jax"}


def test_chunks_are_whole_files_or_named_as_corrupted(tmp_path):
    data = {"pair": np.arange(3), "min_dsm": np.array([0.1, 0.2, 0.3])}
    path = store.write_chunk(tmp_path, 7, data)
    assert path == tmp_path / "chunks" / "chunk-00007.npz" and not list(path.parent.glob(".*"))
    back = store.read_chunk(path, 3)
    for k in data:
        np.testing.assert_array_equal(back[k], data[k])
    with pytest.raises(ErgJaxError, match="chunk-00007.npz: corrupted chunk: 'pair' has 3 rows, expected 4"):
        store.read_chunk(path, 4)
    path.write_bytes(b"not a zip")
    with pytest.raises(ErgJaxError, match="chunk-00007.npz: corrupted chunk .*delete it and --resume again"):
        store.read_chunk(path, 3)


def test_one_list_of_violation_names():
    assert limits.STATIC == VIOLATIONS
    assert set(limits.FAIL_SAFE) < set(VIOLATIONS)
    assert set(VIOLATIONS) - set(limits.FAIL_SAFE) == {"violation_wall", "violation_obstacle"}
    for term, cols in limits.GUARDS.items():
        assert term in DSM_TERMS, term
        assert cols and set(cols) <= set(VIOLATIONS), (term, cols)
    assert limits.guarded(["sphere", "torque", "energy"]) == ["violation_torque", "violation_obstacle"]
