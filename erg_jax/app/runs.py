"""``erg-jax run``: one rollout's results folder, its time series and its plot (like the paper's Fig. 4/6/8)."""

from __future__ import annotations

import csv
import pathlib
import sys

import numpy as np

from erg_jax.law.params import DSM_TERMS
from erg_jax.output import printer
from erg_jax.sim.rollout import VIOLATIONS

__all__ = ["run_experiment", "plot_rollout", "write_timeseries"]


def _np(record) -> dict:
    return {k: np.asarray(v) for k, v in vars(record).items()}


def write_timeseries(record, directory: pathlib.Path) -> list[pathlib.Path]:
    """Write ``timeseries.npz`` (every record field) and ``timeseries.csv`` (flat columns)."""
    r = _np(record)
    npz = directory / "timeseries.npz"
    np.savez_compressed(npz, **r)
    cols: list[tuple[str, np.ndarray]] = [("t", r["t"])]
    for field in ("q", "qd", "q_v", "q_r", "tau_cmd", "tau_applied"):
        cols += [(f"{field}_{j + 1}", r[field][:, j]) for j in range(r[field].shape[1])]
    cols += [("delta", r["delta"]), ("delta_raw", r["delta_raw"]), ("energy", r["energy"])]
    cols += [(f"dsm_{name}", r["dsm_terms"][:, i]) for i, name in enumerate(DSM_TERMS)]
    cols += [(f"ee_{a}", r["ee_pos"][:, i]) for i, a in enumerate("xyz")]
    cols += [(f"ee_twist_{a}", r["ee_twist"][:, i]) for i, a in enumerate(("vx", "vy", "vz", "wx", "wy", "wz"))]
    for field, label in (("wall_dist", "wall"), ("sphere_dist", "sphere"), ("capsule_dist", "capsule")):
        cols += [(f"{label}{j + 1}_distance", r[field][:, j]) for j in range(r[field].shape[1])]
    # the closest over each period's 1 kHz plant steps, and the contact onsets there
    cols += [(f"wall{j + 1}_distance_min", r["wall_min"][:, j]) for j in range(r["wall_min"].shape[1])]
    n_s = r["sphere_dist"].shape[1]
    names = [f"sphere{j + 1}" for j in range(n_s)] + [f"capsule{j + 1}" for j in range(r["capsule_dist"].shape[1])]
    cols += [(f"{nm}_distance_min", r["contact_dist_min"][:, j]) for j, nm in enumerate(names)]
    cols += [(f"{nm}_onsets", r["contact_onsets"][:, j]) for j, nm in enumerate(names)]
    cols += [(name, r["violation"][:, i]) for i, name in enumerate(VIOLATIONS)]
    cols += [("nonfinite", r["nonfinite"].astype(int))]
    path = directory / "timeseries.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([c[0] for c in cols])
        data = np.stack([np.asarray(c[1], dtype=np.float64) for c in cols], axis=1)
        for row in data:
            w.writerow([f"{x:.9g}" for x in row])
    return [npz, path]


def plot_rollout(record, path: pathlib.Path, title: str = "") -> pathlib.Path:
    """q (solid), q_v (dashed), q_r (dotted) per joint; Δ and each κ-scaled DSM term;
    wall distances if any. Saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = _np(record)
    t = r["t"]
    has_obst = r["wall_dist"].shape[1] + r["sphere_dist"].shape[1] + r["capsule_dist"].shape[1] > 0
    nrows = 3 if has_obst else 2
    fig, axes = plt.subplots(nrows, 1, figsize=(11, 3.2 * nrows + 0.6), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    ax = axes[0]
    for j in range(r["q"].shape[1]):
        c = colors[j % len(colors)]
        ax.plot(t, r["q"][:, j], color=c, lw=1.4, label=f"q{j + 1}")
        ax.plot(t, r["q_v"][:, j], color=c, lw=1.0, ls="--")
        ax.plot(t, r["q_r"][:, j], color=c, lw=0.8, ls=":")
    ax.set_ylabel("joint angle (rad)")
    ax.set_title((title + "\n" if title else "") + "q (solid), applied reference q_v (dashed), target q_r (dotted)")
    ax.legend(ncol=7, fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)

    ax = axes[1]
    terms = r["dsm_terms"]
    for i, name in enumerate(DSM_TERMS):
        col = terms[:, i]
        if np.all(~np.isfinite(col)):
            continue  # term switched off
        ax.plot(t, col, lw=1.0, label=f"κΔ {name}")
    ax.plot(t, r["delta"], color="k", lw=1.8, label="Δ (applied)")
    ax.axhline(0.0, color="r", lw=0.8)
    finite = terms[np.isfinite(terms)]
    hi = float(np.percentile(finite, 99)) if finite.size else 1.0
    ax.set_ylim(min(-0.05 * hi, float(np.min(r["delta_raw"])) * 1.05 if np.isfinite(r["delta_raw"]).all() else 0), hi * 1.1)
    ax.set_ylabel("DSM")
    ax.legend(ncol=5, fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)

    if has_obst:
        ax = axes[2]
        for field, label in (("wall_dist", "wall"), ("sphere_dist", "sphere"), ("capsule_dist", "capsule")):
            for j in range(r[field].shape[1]):
                ax.plot(t, r[field][:, j], lw=1.2, label=f"{label} {j + 1}")
        ax.axhline(0.0, color="r", lw=0.8)
        ax.set_ylabel("robot–obstacle distance (m)")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_experiment(cfg, out: pathlib.Path, *, overrides=(), force: bool = False, quiet: bool = False) -> dict:
    """Simulate ``cfg`` once and write the results folder ``out`` (all of it or nothing:
    :func:`erg_jax.files.replace_folder`). Returns the metrics as written to metrics.json."""
    import time

    import jax

    from erg_jax import config as config_lib
    from erg_jax import files, provenance
    from erg_jax.batch.results import store
    from erg_jax.sim import metrics
    from erg_jax.sim import rollout as rollout_lib

    out = pathlib.Path(out)
    store.check_folder(out, store.COMPLETE if out.exists() else None, force=force)  # written whole: complete or absent
    ex = config_lib.build(cfg)
    say = printer(quiet, sys.stdout)
    say(f"erg-jax run {cfg.name}: {cfg.scenario['duration']} s, backend {ex.backend}, {cfg.plant['dtype']}, "
        f"device {jax.devices()[0].device_kind}")
    fn = jax.jit(rollout_lib.rollout, static_argnums=3)
    t0 = time.perf_counter()
    compiled = fn.lower(ex.params, ex.world, jax.random.key(0), ex.shape).compile()
    t_compile = time.perf_counter() - t0
    say(f"  compiled in {t_compile:.1f} s")
    t0 = time.perf_counter()
    record = jax.block_until_ready(compiled(ex.params, ex.world, jax.random.key(0)))
    t_run = time.perf_counter() - t0
    say(f"  simulated in {t_run:.2f} s ({cfg.scenario['duration'] / t_run:.1f}x real time)")
    m = metrics.to_json(metrics.summarize(
        record, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg, ex.body_mass, ex.energy_limit,
        cfg.metrics["moving_threshold"],
    ))
    m["geometry"] = config_lib.geometry(cfg)
    if cfg.pose_reference is not None:
        if cfg.pose_reference["kind"] == "plate":  # a moving target has no "steps": see tracking_error_integral
            m["time_to_target"] = None
        m["ik_failures"] = ex.ik_failures
    with files.replace_folder(out) as tmp:
        write_timeseries(record, tmp)
        plot_rollout(record, tmp / "plot.png", title=f"{cfg.name}: {cfg.description}")
        files.write_json(tmp / "metrics.json", m, allow_nan=False)
        files.write_json(tmp / "manifest.json", {
            "command": "erg-jax run", "config_file": cfg.source, "overrides": list(overrides), "config": cfg.as_dict(),
            "backend": ex.backend, "dtype": cfg.plant["dtype"], **provenance.stamp(),
            "wall_time_s": {"compile": t_compile, "run": t_run}, "units": metrics.METRIC_UNITS,
            "geometry": m["geometry"],
            "files": ["metrics.json", "timeseries.npz", "timeseries.csv", "plot.png"],
        }, allow_nan=False)
    say(f"  wrote {out}/ (metrics.json, manifest.json, timeseries.npz/.csv, plot.png)")
    return m
