"""Sweep files: validation, resume after an interruption, Wilson intervals."""

import json
import math
import pathlib

import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax.app import cli, studies
from erg_jax.batch import sweep
from erg_jax.errors import ErgJaxError

ROOT = pathlib.Path(__file__).resolve().parent.parent

SMALL = """
name = "small"
base = "{base}"
overrides = ["scenario.duration=0.6", "human.start=0.0", "human.peak_speed=2.0"]
[parameters]
method = "random"
count = 3
seed = 4
[parameters.ranges]
"erg.kappa_s" = {{ min = 20.0, max = 300.0, scale = "log" }}
[human]
count = 2
seed = 7
weights = {{ reach = 0.5, intrusion = 0.5 }}
[run]
chunk = 2
"""


def _small(tmp_path, text=SMALL):
    path = tmp_path / "small.toml"
    path.write_text(text.format(base=ROOT / "configs" / "exp5.toml"))
    return path


def test_resume_after_an_interruption_equals_an_uninterrupted_sweep(tmp_path, monkeypatch):
    sw = sweep.load(_small(tmp_path))
    whole = tmp_path / "whole"
    sweep.run(sw, whole, quiet=True)

    cut = tmp_path / "cut"
    calls = []

    def stop_after_two(i):
        calls.append(i)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "_after_chunk", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        sweep.run(sw, cut, quiet=True)
    assert sorted(p.name for p in (cut / "chunks").glob("chunk-*.npz")) == ["chunk-00000.npz", "chunk-00001.npz"]
    assert not (cut / "metrics.parquet").exists()
    monkeypatch.setattr(sweep, "_after_chunk", lambda i: calls.append(("resumed", i)))
    sweep.run(sw, cut, resume=True, quiet=True)
    assert calls[2:] == [("resumed", 2)], "only the missing chunk is computed"
    a, b = pq.read_table(whole / "metrics.parquet").to_pydict(), pq.read_table(cut / "metrics.parquet").to_pydict()
    assert a.keys() == b.keys() and len(a["param_set"]) == 6
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k], float), np.asarray(b[k], float), err_msg=k)
    summary = json.loads((cut / "summary.json").read_text())["parameter_sets"]
    assert len(summary) == 3 and summary[0]["rollouts"] == 2
    for f in ("distributions.png", "response.png", "manifest.json"):
        assert (cut / f).stat().st_size > 0
    manifest = json.loads((cut / "manifest.json").read_text())
    assert manifest["resumed_with"] == [0, 1] and set(manifest["chunk_seconds"]) == {"0", "1", "2"}

    # a corrupted chunk is named on resume; an existing folder needs --resume or --force
    (cut / "chunks" / "chunk-00001.npz").write_bytes(b"not a zip")
    with pytest.raises(ErgJaxError, match="chunk-00001.npz: corrupted chunk"):
        sweep.run(sw, cut, resume=True, quiet=True)
    with pytest.raises(ErgJaxError, match="results folder exists; pass --resume"):
        sweep.run(sw, whole, quiet=True)


BAD = [
    ('"erg.kappa_s" = { min = 20.0, max = 300.0, scale = "log" }',
     '"erg.kappa_ss" = { min = 1.0, max = 2.0 }', "unknown parameter; did you mean 'erg.kappa_s'?"),
    ('min = 20.0, max = 300.0', 'min = 300.0, max = 300.0', "empty range: min = 300.0 must be < max = 300.0"),
    ('min = 20.0, max = 300.0, scale = "log"', 'min = -300.0, max = -1.0', "parameter set 0 .*erg.kappa_s = -.*must be > 0.0"),
    ('method = "random"', 'method = "latin"', "parameters.method = 'latin': must be one of"),
    ('count = 2\n', 'count = 0\n', "human.count = 0: must be a positive integer"),
]


@pytest.mark.parametrize("old,new,message", BAD, ids=[b[2][:24] for b in BAD])
def test_bad_sweeps_are_named(tmp_path, old, new, message):
    assert old in SMALL.replace("{{", "{").replace("}}", "}")
    text = SMALL.replace(old.replace("{", "{{").replace("}", "}}"), new.replace("{", "{{").replace("}", "}}"))
    with pytest.raises(ErgJaxError, match=message.replace("(", r"\(").replace("?", r"\?")):
        sweep.load(_small(tmp_path, text))


def test_parameter_set_outside_the_configs_range_names_the_set(tmp_path):
    text = SMALL.replace('"erg.kappa_s" = {{ min = 20.0, max = 300.0, scale = "log" }}',
                         '"erg.zeta_s" = {{ min = 0.001, max = 0.009 }}')
    with pytest.raises(ErgJaxError, match=r"parameter set \d+ \(erg.zeta_s=.*\) is not allowed: .*must be > erg.delta_s"):
        sweep.load(_small(tmp_path, text))


def _wilson_by_inversion(k, n, z=1.959963984540054):
    """The set of p whose score test does not reject k of n, by bisection."""
    phat = k / n

    def inside(p):
        return abs(phat - p) <= z * math.sqrt(p * (1 - p) / n)

    def edge(lo, hi):  # lo inside, hi outside
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if inside(mid) else (lo, mid)
        return lo

    centre = (k + z * z / 2) / (n + z * z)
    return (0.0 if k == 0 else edge(centre, 0.0), 1.0 if k == n else edge(centre, 1.0))


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (1, 64), (36, 64), (250, 1000)])
def test_wilson_matches_the_inverted_score_test(k, n):
    lo, hi = studies.wilson(k, n)
    ref = _wilson_by_inversion(k, n)
    assert abs(lo - ref[0]) < 1e-9 and abs(hi - ref[1]) < 1e-9, ((lo, hi), ref)


def test_cli_sweep_refuses_bad_file_before_compiling(tmp_path, capsys):
    assert cli.main(["sweep", str(tmp_path / "nope.toml")]) == 2
    assert "no such sweep file" in capsys.readouterr().err


def test_rerun_alone_reproduces_the_stored_metrics_and_report_names_it(tmp_path):
    sw = sweep.load(_small(tmp_path))
    out = tmp_path / "res"
    sweep.run(sw, out, quiet=True)
    table = pq.read_table(out / "metrics.parquet").to_pydict()
    row = [i for i in range(len(table["param_set"])) if table["param_set"][i] == 2 and table["scenario"][i] == 1][0]
    _, _, _, _, m = sweep.rerun(out, 2, 1)
    for k in ("min_distance", "tracking_error_integral", "contact_count", "min_dsm", "violation_obstacle"):
        want = table[k][row]
        assert (m[k] is None and want != want) or abs(m[k] - want) <= 1e-9 * max(1.0, abs(want)), (k, m[k], want)
    assert table["erg.kappa_s"][row] == json.loads((out / "manifest.json").read_text())["parameters"]["erg.kappa_s"][2]
    text = sweep.report(out)
    assert "## Best settings" in text and "## Worst rollouts" in text and "**min_distance** (lowest)" in text
    assert (out / "report.md").read_text() == text
    with pytest.raises(ErgJaxError, match="param_set = 3: must be in 0..2"):
        sweep.rerun(out, 3, 0)


def test_a_killed_sweep_resumes_to_the_same_results(tmp_path):
    """SIGKILL in the middle (no handler runs): finished chunks are whole files, and
    --resume completes the sweep to the same metrics.parquet."""
    import os
    import signal
    import subprocess
    import sys
    import time

    path = _small(tmp_path)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "erg_jax", "sweep", str(path), "--out", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    first = killed / "chunks" / "chunk-00000.npz"
    deadline = time.time() + 300
    while not first.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert first.exists(), "the first chunk must be on disk before the kill"
    for chunk in (killed / "chunks").glob("chunk-*.npz"):  # every visible chunk is whole (tmp + rename)
        with np.load(chunk) as z:
            assert "pair" in z.files
    sw = sweep.load(path)
    sweep.run(sw, killed, resume=True, quiet=True)
    whole = tmp_path / "whole"
    sweep.run(sw, whole, quiet=True)
    a, b = pq.read_table(whole / "metrics.parquet").to_pydict(), pq.read_table(killed / "metrics.parquet").to_pydict()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k], float), np.asarray(b[k], float), err_msg=k)
