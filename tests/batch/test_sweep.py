"""Sweep files: validation, Sobol sets, resume after an interruption (and its refusal after a change),
replay of one rollout."""

import json
import pathlib

import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax.app import cli
from erg_jax.batch import replay, sweep
from erg_jax.batch.results import report
from erg_jax.errors import ErgJaxError

from problems import EXP5_TINY_TOML
from paths import REPO as ROOT


SMALL = """
name = "small"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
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


def _child_env() -> dict:
    """The environment of an ``erg-jax`` child process: this checkout on its path (and, from
    conftest's environment, the tests' compilation cache: it compiles what this process did)."""
    import os

    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _small(tmp_path, text=SMALL):
    path = tmp_path / "small.toml"
    path.write_text(text.format(base=ROOT / "configs" / "exp5.toml"))
    return path


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """One uninterrupted run of the small sweep, the reference the resumed, killed, replayed and
    multi-process runs are compared with (read only: the tests write into folders of their own)."""
    tmp = tmp_path_factory.mktemp("whole")
    out = tmp / "whole"
    sweep.run(sweep.load(_small(tmp)), out, quiet=True)
    return out


def test_resume_after_an_interruption_equals_an_uninterrupted_sweep(tmp_path, monkeypatch, whole):
    sw = sweep.load(_small(tmp_path))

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
    # a corrupted chunk is named on resume (before anything is evaluated); an interrupted folder needs
    # --resume or --force
    chunk = cut / "chunks" / "chunk-00001.npz"
    kept = chunk.read_bytes()
    chunk.write_bytes(b"not a zip")
    with pytest.raises(ErgJaxError, match="chunk-00001.npz: corrupted chunk"):
        sweep.run(sw, cut, resume=True, quiet=True)
    chunk.write_bytes(kept)
    with pytest.raises(ErgJaxError, match=r"cut: results folder exists and holds an interrupted run \(2 of 3 chunks on "
                                          r"disk\); pass --resume to continue it or --force to start again"):
        sweep.run(sw, cut, quiet=True)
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

    # a complete folder is refused unless --force, --resume included (nothing is left to compute)
    assert manifest["complete"] is True
    with pytest.raises(ErgJaxError, match=r"cut: cannot --resume: the run there is complete .*pass --force"):
        sweep.run(sw, cut, resume=True, quiet=True)
    with pytest.raises(ErgJaxError, match="results folder exists and holds a complete run .*; pass --force"):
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


def test_replay_through_the_cli_reproduces_the_stored_metrics_and_report_names_it(tmp_path, capsys, whole):
    import shutil

    out = tmp_path / "res"
    shutil.copytree(whole, out)  # this test writes report.md into its folder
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
        replay.replay(out, 3, 0)
    assert cli.main(["replay", str(out), "--param-set", "0", "--scenario", "2"]) == 2  # refused before compiling
    assert "scenario = 2: must be in 0..1" in capsys.readouterr().err


@pytest.mark.subprocess
def test_a_killed_sweep_resumes_to_the_same_results(tmp_path, whole):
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
                            env=_child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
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
    a, b = pq.read_table(whole / "metrics.parquet").to_pydict(), pq.read_table(killed / "metrics.parquet").to_pydict()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k], float), np.asarray(b[k], float), err_msg=k)


MISMATCH = SMALL.replace("[run]", """[mismatch]
seed = 3
preset = "realistic"
payload_mass = {{ min = 0.0, max = 6.0 }}
friction_scale = 1.5
[run]""")


def test_a_mismatch_sweep_resumes_and_stores_each_rollouts_draw(tmp_path, monkeypatch):
    """[mismatch]: one draw per person (stream: the people's seed), a column per drawn field
    holding what ``mismatch.draw`` gives; interrupted and resumed, every row is what its
    pair gives alone (replay applies the same draw); the report names the most
    influential value and the page shows its plot."""
    from erg_jax.app import page
    from erg_jax.sim import mismatch

    sw = sweep.load(_small(tmp_path, MISMATCH))
    assert sw.mismatch["ranges"]["payload_mass"] == [0.0, 6.0] and sw.mismatch["ranges"]["friction_scale"] == [1.5, 1.5]
    out = tmp_path / "res"
    calls = []

    def stop_after_one(i):
        calls.append(i)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "_after_chunk", stop_after_one)
    with pytest.raises(KeyboardInterrupt):
        sweep.run(sw, out, quiet=True)
    monkeypatch.setattr(sweep, "_after_chunk", lambda i: calls.append(("resumed", i)))
    sweep.run(sw, out, resume=True, quiet=True)
    assert calls == [0, ("resumed", 1), ("resumed", 2)]

    want = mismatch.draw(sw.mismatch, 2, 7, 0.01)
    assert list(want) == [f.name for f in mismatch.FIELDS], "the preset draws every field"
    table = pq.read_table(out / "metrics.parquet").to_pydict()
    drawn = [k for k in table if k.startswith("mismatch.")]
    assert drawn == [f"mismatch.{k}" for k in want]
    for k, v in want.items():
        np.testing.assert_array_equal(np.asarray(table[f"mismatch.{k}"]), v[np.asarray(table["scenario"])], err_msg=k)
    assert np.ptp(want["payload_mass"]) > 0.5
    man = json.loads((out / "manifest.json").read_text())
    assert man["mismatch"]["spec"] == sw.mismatch and man["mismatch"]["stream"] == 7
    assert man["mismatch"]["values"] == {k: v.tolist() for k, v in want.items()}
    # a row from before the interruption and one after: each equals its pair re-simulated alone
    for p, s in ((0, 0), (2, 1)):
        row = [i for i in range(len(table["param_set"])) if table["param_set"][i] == p and table["scenario"][i] == s][0]
        _, world, _, _, m = replay.replay(out, p, s)
        assert float(world.plant.model.mass[6]) > want["payload_mass"][s], "link 7 carries the drawn payload"
        for k in ("min_distance", "tracking_error_integral", "min_dsm", "contact_count"):
            w = table[k][row]
            assert (m[k] is None and w != w) or abs(m[k] - w) <= 1e-9 * max(1.0, abs(w)), (p, s, k, m[k], w)

    summary = json.loads((out / "summary.json").read_text())
    inf = summary["mismatch_influence"]
    assert inf["column"] in drawn and inf["rule"] == report.INFLUENCE_RULE and inf["n"] == 6
    assert sum(b["n"] for b in inf["bins"]) == 6 and (out / "mismatch.png").stat().st_size > 0
    md = report.markdown(out)
    assert "## Model error" in md and inf["column"] in md and report.INFLUENCE_RULE in md
    html = page.render(out)
    assert 'alt="Unsafe rate (static violation or contact)' in html and inf["column"] in html


def test_mismatch_influence_picks_the_column_with_the_largest_binned_spread():
    """Brute force: unsafe only where payload_mass > 4 (and one static violation at low
    mass); friction drawn but irrelevant; the constant column is skipped."""
    rng = np.random.default_rng(0)
    n = 200
    mass, fric = rng.uniform(0.0, 8.0, n), rng.uniform(0.5, 1.5, n)
    cols = {"contact_count": (mass > 4.0).astype(int), "violation_torque": np.zeros(n), "mismatch.payload_mass": mass,
            "mismatch.friction_scale": fric, "mismatch.damping": np.full(n, 0.1),
            "mismatch.control_latency": rng.integers(0, 2, n).astype(float)}
    cols["violation_torque"][np.argmin(mass)] = 1.0
    inf = report.mismatch_influence(cols)
    assert inf["column"] == "mismatch.payload_mass" and set(inf["spread"]) == {
        "mismatch.payload_mass", "mismatch.friction_scale", "mismatch.control_latency"}
    bad = (mass > 4.0) | (np.arange(n) == np.argmin(mass))
    edges = np.quantile(mass, np.linspace(0, 1, report.BINS + 1))
    for i, b in enumerate(inf["bins"]):
        inside = (mass >= edges[i]) & ((mass < edges[i + 1]) if i < report.BINS - 1 else (mass <= edges[i + 1]))
        assert (b["n"], b["count"]) == (int(inside.sum()), int(bad[inside].sum())), i
    assert "depends most on mismatch.payload_mass (spread 1.00 over n = 200" in report.influence_text(inf)
    assert inf["spread"]["mismatch.payload_mass"] == pytest.approx(
        max(b["rate"] for b in inf["bins"]) - min(b["rate"] for b in inf["bins"]))
    lat = {b["lo"]: b["n"] for b in report.mismatch_influence({**cols, "mismatch.payload_mass": np.zeros(n),
                                                                "mismatch.friction_scale": np.zeros(n)})["bins"]}
    assert lat == {0.0: int((cols["mismatch.control_latency"] == 0).sum()), 1.0: int(cols["mismatch.control_latency"].sum())}
    assert report.mismatch_influence({**cols, **{k: np.zeros(n) for k in cols if k.startswith("mismatch.")}}) is None
    # a falsifier's folder: its own event, the rollouts it counted (here the one torque violation, no contact)
    world = {"guarded": ["violation_torque"]}
    own = report.mismatch_influence(cols, report.falsifier_event(world, {**cols, "violation": cols["violation_torque"] > 0}))
    assert own["event"] == "guarded violation (torque)" and sum(b["count"] for b in own["bins"]) == 1
    assert "The guarded violation (torque) rate depends most on" in report.influence_text(own)
    people = {"people": True, "event": "robot_moving_contact", "guarded": ["violation_torque"]}
    assert report.falsifier_event(people, {"violation": np.zeros(n)})[0] == "robot moving contact"


def test_a_mismatch_sweep_without_people_draws_count_scenarios(tmp_path, monkeypatch):
    """Without [human], S = mismatch.count draws of the base scenario (stream 0); editing the
    [mismatch] table refuses a resume. Nothing is compiled: evaluation is captured and cut."""
    from erg_jax.batch import evaluate
    from erg_jax.sim import mismatch

    text = SMALL.replace("[human]\ncount = 2\nseed = 7\nweights = {{ reach = 0.5, intrusion = 0.5 }}\n",
                         "[mismatch]\ncount = 5\ndamping = {{ min = 0.0, max = 1.0 }}\n")
    sw = sweep.load(_small(tmp_path, text))
    assert sw.human is None and sw.n_scenarios == 5
    seen = {}

    def capture(ex, params, tracks, keys, **kw):
        seen.update(tracks=tracks, keys=keys, **kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate", capture)
    out = tmp_path / "res"
    with pytest.raises(KeyboardInterrupt):
        sweep.run(sw, out, quiet=True)
    assert seen["tracks"] is None and list(seen["mismatch"]) == ["damping"]
    np.testing.assert_array_equal(seen["mismatch"]["damping"], mismatch.draw(sw.mismatch, 5, 0, 0.01)["damping"])
    man = json.loads((out / "manifest.json").read_text())
    assert man["plan"]["scenarios"] == 5 and man["plan"]["pairs"] == 15 and man["mismatch"]["stream"] == 0
    (tmp_path / "small.toml").write_text((tmp_path / "small.toml").read_text().replace("count = 5", "count = 5\nseed = 1"))
    with pytest.raises(ErgJaxError, match=r"cannot --resume: .*mismatch draws changed.*sweep file changed"):
        sweep.run(sweep.load(tmp_path / "small.toml"), out, resume=True, quiet=True)


BAD_MISMATCH = [
    ("[mismatch]\ndamping = 0.1\n", "mismatch.count = None: required without \\[human\\]", True),
    ("[mismatch]\ncount = 3\ndamping = 0.1\n", "mismatch.count = 3: must equal human.count = 2 .*or be left out", False),
    ("[mismatch]\nsensing_delay = 0.015\n", "mismatch.sensing_delay = 0.015: must be a whole multiple of erg.t_erg",
     False),
    ("[mismatch]\ndamping = { min = 1.0, max = 0.5 }\n", "mismatch.damping = .*min .* must be <= max", False),
    ("[mismatch]\ndampin = 0.1\n", "mismatch.dampin", False),
]


@pytest.mark.parametrize("table,message,no_people", BAD_MISMATCH, ids=[b[1][:28] for b in BAD_MISMATCH])
def test_bad_mismatch_tables_are_named_before_compiling(tmp_path, table, message, no_people):
    text = SMALL.replace("[run]", table.replace("{", "{{").replace("}", "}}") + "[run]")
    if no_people:
        text = text.replace("[human]\ncount = 2\nseed = 7\nweights = {{ reach = 0.5, intrusion = 0.5 }}\n", "")
    with pytest.raises(ErgJaxError, match=message):
        sweep.load(_small(tmp_path, text))


@pytest.mark.subprocess
def test_processes_share_a_folder_and_the_last_one_merges_the_same_results(tmp_path, whole):
    """The multi-host path (docs/sweeps.md, several processes, one folder) on one CPU: the chunks split
    over processes (c mod N = I) into one folder; a process that finds others' chunks missing writes
    none of the results; the one that completes the folder merges them, equal bit for bit to one
    process's sweep. Then two real processes at once, joined by jax.distributed (a coordinator on
    localhost)."""
    import socket
    import subprocess
    import sys

    path = _small(tmp_path)
    sw = sweep.load(path)
    want = pq.read_table(whole / "metrics.parquet").to_pydict()

    def same(folder):
        got = pq.read_table(folder / "metrics.parquet").to_pydict()
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(np.asarray(got[k], float), np.asarray(want[k], float), err_msg=k)

    multi = tmp_path / "multi"
    assert sweep.run(sw, multi, quiet=True, process=(1, 2)) is None  # 3 chunks: process 1 has chunk 1
    assert sorted(p.name for p in (multi / "chunks").glob("*.npz")) == ["chunk-00001.npz"]
    assert not (multi / "metrics.parquet").exists()
    man = json.loads((multi / "manifest.json").read_text())
    assert man["processes"] == 2 and man["fingerprint"] == json.loads((whole / "manifest.json").read_text())["fingerprint"]
    assert json.loads((multi / "process-1-of-2.json").read_text())["chunks"] == [1]
    summary = sweep.run(sw, multi, quiet=True, process=(0, 2))
    assert summary is not None and len(summary) == 3
    same(multi)
    merged = json.loads((multi / "manifest.json").read_text())
    assert merged["merged_by_process"] == 0 and set(merged["chunk_seconds"]) == {"0", "1", "2"}

    for bad, match in (((2, 2), "--process = '2/2': must be I/N with N >= 1 and 0 <= I < N"),
                       ((0, 0), "--process = '0/0'")):
        with pytest.raises(ErgJaxError, match=match):
            sweep.run(sw, tmp_path / "bad", quiet=True, process=bad)
    with pytest.raises(ErgJaxError, match="--process = '1-2': must be I/N"):
        sweep.parse_process("1-2")
    with pytest.raises(ErgJaxError, match="--force = True: not with --process"):
        sweep.run(sw, multi, quiet=True, force=True, process=(0, 2))
    other = tmp_path / "other"  # another sweep (seed 5) joining this folder: named, and the way out is another --out
    other.mkdir()
    edited = sweep.load(_small(other, SMALL.replace("seed = 4", "seed = 5")))
    with pytest.raises(ErgJaxError, match=r"cannot join it as --process 0/2: .*sweep file changed.*another --out"):
        sweep.run(edited, multi, quiet=True, process=(0, 2))
    with pytest.raises(ErgJaxError, match="--coordinator = 'localhost:1': needs --process"):
        sweep.run(sw, tmp_path / "bad", quiet=True, coordinator="localhost:1")
    assert not (tmp_path / "bad").exists(), "refused before anything is written"

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [subprocess.Popen([sys.executable, "-m", "erg_jax", "sweep", str(path), "--out", str(tmp_path / "two"),
                               "--process", f"{i}/2", "--coordinator", f"127.0.0.1:{port}"], env=_child_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    same(tmp_path / "two")
    logs = [json.loads((tmp_path / "two" / f"process-{i}-of-2.json").read_text()) for i in (0, 1)]
    assert [lg["chunks"] for lg in logs] == [[0, 2], [1]] and all(lg["coordinator"] for lg in logs)


def test_a_sweep_builds_the_cached_experiment_which_equals_an_uncached_build(tmp_path):
    """sweep.build takes its experiment from config.experiment (so a resume, a second run and a
    replay in one process reuse its compiled chunk function): the cached experiment equals a
    fresh config.build of the same resolved config leaf for leaf, and another config (one
    override changed) is another experiment."""
    import dataclasses

    import jax

    from erg_jax import config

    sw = sweep.load(_small(tmp_path))
    vals = sweep.parameter_sets(sw)
    cfg, _, params, _, _ = sweep.build(sw, vals)
    cached = config.experiment(cfg, None)
    assert sweep.build(sw, vals)[0].as_dict() == cfg.as_dict()
    _, again, _, _, _ = sweep.build(sw, vals)
    assert again is config.sample_people(cached, sw.human)[0], "the same experiment (and people) come back"
    fresh = config.build(cfg)
    assert fresh is not cached
    for field in dataclasses.fields(cached):
        a, b = getattr(cached, field.name), getattr(fresh, field.name)
        if field.name == "config":
            assert a.as_dict() == b.as_dict()
            continue
        la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
        assert jax.tree.structure(a) == jax.tree.structure(b), field.name
        for x, y in zip(la, lb):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=field.name)
    other = config.load(sw.base, [*sw.overrides[:-1], "human.peak_speed=1.5"])
    assert config.experiment(other, None) is not cached
    assert float(config.experiment(other, None).config.human["peak_speed"]) == 1.5
    assert params.kappa_s.shape == (3,)
