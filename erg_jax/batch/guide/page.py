"""The guide's figures and its one self-contained page, ``DIR/guide.html`` (:mod:`erg_jax.batch.guide.procedure`).

The steps come in as an argument (:class:`erg_jax.batch.guide.steps.Step`: name, guideline,
title, knobs and the columns a figure plots): this module imports nothing of the guide's
(the guide imports it).

Each step's figure is a response curve over its candidates (intervals where the step
measures a mean over people: Student-t 95 %), the chosen candidate marked; step 1's is the
front of settling time against flange stiffness. The page embeds every figure as PNG data,
and holds the summary table (each knob: the config's value, the guide's, the measured
effect on validation), each step's candidate table, choice and reason, the validation
with its intervals, and the provenance. A small script marks any image that fails to load,
on the page and in ``<body data-images-loaded="N/M">`` (as ``erg-jax report --html``).
"""

from __future__ import annotations

import base64
import html
import json
import pathlib

import numpy as np

from erg_jax import files
from erg_jax.batch.results import report

__all__ = ["plot_step", "render", "write"]

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td.l, th.l { text-align: left; }
tr.chosen td { background: #e8f4e8; font-weight: bold; }
img { max-width: 100%; border: 1px solid #ddd; }
.bad { color: #b00; font-weight: bold; } .reason { background: #f7f7f0; padding: 0.5em 1em; }
"""

def _num(v):
    return np.nan if v is None else float(v)


def plot_step(step, result: dict, path: pathlib.Path) -> str:
    """Write the step's figure to ``path``; returns its file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result["table"]
    x = np.asarray([_num(v) for v in t[step.x]])
    i = result["index"]
    curves = [c for c in step.ys if c[0] in t]
    fig, axes = plt.subplots(1, len(curves), figsize=(4.6 * len(curves), 3.4), squeeze=False)
    fmt = "o" if step.name == "pd" else "o-"  # step 1: a front of candidates, not a curve
    for ax, (col, lo, hi, label) in zip(axes[0], curves):
        y = np.asarray([_num(v) for v in t[col]])
        y = np.where(np.isfinite(y), y, np.nan)
        order = np.argsort(x)
        if lo and hi and lo in t and hi in t:  # an interval (or a range) around each point
            ylo = np.asarray([_num(v) for v in t[lo]])
            yhi = np.asarray([_num(v) for v in t[hi]])
            err = np.nan_to_num(np.stack([np.clip(y - ylo, 0, None), np.clip(yhi - y, 0, None)]))
            ax.errorbar(x[order], y[order], yerr=err[:, order], fmt=fmt, capsize=3, label=label)
        else:
            ax.plot(x[order], y[order], fmt, label=label)
        if np.isfinite(y[i]):
            ax.plot([x[i]], [y[i]], "r*", ms=14, label="chosen")
        else:
            ax.axvline(x[i], color="r", ls="--", label="chosen")
        if step.log_x and np.all(x[np.isfinite(x)] > 0):
            ax.set_xscale("log")
        ax.set_xlabel(step.x)
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    if step.name == "pd":  # the front: settling time against stiffness, each candidate labelled
        ax = axes[0][0]
        for j in range(len(x)):
            ax.annotate(f"K_P×{t['kp_scale'][j]:.2g}, K_D×{t['kd_factor'][j]:.2g}√", (x[j], _num(t["settling_s"][j])), fontsize=7,
                        textcoords="offset points", xytext=(3, 3))
    fig.suptitle(f"Guideline {step.guideline}: {step.title}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path.name


def _table(head, rows, left=1, chosen=None) -> str:
    e = html.escape
    th = "".join(f'<th class="l">{e(h)}</th>' if i < left else f"<th>{e(h)}</th>" for i, h in enumerate(head))
    body = ""
    for r_i, r in enumerate(rows):
        cls = ' class="chosen"' if r_i == chosen else ""
        body += f"<tr{cls}>" + "".join(f'<td class="l">{e(str(c))}</td>' if i < left else f"<td>{e(str(c))}</td>"
                                       for i, c in enumerate(r)) + "</tr>"
    return f"<table><tr>{th}</tr>{body}</table>"


def _cell(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _img(path: pathlib.Path, alt: str) -> str:
    if not path.is_file():
        return f'<p class="bad">figure missing: {html.escape(path.name)}</p>'
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def render(out, state: dict, ctx, steps, results: dict) -> str:
    """The page's HTML: ``state`` (the guide's state.json, with its summary, validation and
    manifest), ``ctx`` (the run's :class:`~erg_jax.batch.guide.context.Context`), and each of
    ``steps`` that has an entry in ``results`` (step name → its stored result), in order."""
    from erg_jax.batch import stats

    out = pathlib.Path(out)
    e = html.escape
    val = state.get("validation", {})
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>erg-jax guide: {e(ctx.cfg.name)}</title>"
             f"<style>{_STYLE}</style><script>{report.IMAGE_CHECK_JS}</script></head><body>",
             f"<h1>erg-jax guide: {e(ctx.cfg.name)}</h1>",
             f"<p>The paper's eight tuning guidelines (Sec. 5.2), each run as a measurement that fixes its knobs before "
             f"the next. Config <code>{e(str(ctx.path))}</code>, budget <b>{e(ctx.budget.name)}</b>, model error "
             f"<b>{e(ctx.mismatch_name)}</b>, preference w = {ctx.prefer:g} (1 = fast, 0 = soft), stated sensing range "
             f"{ctx.sensing_range:g} m. Steps took {state.get('steps_seconds', 0):.0f} s in the last call"
             + (f" (resumed {len(state['resumed'])} time(s))" if state.get("resumed") else "")
             + f", validation {state.get('validation_seconds', 0) or 0:.0f} s. The chosen setting is "
             f"<code>tuned.toml</code> (<code>erg-jax drive CONFIG --tuned tuned.toml</code>).</p>",
             "<h2>Summary</h2>"]
    rows = [[r["guideline"], r["knobs"], r["paper"], r["guide"], r["effect"]] for r in state.get("summary", [])]
    parts.append(_table(["guideline", "knobs", "config (paper)", "guide", "effect on validation (guide − guide with "
                         "this step at the config's value; paired, 95 %)"], rows, left=5))
    g, p = val.get("variants", {}).get("guide"), val.get("variants", {}).get("config (paper)")
    if g and p:
        vrows = []
        for label, v in (("config (paper)", p), ("guide", g)):
            vrows.append([label, stats.format_mean(v["tracking_error"], 4) if "tracking_error" in v else "—",
                          stats.format_rate(v["unsafe"]) if "unsafe" in v else "—",
                          stats.format_rate(v["robot_moving_contact"]) if "robot_moving_contact" in v else "—",
                          stats.format_mean(v["min_distance"], 3) if "min_distance" in v else "—",
                          stats.format_rate(v["fail_safe"]) if "fail_safe" in v else "—",
                          stats.format_mean(v["time_to_target"], 3) if "time_to_target" in v else "—"])
        parts.append(f"<h2>Validation</h2><p>On {e(str(val.get('people')))} and {e(str(val.get('free')))}, none of "
                     f"them seen by the steps (other seeds). Unsafe = a guarded plant violation, a contact with the "
                     f"robot moving or over the ISO/TS 15066 energy, or a non-finite rollout. Rates: "
                     f"{stats.RATE_METHOD}; means: {stats.MEAN_METHOD}.</p>")
        parts.append(_table(["setting", "tracking error (rad·s)", "unsafe", "robot-moving contact", "min distance (m)",
                             "obstacle-free: fail-safe", "obstacle-free: time to target (s)"], vrows))
    for step in steps:
        if step.name not in results:
            continue
        r = results[step.name]
        t = r["table"]
        cols = list(t)
        parts.append(f"<h2>Guideline {e(step.guideline)}: {e(step.title)}</h2>")
        parts.append(f"<p>Knobs: <code>{e(', '.join(step.knobs))}</code>; {len(r['candidates'])} candidates; measured "
                     f"in {r['seconds']:.0f} s.</p>")
        parts.append(_img(out / "figures" / r["figure"], f"step {step.name}"))
        parts.append(_table(cols, [[_cell(t[c][j]) for c in cols] for j in range(len(r["candidates"]))], left=1,
                            chosen=r["index"]))
        choice = {k: v for k, v in r["choice"].items() if not k.startswith("_")}
        parts.append(f"<p class='reason'><b>Chosen:</b> {e(json.dumps(choice))}<br><b>Why:</b> {e(r['reason'])}</p>")
    man = state.get("manifest", {})
    parts.append("<h2>Provenance</h2><pre>" + e(json.dumps({k: man.get(k) for k in ("versions", "git", "device", "date")},
                                                          indent=1, default=str)) + "</pre>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write(out, state: dict, ctx, steps, results: dict) -> pathlib.Path:
    """Write :func:`render`'s page to ``out/guide.html``; returns its path."""
    out = pathlib.Path(out)
    return files.write_text(out / "guide.html", render(out, state, ctx, steps, results))
