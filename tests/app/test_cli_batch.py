"""The batch commands end to end through ``erg_jax.app.cli.main``: tune (a search with
refused candidates, --force, no feasible candidate, no [validation]) and report (its
filters and its ranking rule, on a hand-made sweep folder; the HTML page)."""

import json
import pathlib

import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax.app import cli, page
from erg_jax.batch.results import report
from erg_jax.deploy import export

from problems import EXP5_TINY_TOML
from paths import REPO as ROOT


# Exp 5's shapes as in tests/batch/search/test_tune.py. ζ_s and δ_s are both free and their ranges
# overlap: 2 of the 8 Sobol candidates have ζ_s ≤ δ_s (see the assertion below).
PROBLEM = """
name = "tiny-cli"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
[free]
"erg.kappa_s" = {{ min = 40.0, max = 400.0, scale = "log" }}
"erg.zeta_s" = {{ min = {zeta_min}, max = {zeta_max} }}
"erg.delta_s" = {{ min = {delta_min}, max = {delta_max} }}
[objective]
metric = "tracking_error_integral"
[train]
count = 2
seed = 3
[validation]
count = 3
seed = 1005  # three people who come near the arm: the settings' tracking differs there (tune refuses a tie)
[search]
method = "sobol"
population = 4
generations = 2
"""
VALIDATION = PROBLEM[PROBLEM.index("[validation]"):PROBLEM.index("[search]")]


def _problem(tmp_path, zeta=(0.02, 0.6), delta=(0.01, 0.3), drop_validation=False):
    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", zeta_min=zeta[0], zeta_max=zeta[1],
                          delta_min=delta[0], delta_max=delta[1])
    if drop_validation:
        text = text.replace(VALIDATION, "")
    path = tmp_path / f"p-{zeta[0]}-{drop_validation}.toml"
    path.write_text(text)
    return path


def test_tune_through_the_cli(tmp_path, capsys):
    assert cli.main(["tune", str(_problem(tmp_path, drop_validation=True))]) == 2
    assert "validation = None: missing: give [validation]" in capsys.readouterr().err

    out = tmp_path / "out"
    assert cli.main(["tune", str(_problem(tmp_path)), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "tuned on the validation motions" in printed and f"wrote {out / 'tuned.toml'}" in printed
    cands = pq.read_table(out / "candidates.parquet").to_pydict()
    refused = [i for i, r in enumerate(cands["rejected"]) if r]
    assert len(cands["candidate"]) == 8 and len(refused) == 2, "the overlap of the ranges refuses 2 candidates"
    for i in refused:  # ranked infeasible with the reason recorded, not an error in the middle of the search
        assert cands["erg.zeta_s"][i] <= cands["erg.delta_s"][i]
        assert "erg.zeta_s" in cands["rejected"][i] and "must be > erg.delta_s" in cands["rejected"][i]
        assert not cands["feasible"][i] and cands["constraint_excess"][i] == np.inf
    best = json.loads((out / "best.json").read_text())
    assert best["exported"] == "tuned.toml" and best["best_on_training"]["rejected"] == ""
    tuned = export.load(out / "tuned.toml")
    assert tuned.erg["zeta_s"] == pytest.approx(best["best_on_training"]["erg.zeta_s"])
    v = best["validation"]["tuned"]
    assert v["contact"]["n"] == 3 and v["contact"]["method"].startswith("Clopper–Pearson")

    # --revalidate measures the validation again from the folder alone: a doctored best.json is
    # put right (the same code gives the same numbers), and tuned.toml says when
    doctored = {**best, "validation": {"tuned": {"objective_mean": -1.0}}}
    (out / "best.json").write_text(json.dumps(doctored))
    assert cli.main(["tune", "--revalidate", str(out)]) == 0
    again = json.loads((out / "best.json").read_text())
    assert again["validation"] == best["validation"] and again["revalidated"]["versions"]["jax"]
    assert "revalidated" in export.provenance_of(out / "tuned.toml")
    assert export.load(out / "tuned.toml").erg == tuned.erg
    other = _problem(tmp_path, zeta=(0.03, 0.6)).read_text().replace("erg.kappa_s", "erg.kappa_c")
    (tmp_path / "other.toml").write_text(other)
    assert cli.main(["tune", str(tmp_path / "other.toml"), "--revalidate", str(out)]) == 2
    assert "frees ['erg.delta_s', 'erg.kappa_c', 'erg.zeta_s'], but" in capsys.readouterr().err

    # an existing folder needs --force; a run without a feasible candidate replaces it and exports nothing
    assert cli.main(["tune", str(_problem(tmp_path)), "--out", str(out)]) == 2
    assert "results folder exists and holds a complete run" in capsys.readouterr().err
    none = _problem(tmp_path, zeta=(0.02, 0.05), delta=(0.06, 0.1))  # every candidate has ζ_s < δ_s
    assert cli.main(["tune", str(none), "--out", str(out), "--force"]) == 1
    assert capsys.readouterr().out.startswith("erg-jax tune: not exported: no feasible candidate among 8 ")
    assert not (out / "tuned.toml").exists(), "the previous run's tuned.toml must not survive --force"
    best = json.loads((out / "best.json").read_text())
    assert best["exported"] is None and best["best_on_training"] is None and best["feasible"] == 0
    assert sorted(p.name for p in out.iterdir()) == ["best.json", "candidates.parquet", "chunks", "manifest.json",
                                                      "pareto.csv", "pareto.png", "rounds.csv", "rounds.json"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")], "no temporary folder is left"


# ----------------------------------------------------------------------------- report on a hand-made sweep

KAPPA = [10.0, 20.0, 30.0, 40.0]


def _hand_made_sweep(out: pathlib.Path) -> list[dict]:
    """4 sets x 4 rollouts. Set 0 fastest (1 s) with one robot-moving contact, set 1 (2 s)
    with one contact over the energy limit, set 2 clean and slowest of the three (3 s),
    set 3 clean, 0.5 s when it settles but one rollout never settles."""
    n_set, n_scen = 4, 4
    pairs = n_set * n_scen
    ttt = np.repeat([1.0, 2.0, 3.0, 0.5], n_scen)[:, None].copy()
    ttt[3 * n_scen + 3] = np.nan
    moving = np.zeros(pairs, np.int64)
    moving[0] = 1
    energy = np.full(pairs, 0.3)
    energy[n_scen] = 1.5
    merged = {"pair": np.arange(pairs), "time_to_target": ttt, "contact_robot_moving": moving,
              "contact_count": (moving > 0).astype(np.int64) + (energy > 1.0), "contact_energy_ratio_max": energy,
              "nonfinite": np.zeros(pairs, bool), "min_distance": np.linspace(0.1, 0.2, pairs),
              "tracking_error_integral": np.ones(pairs), "min_dsm": np.linspace(0.0, 1.0, pairs)}
    merged.update({k: np.zeros(pairs) for k in report.STATIC})
    vals = {"erg.kappa_s": np.asarray(KAPPA)}
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({
        "command": "erg-jax sweep", "sweep_file": "hand.toml", "backend": "jax", "dtype": "float64",
        "resolved_base": {"erg": {"dsm": ["torque", "sphere"]}}, "parameters": {"erg.kappa_s": KAPPA},
        "plan": {"parameter_sets": n_set, "scenarios": n_scen, "pairs": pairs}}))
    return report.write_results(out, "hand", vals, merged, n_scen, 1)


def _best_sets(text: str) -> list[int]:
    rows = [line for line in text.splitlines() if line.startswith("| ") and line[2].isdigit()]
    return [int(line.split("|")[1]) for line in rows]


def test_never_settled_is_counted_and_cannot_win_on_time_to_target(tmp_path):
    summary = _hand_made_sweep(tmp_path / "hand")
    never = summary[3]["rates"]["never_settled"]
    assert never["count"] == 1 and never["n"] == 4
    m = summary[3]["means"]["time_to_target_mean"]
    assert m["mean"] == 0.5 and m["n"] == 3 and m["excluded"] == 1, "the mean says it is over the 3 that settled"
    order = sorted(summary, key=lambda r: report.rank_key(r, "time_to_target_mean"))
    assert [r["param_set"] for r in order] == [0, 1, 2, 3]


def test_report_filters_and_ranking_through_the_cli(tmp_path, capsys):
    out = tmp_path / "hand"
    _hand_made_sweep(out)
    cases = [([], [2, 3]), (["--max-energy-rate", "0.25"], [1, 2, 3]), (["--max-robot-moving-rate", "0.25"], [0, 2, 3]),
             (["--max-robot-moving-rate", "0.25", "--max-energy-rate", "0.25"], [0, 1, 2, 3])]
    for flags, want in cases:
        assert cli.main(["report", str(out), *flags]) == 0
        text = capsys.readouterr().out
        assert _best_sets(text) == want, (flags, text)
    assert "never settled" in text and report.RANK_RULE in text and "(n = 3, 1 not finite)" in text
    assert "0/4 [0.00, 0.60], ≤ 0.53" in text  # the contact rate of a clean set, Clopper–Pearson, n = 4
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rates"].startswith("Clopper–Pearson") and summary["ranking"] == report.RANK_RULE

    html = page.render(out)
    assert "Clopper–Pearson" in html and "never settled" in html and "Wilson" not in html
    assert "erg-jax replay" in html and "(n = 4)" in html


def test_bench_batch_sizes_are_checked_before_anything_compiles(capsys):
    assert cli.main(["bench", "--workload", "layout", "--batch", "0,16"]) == 2
    assert "--batch = '0,16': must be positive batch sizes" in capsys.readouterr().err


def test_layout_names_are_checked_and_a_cpu_leaves_the_interpreted_kernels_out():
    """``bench --workload layout``: names given are measured as given (and checked before
    anything compiles); by default all, except on a CPU the Pallas kernels (interpret mode)."""
    from erg_jax.app.bench import layout as bench_layout, workloads
    from erg_jax.errors import InputError

    every = list(workloads.LAYOUTS)
    on_gpu, none_out = bench_layout.chosen_layouts(None, on_accel=True)
    assert list(on_gpu) == every and none_out == []
    on_cpu, left_out = bench_layout.chosen_layouts(None, on_accel=False)
    assert left_out == ["kernel", "kernel/elementwise", "kernel/kernel"]
    assert list(on_cpu) == [n for n in every if n not in left_out] and "physics" in on_cpu
    named, _ = bench_layout.chosen_layouts(["kernel/kernel", "lu"], on_accel=False)
    assert list(named) == ["kernel/kernel", "lu"], "a layout named is measured, kernel or not"
    with pytest.raises(InputError, match=r"^--layouts = 'bogus': must be among \['lu'"):
        bench_layout.chosen_layouts(["lu", "bogus"], on_accel=False)


def test_the_report_shows_the_worst_and_the_mean_minimum_distance_of_each_set(tmp_path, capsys):
    """Both columns against the per-rollout minima in metrics.parquet: the smallest of a set's
    rollouts' minima and their mean (a report that showed only the mean, or the mean as the
    worst, or the set's first rollout, fails)."""
    out = tmp_path / "hand"
    _hand_made_sweep(out)
    table = pq.read_table(out / "metrics.parquet").to_pydict()
    want = {}
    for p in range(len(KAPPA)):
        d = [x for s, x in zip(table["param_set"], table["min_distance"]) if s == p]
        want[p] = (f"{min(d):.3f}", f"{float(np.mean(d)):.3f}")
    assert want[2][0] != want[2][1], "the hand-made sets' rollouts differ in distance"
    assert cli.main(["report", str(out), "--max-robot-moving-rate", "0.25", "--max-energy-rate", "0.25"]) == 0
    text = capsys.readouterr().out
    head = next(line for line in text.splitlines() if line.startswith("| set |"))
    cols = [c.strip() for c in head.strip("|").split("|")]
    worst, mean = cols.index("worst min distance (m)"), cols.index("mean min distance (m)")
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()
            if line.startswith("| ") and line[2].isdigit()]
    assert sorted(int(r[0]) for r in rows) == [0, 1, 2, 3]
    for r in rows:
        assert (r[worst], r[mean]) == want[int(r[0])], r
    html = page.render(out)
    assert "worst min distance (m)" in html and "mean min distance (m)" in html
    assert all(f"<td>{w}</td><td>{m}</td>" in html for w, m in want.values())


def test_the_reports_link_recordings_whenever_they_exist_and_viz_writes_them_again(tmp_path, capsys):
    """report.md and report.html list the recordings of DIR/viz/index.json that exist; refresh
    (what `erg-jax viz` calls after recording) writes both again with the options they were
    written with (an older report listing no recordings, or rewritten with the default options,
    fails)."""
    out = tmp_path / "hand"
    _hand_made_sweep(out)
    assert cli.main(["report", str(out), "--html", "--max-energy-rate", "0.25", "--top", "2"]) == 0
    capsys.readouterr()
    assert "None yet" in (out / "report.md").read_text() and "None yet" in (out / "report.html").read_text()
    (out / "viz").mkdir()
    (out / "viz" / "min_distance-1-p2-s0.rrd").write_bytes(b"rrd")
    rec = {"file": "min_distance-1-p2-s0.rrd", "by": "min_distance", "rank": 1, "param_set": 2, "scenario": 0,
           "value": 0.1, "match": True, "mismatch": []}
    gone = {**rec, "file": "min_distance-2-p3-s0.rrd", "rank": 2}  # listed, but its file is not there
    (out / "viz" / "index.json").write_text(json.dumps({"recordings": [rec, gone]}))
    assert [p.name for p in page.refresh(out)] == ["report.md", "report.html"]
    md, html = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert "[viz/min_distance-1-p2-s0.rrd](viz/min_distance-1-p2-s0.rrd)" in md and "p3-s0" not in md
    assert 'href="viz/min_distance-1-p2-s0.rrd"' in html and "p3-s0" not in html
    for name in ("report.md", "report.html"):
        assert report.written_options(out / name) == {"max_robot_moving_rate": 0.0, "max_energy_rate": 0.25,
                                                      "all_kinds": False, "top": 2}, name
    assert _best_sets(md) == [1, 2], "the options kept: energy rate 0.25, top 2"
