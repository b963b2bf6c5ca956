"""What a sweep found: its tables (one row per rollout, one summary per parameter
set), its plots, and the report of the best settings and the worst rollouts.

``metrics.parquet`` has one row per rollout; ``summary.json`` per parameter
set the rates of static violation, contact, robot-moving contact, energy over
the ISO/TS 15066 limit, non-finite values and never settling, each with its
exact Clopper–Pearson 95 % interval and n (:mod:`erg_jax.batch.stats`), and
the means of the performance metrics with Student-t 95 % intervals and the n
they are over.

Ranking by time to target: a rollout that never settles has no time to target
(NaN), so a mean over the others would favour a set that sometimes never
gets there. The rule (:func:`rank_key`): a set where every rollout settled
ranks ahead of any set with a never-settled rollout; among the first by the
mean time to target, among the second by the count of never-settled
rollouts, then the mean over those that settled.

Model error (sweeps with ``[mismatch]``): each drawn value is a column
``mismatch.<name>`` of metrics.parquet, and :func:`mismatch_influence` names
the most influential one by :data:`INFLUENCE_RULE`; ``summary.json`` records
it (``mismatch_influence``) and ``mismatch.png`` plots the unsafe rate (a
static violation or a contact, as in the summary's ``static_violation`` and
``contact``; in a falsifier's folder the rollouts the falsifier counted, :func:`falsifier_event`)
against it, per bin with its Clopper–Pearson 95 % interval.

A falsifier's folder (``erg-jax falsify``, :mod:`erg_jax.batch.adversary.falsify`) is read the
same way: one parameter set (the config's own, no swept knob) against its drawn
worlds; its report adds the falsification's result (``summary.json``'s
``falsify``: violation rate with its exact interval, per-class counts, the worst
margin) and ranks the worst rollouts by the guarded plant margin first.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from erg_jax import files
from erg_jax.batch import stats
from erg_jax.batch.results import store
from erg_jax.batch.limits import STATIC, guarded
from erg_jax.errors import ErgJaxError
from erg_jax.sim import mismatch as mismatch_lib

#: JavaScript for a self-contained HTML page: marks every image that did not load (visible, and in
#: body's data-images-loaded attribute, which the page tests read); shared by `report --html` and the guide
IMAGE_CHECK_JS = """
window.addEventListener("load", function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; continue; }
    var p = document.createElement("p"); p.className = "bad";
    p.textContent = "image failed to load: " + (imgs[i].alt || imgs[i].src.slice(0, 60));
    imgs[i].insertAdjacentElement("afterend", p);
  }
  document.body.setAttribute("data-images-loaded", ok + "/" + imgs.length);
});
"""

__all__ = ["PERFORMANCE", "WORST", "RANK_RULE", "columns", "summarize", "write_table", "write_summary", "write_results",
           "plots", "rank_key",
           "report_data", "best_rows", "distance_cells", "DISTANCE_COLUMNS", "worst_value", "NAN_IS_WORST", "NEVER", "markdown", "mismatch_influence", "influence_text", "INFLUENCE_RULE",
           "UNSAFE", "BINS", "recordings", "written_options", "OPTIONS_MARK", "falsify_text", "falsifier_event", "IMAGE_CHECK_JS"]

PERFORMANCE = ("time_to_target_mean", "tracking_error_integral", "min_distance", "standstill_fraction",
               "final_error", "contact_energy_ratio_max")
#: metrics whose NaN means the event never happened (a step that never settled): the worst value of all
NAN_IS_WORST = ("time_to_target", "time_to_target_mean", "time_to_target_max")
#: what a worst rollout's value says where it is NaN for a metric of NAN_IS_WORST
NEVER = "never settled"
WORST = (("min_distance", "lowest"), ("contact_energy_ratio_max", "highest"), ("violation_wall", "highest"),
         ("violation_torque", "highest"), ("time_to_target_mean", "highest"), ("tracking_error_integral", "highest"))
BINS = 5
UNSAFE = "static violation or contact"
INFLUENCE_RULE = (f"rollouts of every parameter set pooled (a scenario's draw counts once per set, and the intervals "
                  f"treat the rollouts as independent); each drawn mismatch value cut into {BINS} quantile bins "
                  f"(its distinct values where it has at most {BINS}); the most influential is the one whose binned "
                  f"rate of {UNSAFE} has the largest spread (highest minus lowest bin rate; ties: the first in "
                  f"erg_jax.sim.mismatch.FIELDS order)")
RANK_RULE = ("a set where every rollout reached its targets ranks ahead of any set with a rollout that never "
             "settled (no time to target); those follow by their count of never-settled rollouts, then by the mean "
             "over the rollouts that settled")


def columns(vals: dict, merged: dict, n_scen: int, human_seed, mismatch: dict | None = None) -> dict:
    """Columns of metrics.parquet: one row per rollout. ``time_to_target_mean`` is NaN for
    a rollout that never settled on some step, ``time_to_target_unsettled`` counts those steps
    (the last two columns: the evaluator's, or reduced here from a per-step ``time_to_target``).
    ``mismatch``: name → (S,) drawn values: a column ``mismatch.<name>`` each (its scenario's value)."""
    pair = merged["pair"]
    cols = {"param_set": pair // n_scen, "scenario": pair % n_scen}
    cols["human_seed"] = np.full(pair.shape, -1 if human_seed is None else human_seed)
    for name, v in vals.items():
        cols[name] = np.asarray(v)[pair // n_scen]
    if mismatch:
        cols.update(mismatch_lib.columns({k: np.asarray(v)[pair % n_scen] for k, v in mismatch.items()}))
    steps = ("time_to_target_mean", "time_to_target_unsettled")
    for k, v in merged.items():
        if k != "pair" and k not in steps and v.ndim == 1:
            cols[k] = v
    if steps[0] in merged:
        cols[steps[0]] = np.asarray(merged[steps[0]], np.float64)
        cols[steps[1]] = np.asarray(merged[steps[1]], np.int64)
    elif "time_to_target" in merged:
        ttt = merged["time_to_target"]
        with np.errstate(all="ignore"):
            cols["time_to_target_mean"] = np.where(np.isnan(ttt).any(axis=1), np.nan, ttt.mean(axis=1))
        cols["time_to_target_unsettled"] = np.isnan(ttt).sum(axis=1)
    return cols


def summarize(cols: dict, vals: dict) -> list[dict]:
    """Per parameter set: rates (:func:`erg_jax.batch.stats.rate`) of static violation,
    contact, robot-moving contact, energy over limit, non-finite and (where there are
    steps) never settled; means (:func:`erg_jax.batch.stats.mean`) of :data:`PERFORMANCE`."""
    n_sets = len(next(iter(vals.values()))) if vals else 1  # no swept knob: the config's own set
    # each set's rows as one slice of the columns sorted by set (stable: a set's rows keep their order), so
    # that the summary costs O(rollouts), not O(sets x rollouts)
    param_set = np.asarray(cols["param_set"])
    order = np.argsort(param_set, kind="stable")
    bounds = np.searchsorted(param_set[order], np.arange(n_sets + 1))
    static_keys = [k for k in STATIC if k in cols]
    wanted = {*static_keys, "contact_count", "contact_robot_moving", "contact_energy_ratio_max", "nonfinite",
              *(k for k in PERFORMANCE if k in cols), *(("time_to_target_unsettled",) if "time_to_target_unsettled" in cols else ())}
    by_set = {k: np.asarray(cols[k])[order] for k in wanted}
    perf = {k: np.asarray(by_set[k], np.float64) for k in PERFORMANCE if k in cols}
    out = []
    for p in range(n_sets):
        sel = slice(int(bounds[p]), int(bounds[p + 1]))
        n = sel.stop - sel.start
        static = np.zeros(n, bool)
        for k in static_keys:
            static |= by_set[k][sel] > 0
        events = {
            "static_violation": static,
            "contact": by_set["contact_count"][sel] > 0,
            "robot_moving_contact": by_set["contact_robot_moving"][sel] > 0,
            "energy_over_limit": by_set["contact_energy_ratio_max"][sel] > 1.0,
            "nonfinite": by_set["nonfinite"][sel].astype(bool),
        }
        if "time_to_target_unsettled" in cols:
            events["never_settled"] = by_set["time_to_target_unsettled"][sel] > 0
        row = {"param_set": p, "parameters": {k: float(v[p]) for k, v in vals.items()}, "rollouts": n}
        row["rates"] = {k: stats.rate_of(e) for k, e in events.items()}
        row["violations_by_kind"] = {k: int((by_set[k][sel] > 0).sum()) for k in static_keys}
        row["means"] = {k: stats.mean(v[sel]) for k, v in perf.items()}
        out.append(row)
    return out


def write_table(out: pathlib.Path, vals: dict, merged: dict, n_scen: int, human_seed,
                mismatch: dict | None = None) -> dict:
    """metrics.parquet of a finished run (one row per rollout: :func:`columns`); returns the columns."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = columns(vals, merged, n_scen, human_seed, mismatch)
    table = pa.table({k: pa.array(np.asarray(v)) for k, v in cols.items()})
    files.write_with(pathlib.Path(out) / "metrics.parquet", lambda fh: pq.write_table(table, fh))
    return cols


def write_summary(out: pathlib.Path, cols: dict, vals: dict, head: dict) -> list[dict]:
    """summary.json (``head`` first: what the run was, e.g. ``{"sweep": name}``; then the
    rate and mean methods, the ranking rule, every parameter set's summary and, where model
    error was drawn, its influence) and the plots; returns the parameter sets' summary."""
    out = pathlib.Path(out)
    summary = summarize(cols, vals)
    influence = mismatch_influence(cols, falsifier_event(head["falsify"], cols) if "falsify" in head else None)
    files.write_json(out / "summary.json", {**head, "rates": stats.RATE_METHOD, "means": stats.MEAN_METHOD,
                                            "ranking": RANK_RULE, "parameter_sets": summary,
                                            **({} if influence is None else {"mismatch_influence": influence})})
    plots(out, cols, vals)
    if influence is not None:
        _influence_plot(out, influence)
    return summary


def write_results(out: pathlib.Path, name: str, vals: dict, merged: dict, n_scen: int, human_seed,
                  mismatch: dict | None = None) -> list[dict]:
    """metrics.parquet, summary.json and the plots of a finished sweep; returns the summary.
    ``mismatch``: the drawn model errors (name → (S,) values), or None."""
    cols = write_table(out, vals, merged, n_scen, human_seed, mismatch)
    return write_summary(out, cols, vals, {"sweep": name})


def _unsafe(cols: dict) -> np.ndarray:
    """(rollouts,) bool: a static violation of any kind or a contact (the summary's
    ``static_violation`` or ``contact``)."""
    bad = np.asarray(cols["contact_count"]) > 0
    for k in STATIC:
        if k in cols:
            bad = bad | (np.asarray(cols[k]) > 0)
    return bad


def _bins(x: np.ndarray) -> list[tuple[float, float, np.ndarray]]:
    """(lo, hi, member mask) of each non-empty bin of ``x``: its distinct values where it has
    at most BINS of them, else BINS quantile bins [e_i, e_i+1) (the last one closed)."""
    distinct = np.unique(x)
    if distinct.size <= BINS:
        return [(float(v), float(v), x == v) for v in distinct]
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, BINS + 1)))
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    return [(float(edges[i]), float(edges[i + 1]), idx == i) for i in range(edges.size - 1) if np.any(idx == i)]


def falsifier_event(f: dict, cols: dict) -> tuple[str, np.ndarray]:
    """A falsifier's own event (summary.json's ``falsify``) and the rollouts it counted (the
    ``violation`` column): a people search's harm, or a world search's guarded classes."""
    name = (f["event"].replace("_", " ") if f.get("people") else
            f"guarded violation ({', '.join(k.removeprefix('violation_') for k in f['guarded'])})")
    return name, np.asarray(cols["violation"], bool)


def mismatch_influence(cols: dict, own: tuple[str, np.ndarray] | None = None) -> dict | None:
    """The drawn mismatch value the unsafe rate depends on most, by :data:`INFLUENCE_RULE`:
    ``{column, event, rule, spread: {column: spread}, bins: [{lo, hi, mean, rate...}]}``
    (rates: :func:`erg_jax.batch.stats.rate`), or None where no ``mismatch.*`` column
    varies. ``own`` (a falsifier's folder): (its event's name, the rollouts it counted), so
    the section counts what the falsifier's summary counts (a sweep's event, any static
    violation or contact, put 37 of 256 beside a falsifier's 0 of 256)."""
    bad, event = (_unsafe(cols), UNSAFE) if own is None else (np.asarray(own[1], bool), own[0])
    order = [k for k in mismatch_lib.columns({f.name: np.zeros(1) for f in mismatch_lib.FIELDS}) if k in cols]
    best, spread, found = None, {}, {}
    for k in order:
        x = np.asarray(cols[k], np.float64)
        if np.ptp(x) <= 0:
            continue
        bins = [{"lo": lo, "hi": hi, "mean": float(x[m].mean()), **stats.rate_of(bad[m])} for lo, hi, m in _bins(x)]
        rates = [b["rate"] for b in bins]
        spread[k] = float(max(rates) - min(rates))
        found[k] = bins
        if best is None or spread[k] > spread[best]:
            best = k
    if best is None:
        return None
    return {"column": best, "event": event, "rule": INFLUENCE_RULE.replace(UNSAFE, event), "n": int(bad.size),
            "spread": spread,
            "bins": found[best]}


def _influence_plot(out: pathlib.Path, inf: dict) -> None:
    """mismatch.png: the unsafe rate per bin of the most influential mismatch value, with
    Clopper–Pearson 95 % intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = inf["bins"]
    x = np.asarray([r["mean"] for r in b])
    y = np.asarray([r["rate"] for r in b])
    lo = np.asarray([r["ci95"][0] for r in b])
    hi = np.asarray([r["ci95"][1] for r in b])
    unit = {f"mismatch.{f.name}": f.unit for f in mismatch_lib.FIELDS}.get(inf["column"], "")
    fig, ax = plt.subplots(figsize=(4.8, 3.4))
    ax.errorbar(x, y, yerr=[y - lo, hi - y], fmt="o-", capsize=3)
    for xi, r in zip(x, b):
        ax.annotate(f"{r['count']}/{r['n']}", (xi, r["rate"]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(f"{inf['column']} ({unit}), mean of each bin")
    ax.set_ylabel(f"rate ({stats.RATE_METHOD})")
    ax.set_title(f"{inf['event']} rate against {inf['column']} (n = {inf['n']})", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "mismatch.png", dpi=110)
    plt.close(fig)


def plots(out: pathlib.Path, cols: dict, vals: dict) -> None:
    """distributions.png, response.png and safety_performance.png of a sweep's columns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def varies(k):  # a metric worth a panel: present, with finite values that are not all equal
        x = np.asarray(cols.get(k, []), np.float64)
        x = x[np.isfinite(x)]
        return x.size > 0 and np.ptp(x) > 0

    shown = [k for k in ("time_to_target_mean", "tracking_error_integral", "min_distance", "min_wall_distance",
                         "min_dsm", "violation_wall", "violation_obstacle", "contact_energy_ratio_max",
                         "standstill_fraction") if varies(k)] or ["min_dsm"]
    fig, axes = plt.subplots(1, len(shown), figsize=(3.2 * len(shown), 2.8))
    for ax, k in zip(np.atleast_1d(axes), shown):
        x = np.asarray(cols[k], np.float64)
        v = x[np.isfinite(x)]
        # a spread of a few ulps cannot be cut into 30 bins (numpy raises): one bin then
        ax.hist(v, bins=30 if v.size and np.ptp(v) > 1e-9 * max(1.0, float(np.max(np.abs(v)))) else 1)
        never = int(x.size - v.size)
        ax.set_title(k + (f" ({never} never)" if never and k == "time_to_target_mean" else ""), fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "distributions.png", dpi=110)
    plt.close(fig)

    names = list(vals)
    if names:  # no swept knob (a falsifier's folder): no response to plot
        fig, axes = plt.subplots(len(shown), len(names), figsize=(3.2 * len(names), 2.4 * len(shown)), squeeze=False)
        for i, k in enumerate(shown):
            for j, n in enumerate(names):
                axes[i, j].scatter(cols[n], cols[k], s=4, alpha=0.5)
                axes[i, j].set_xlabel(n, fontsize=8)
                axes[i, j].set_ylabel(k, fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "response.png", dpi=110)
        plt.close(fig)

    if "time_to_target_mean" in cols or "tracking_error_integral" in cols:
        perf = "time_to_target_mean" if np.isfinite(np.asarray(cols.get("time_to_target_mean", [np.nan]))).any() \
            else "tracking_error_integral"
        dist = np.asarray(cols["min_distance"], np.float64)
        fig, ax = plt.subplots(figsize=(4.5, 3.5))
        ax.scatter(cols[perf], dist if np.isfinite(dist).any() else cols["min_dsm"], s=4, alpha=0.5)
        ax.set_xlabel(perf)
        ax.set_ylabel("min_distance (m)" if np.isfinite(dist).any() else "min_dsm")
        ax.set_title("safety against performance", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "safety_performance.png", dpi=110)
        plt.close(fig)


def rank_key(row: dict, perf: str) -> tuple:
    """Sort key of a summary row, best first, by ``perf`` (see the module docstring):
    (never-settled count, mean) for time to target, else (0, mean); no mean sorts last."""
    m = row["means"].get(perf, {}).get("mean")
    never = row["rates"]["never_settled"]["count"] if perf == "time_to_target_mean" and "never_settled" in row["rates"] \
        else 0
    return (never, np.inf if m is None else m)


def report_data(folder, *, max_robot_moving_rate: float = 0.0, max_energy_rate: float = 0.0,
                all_kinds: bool = False, top: int = 5) -> dict:
    """What the reports show, as data: the header, the stated constraints, the best
    parameter sets meeting them (by :func:`rank_key`) and the worst rollouts by each
    metric of :data:`WORST`."""
    import pyarrow.parquet as pq

    folder = pathlib.Path(folder)
    man = store.manifest(folder, store.RESULTS)
    falsify = man["command"] == store.FALSIFY
    if not (folder / "summary.json").is_file() or not (folder / "metrics.parquet").is_file():
        raise ErgJaxError(f"{folder}: the {'run' if falsify else 'sweep'} is not complete (no summary.json / "
                          f"metrics.parquet); run it again with --resume")
    whole = json.loads((folder / "summary.json").read_text())
    summary = whole["parameter_sets"]
    cols = pq.read_table(folder / "metrics.parquet").to_pydict()
    kinds = list(STATIC) if all_kinds else guarded(man["resolved_base"]["erg"]["dsm"])
    perf = "time_to_target_mean" if any(r["means"].get("time_to_target_mean", {}).get("mean") is not None
                                        for r in summary) else "tracking_error_integral"
    plan = man["plan"]
    feasible = []
    for r in summary:
        ok = all(r["violations_by_kind"].get(k, 0) == 0 for k in kinds)
        ok &= r["rates"]["robot_moving_contact"]["rate"] <= max_robot_moving_rate
        ok &= r["rates"]["energy_over_limit"]["rate"] <= max_energy_rate
        ok &= r["rates"]["nonfinite"]["count"] == 0
        if ok and r["means"].get(perf, {}).get("mean") is not None:
            feasible.append(r)
    feasible.sort(key=lambda r: rank_key(r, perf))
    worst = []
    for metric, which in ((("harm_margin", "lowest"), ("guarded_margin", "lowest"), ("plant_margin", "lowest"))
                          if falsify else ()) + WORST:
        if metric not in cols:
            continue
        x = np.asarray([np.nan if v is None else v for v in cols[metric]], np.float64)
        fin = np.isfinite(x)
        if metric.startswith("violation") or metric == "contact_energy_ratio_max":
            fin &= x > 0
        never = np.isnan(x) if metric in NAN_IS_WORST else np.zeros(x.shape, bool)  # the worst of all: first
        if not (fin.any() or never.any()):
            continue
        key = np.where(fin, x if which == "lowest" else -x, np.inf)
        order = np.concatenate([np.flatnonzero(never), [i for i in np.argsort(key, kind="stable") if fin[i]]])
        order = order[:top].astype(int)
        worst.append({"metric": metric, "which": which, "rollouts": [
            {"param_set": int(cols["param_set"][i]), "scenario": int(cols["scenario"][i]),
             "value": None if never[i] else float(x[i]), **({"note": NEVER} if never[i] else {})} for i in order],
            **({"note": f"a rollout in which a step {NEVER} (NaN) is the worst: listed first"} if never.any() else {})})
    distance = {}  # per parameter set: its rollouts' per-rollout minimum distances, their smallest and mean
    if "min_distance" in cols:
        dist = np.asarray([np.nan if v is None else v for v in cols["min_distance"]], np.float64)
        sets = np.asarray(cols["param_set"])
        for r in summary:
            x = dist[sets == r["param_set"]]
            x = x[np.isfinite(x)]
            distance[r["param_set"]] = {"worst": float(x.min()) if x.size else None,
                                        "mean": float(x.mean()) if x.size else None}
    guards = "" if all_kinds else " (the limits the base config's DSM guards; `--all-kinds` for every limit)"
    inf = whole.get("mismatch_influence")
    return {
        "title": f"Falsification report: {man['config']} ({man['method']}, seed {man['seed']})" if falsify
                 else f"Sweep report: {man['sweep_file']}",
        "plan": f"{plan['parameter_sets']} parameter sets × {plan['scenarios']} scenarios = {plan['pairs']} rollouts; "
                f"{man['backend']} plant, {man['dtype']}; {man.get('device', {}).get('device_kind', '?')}; "
                f"{man.get('date', '?')}.",
        "constraints": [
            f"no static violation of: {', '.join(k.removeprefix('violation_') for k in kinds)}" + guards,
            f"robot-moving contact rate ≤ {max_robot_moving_rate:g}, energy-over-limit rate ≤ {max_energy_rate:g}",
            "no non-finite values"],
        "ranking": f"by mean {perf}" + (f"; {RANK_RULE}" if perf == "time_to_target_mean" else ""),
        "intervals": f"rates: {stats.RATE_METHOD} (count/n [low, high]; 0 of n also gives the one-sided 95 % "
                     f"upper bound after ≤); means: {stats.MEAN_METHOD} over n rollouts",
        "perf": perf, "n_sets": len(summary), "feasible": feasible[:top], "n_feasible": len(feasible), "worst": worst,
        "distance": distance,
        "mismatch": None if inf is None else influence_text(inf),
        "falsify": falsify_text(whole["falsify"]) if falsify and "falsify" in whole else None,
    }


def falsify_text(f: dict) -> list[str]:
    """Lines of a falsifier's result (``summary.json``'s ``falsify``): the violation rate
    of the guarded limits with its exact interval, per-class counts, the worst margin and
    the rollouts until the first violation."""
    w = f["worst"]
    first = f["first_violation_after"]
    if f.get("people"):
        return [
            (f"{f['method']} search of {f['n']} people × model error (seed {f['seed']}, d = {f['space']['dimension']}) "
             f"for {f['event']}: {f['rule']}."),
            f"Harmed: {stats.format_rate(f['violation'])} ({f['violation']['method']}; the rate of a search, not of "
            f"the people: an estimate is erg-jax estimate's).",
            (f"Worst {f['score']}: {w['harm_margin']:.4g} at scenario {w['scenario']} "
             f"(`erg-jax replay DIR --param-set 0 --scenario {w['scenario']}`)."),
            "First harm: " + ("none" if first is None else f"after {first} rollouts") + ".",
        ]
    lines = [
        (f"{f['method']} search of {f['n']} static worlds (seed {f['seed']}) for a violation of the limits the "
         f"config's DSM guards ({', '.join(k.removeprefix('violation_') for k in f['guarded'])}); worlds: "
         f"{f['worlds']}."),
        f"Violation rate: {stats.format_rate(f['violation'])} ({f['violation']['method']}).",
        "Per class: " + (", ".join(f"{k.removeprefix('violation_')} {n}" for k, n in f["by_class"].items() if n)
                         or "none") + (f"; non-finite rollouts {f['nonfinite']}" if f["nonfinite"] else "") + ".",
        (f"Worst guarded margin: {w['guarded_margin']:.4g} ({w['class'].removeprefix('violation_')}) in world "
         f"{w['scenario']} (`erg-jax replay DIR --param-set 0 --scenario {w['scenario']}`)."),
        "First violation: " + ("none" if first is None else f"after {first} rollouts") + ".",
    ]
    return lines


def influence_text(inf: dict) -> str:
    """One paragraph: which mismatch value the unsafe rate depends on most, the rule, and
    its rate per bin (count/n [Clopper–Pearson 95 %])."""
    per = "; ".join(f"[{b['lo']:.4g}, {b['hi']:.4g}]: {stats.format_rate(b)}" for b in inf["bins"])
    if inf["spread"][inf["column"]] == 0:
        return (f"No drawn mismatch value changes the {inf['event']} rate: every bin of every value has the same rate "
                f"(n = {inf['n']} rollouts; {inf['column']} is shown, the first varying one). Rule: {inf['rule']}. "
                f"Per bin: {per}.")
    return (f"The {inf['event']} rate depends most on {inf['column']} (spread {inf['spread'][inf['column']]:.2f} over "
            f"n = {inf['n']} rollouts). Rule: {inf['rule']}. Per bin: {per}.")


def worst_value(r: dict) -> str:
    """A worst rollout's value as the reports print it ("never settled" for NaN)."""
    return r.get("note", "—") if r["value"] is None else f"{r['value']:.4g}"


def best_rows(d: dict) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the best-settings table of :func:`report_data`'s ``d``, as strings."""
    perf = d["perf"]
    names = list(d["feasible"][0]["parameters"]) if d["feasible"] else []
    never = perf == "time_to_target_mean"
    head = ["set", *names, f"{perf} (95 % CI, n)", *(["never settled"] if never else []), *DISTANCE_COLUMNS,
            "contact rate (Clopper–Pearson 95 %)"]
    out = []
    for r in d["feasible"]:
        out.append([str(r["param_set"]), *(f"{r['parameters'][n]:.4g}" for n in names),
                    stats.format_mean(r["means"][perf]),
                    *([stats.format_rate(r["rates"]["never_settled"])] if never else []),
                    *distance_cells(d, r["param_set"]), stats.format_rate(r["rates"]["contact"])])
    return head, out


#: the two distance columns of a report: the smallest of a set's per-rollout minima, and their mean
DISTANCE_COLUMNS = ("worst min distance (m)", "mean min distance (m)")


def distance_cells(d: dict, param_set: int) -> list[str]:
    """The :data:`DISTANCE_COLUMNS` cells of one parameter set of :func:`report_data`'s ``d``:
    the smallest robot–human distance any of its rollouts came to, and the mean over its
    rollouts of each rollout's smallest distance ("—" where there is none)."""
    row = d.get("distance", {}).get(param_set, {})
    return ["—" if row.get(k) is None else f"{row[k]:.3f}" for k in ("worst", "mean")]


def markdown(folder, *, max_robot_moving_rate: float = 0.0, max_energy_rate: float = 0.0, all_kinds: bool = False,
             top: int = 5) -> str:
    """Markdown: the best parameter sets under the stated safety constraints and the
    worst rollouts (with what re-simulates each alone). Also written to ``folder/report.md``."""
    folder = pathlib.Path(folder)
    d = report_data(folder, max_robot_moving_rate=max_robot_moving_rate, max_energy_rate=max_energy_rate,
                    all_kinds=all_kinds, top=top)
    lines = [f"# {d['title']}", "", d["plan"], ""]
    if d.get("falsify"):
        lines += ["## Falsification", ""] + [f"- {x}" for x in d["falsify"]] + [""]
    lines += ["## Safety constraints", ""]
    lines += [f"- {c}" for c in d["constraints"]] + [""]
    lines += [f"## Best settings ({d['n_feasible']} of {d['n_sets']} sets meet the constraints; {d['ranking']})", "",
              f"Intervals: {d['intervals']}.", ""]
    if d["feasible"]:
        head, body = best_rows(d)
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|---" * len(head) + "|")
        lines += ["| " + " | ".join(row) + " |" for row in body]
    else:
        lines.append("No parameter set meets the constraints.")
    if d["mismatch"]:
        lines += ["", "## Model error", "", d["mismatch"], "", "Plot: `mismatch.png`."]
    lines += ["", "## Worst rollouts", "",
              "Re-simulate one alone: `erg-jax replay DIR --param-set P --scenario S` (same setting, same seed).", ""]
    for w in d["worst"]:
        lines.append(f"**{w['metric']}** ({w['which']}" + (f"; {w['note']}" if "note" in w else "") + "): " + "; ".join(
            f"P {r['param_set']} S {r['scenario']} → {worst_value(r)}" for r in w["rollouts"]))
        lines.append("")
    lines += ["## Recordings", ""]
    recs = recordings(folder)
    if recs:
        lines += ["Open with the rerun viewer (`rerun FILE.rrd`).", ""]
        lines += [f"- [viz/{r['file']}](viz/{r['file']}): {r['by']} rank {r['rank']}, P {r['param_set']} "
                  f"S {r['scenario']}" + ("" if r["match"] else " (its re-simulation differs from the stored metrics)")
                  for r in recs]
    else:
        lines.append("None yet: `erg-jax viz DIR --worst 3 --by min_distance` writes them (and refreshes this report).")
    options = {"max_robot_moving_rate": max_robot_moving_rate, "max_energy_rate": max_energy_rate,
               "all_kinds": all_kinds, "top": top}
    lines += ["", f"<!-- {OPTIONS_MARK} {json.dumps(options)} -->"]  # what `erg-jax viz` writes it again with
    text = "\n".join(lines) + "\n"
    files.write_text(folder / "report.md", text)
    return text


#: how report.md and report.html record the options they were written with (``erg-jax viz`` rewrites them)
OPTIONS_MARK = "erg-jax report options:"


def written_options(path) -> dict | None:
    """The options a report file (report.md or report.html) was written with, or None if it
    records none."""
    import re

    m = re.search(re.escape(OPTIONS_MARK) + r" (\{.*?\})", pathlib.Path(path).read_text())
    return None if m is None else json.loads(m[1])


def recordings(folder) -> list[dict]:
    """The recordings of ``folder/viz/index.json`` (``erg-jax viz``) whose files exist, as
    listed there (file, by, rank, param_set, scenario, value, match, ...)."""
    index = pathlib.Path(folder) / "viz" / "index.json"
    if not index.is_file():
        return []
    return [r for r in json.loads(index.read_text())["recordings"] if (index.parent / r["file"]).is_file()]
