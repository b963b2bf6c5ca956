"""Sweep files: validation, Sobol sets, resume after an interruption (and its refusal after a change),
replay of one rollout."""

import json
import pathlib

import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax.app import cli
from erg_jax.batch import report, store, sweep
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


def test_sobol_sets_are_scipys_points_mapped_to_the_ranges(tmp_path):
    from scipy.stats import qmc

    text = SMALL.replace('method = "random"', 'method = "sobol"').replace("count = 3", "count = 8").replace(
        '"erg.kappa_s" = {{ min = 20.0, max = 300.0, scale = "log" }}',
        '"erg.kappa_s" = {{ min = 20.0, max = 300.0, scale = "log" }}\n"erg.zeta_s" = {{ min = 0.2, max = 0.5 }}')
    sw = sweep.load(_small(tmp_path, text))
    vals = sweep.parameter_sets(sw)
    u = qmc.Sobol(2, scramble=True, seed=4).random(8)
    np.testing.assert_allclose(vals["erg.kappa_s"], 20.0 * (300.0 / 20.0) ** u[:, 0], rtol=1e-12)  # uniform in log
    np.testing.assert_allclose(vals["erg.zeta_s"], 0.2 + 0.3 * u[:, 1], rtol=1e-12)
    assert sw.human == {"count": 2, "seed": 7, "weights": [0.5, 0.5, 0.0, 0.0]}


def test_resume_after_editing_the_base_config_is_refused_naming_the_change(tmp_path, monkeypatch):
    """The manifest's fingerprint is written before the first chunk; a resume compares it
    before touching a chunk (no rollout is compiled here: evaluation is cut at once)."""
    from erg_jax.batch import evaluate

    base = tmp_path / "base.toml"
    base.write_text((ROOT / "configs" / "exp5.toml").read_text())
    path = tmp_path / "small.toml"
    path.write_text(SMALL.format(base=base))

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate", interrupt)
    out = tmp_path / "res"
    with pytest.raises(KeyboardInterrupt):
        sweep.run(sweep.load(path), out, quiet=True)
    assert json.loads((out / "manifest.json").read_text())["fingerprint"]["base config"]["erg"]["kappa_q"] == 115.0
    with pytest.raises(KeyboardInterrupt):  # unchanged inputs: the resume goes on to evaluate
        sweep.run(sweep.load(path), out, resume=True, quiet=True)
    base.write_text(base.read_text().replace("[erg]\n", "[erg]\nkappa_q = 120.0\n"))
    with pytest.raises(ErgJaxError, match=r"cannot --resume: .*base config changed: erg.kappa_q 115.0 -> 120.0"):
        sweep.run(sweep.load(path), out, resume=True, quiet=True)
    path.write_text(SMALL.format(base=base).replace("chunk = 2", "chunk = 4"))
    with pytest.raises(ErgJaxError, match=r"chunk plan changed: chunk 2 -> 4; chunks 3 -> 2.*sweep file changed"):
        sweep.run(sweep.load(path), out, resume=True, quiet=True)


def test_cli_sweep_refuses_bad_file_before_compiling(tmp_path, capsys):
    assert cli.main(["sweep", str(tmp_path / "nope.toml")]) == 2
    assert "no such sweep file" in capsys.readouterr().err


def test_replay_through_the_cli_reproduces_the_stored_metrics_and_report_names_it(tmp_path, capsys):
    sw = sweep.load(_small(tmp_path))
    out = tmp_path / "res"
    sweep.run(sw, out, quiet=True)
    table = pq.read_table(out / "metrics.parquet").to_pydict()
    row = [i for i in range(len(table["param_set"])) if table["param_set"][i] == 2 and table["scenario"][i] == 1][0]
    assert cli.main(["replay", str(out), "--param-set", "2", "--scenario", "1", "--out", str(tmp_path / "one")]) == 0
    m = json.loads((tmp_path / "one" / "metrics.json").read_text())
    for k in ("min_distance", "tracking_error_integral", "contact_count", "min_dsm", "violation_obstacle"):
        want = table[k][row]
        assert (m[k] is None and want != want) or abs(m[k] - want) <= 1e-9 * max(1.0, abs(want)), (k, m[k], want)
    assert table["erg.kappa_s"][row] == json.loads((out / "manifest.json").read_text())["parameters"]["erg.kappa_s"][2]
    text = report.markdown(out)
    assert "## Best settings" in text and "## Worst rollouts" in text and "**min_distance** (lowest)" in text
    assert "erg-jax replay DIR" in text and "Clopper–Pearson" in text
    assert (out / "report.md").read_text() == text
    with pytest.raises(ErgJaxError, match="param_set = 3: must be in 0..2"):
        store.replay(out, 3, 0)
    assert cli.main(["rerun", str(out), "--param-set", "0", "--scenario", "2"]) == 2  # the alias, refused before compiling
    assert "scenario = 2: must be in 0..1" in capsys.readouterr().err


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
