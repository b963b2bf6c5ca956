"""A self-contained HTML report of a sweep results folder (``erg-jax report DIR --html``).

One file, ``DIR/report.html``: the sweep's plots embedded as PNG data (no file
beside it is needed to see them), the best settings under the stated
constraints, every parameter set's rates with exact Clopper–Pearson 95 %
intervals and n (:mod:`erg_jax.batch.stats`), the worst rollouts with the
command that re-simulates each alone (``erg-jax replay``), and links to the
rerun recordings of ``erg-jax viz`` (``DIR/viz/index.json``), relative so the
folder can be moved. A small script marks any image that fails to load, on
the page and in ``<body data-images-loaded="N/M">``. A sweep with ``[mismatch]``
also gets its unsafe rate against the most influential drawn model error, with
the rule that chose it (:func:`erg_jax.batch.results.report.mismatch_influence`).
"""

from __future__ import annotations

import base64
import html
import json
import pathlib
import re

from erg_jax import files
from erg_jax.batch import stats
from erg_jax.batch.results import report

__all__ = ["write", "render", "refresh", "PLOTS"]

#: The sweep's plots, in the order shown (those that exist).
PLOTS = (("safety_performance.png", "Safety against performance"), ("response.png", "Response to each swept parameter"),
         ("distributions.png", "Metric distributions"),
         ("mismatch.png", "Unsafe rate (static violation or contact) against the most influential model error"))

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td.l, th.l { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; }
code { background: #f5f5f5; padding: 0 0.2em; }
.bad { color: #b00; font-weight: bold; }
figure { margin: 1em 0 2em; }
"""

def _table(head, rows, left=0) -> str:
    e = html.escape
    th = "".join(f'<th class="l">{e(h)}</th>' if i < left else f"<th>{e(h)}</th>" for i, h in enumerate(head))
    body = "".join("<tr>" + "".join(f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>" for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _code(text: str) -> str:
    """Markdown's `inline code` as <code> (in already escaped text)."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", text)


def render(folder, **constraints) -> str:
    """The page as a string (see the module docstring); ``constraints`` as for
    :func:`erg_jax.batch.results.report.report_data`."""
    folder = pathlib.Path(folder)
    d = report.report_data(folder, **constraints)
    summary = json.loads((folder / "summary.json").read_text())["parameter_sets"]
    e = html.escape
    recs = report.recordings(folder)
    by_pair = {}
    for r in recs:
        by_pair.setdefault((r["param_set"], r["scenario"]), []).append(r)

    parts = [f"<h1>{e(d['title'])}</h1>", f"<p>{e(d['plan'])}</p>", "<h2>Safety constraints</h2><ul>"]
    parts += [f"<li>{_code(e(c))}</li>" for c in d["constraints"]] + ["</ul>"]
    parts.append(f"<h2>Best settings ({d['n_feasible']} of {d['n_sets']} sets meet the constraints; "
                 f"{e(d['ranking'])})</h2>")
    parts.append(f"<p>Intervals: {e(d['intervals'])}.</p>")
    if d["feasible"]:
        head, body = report.best_rows(d)
        parts.append(_table(head, [[e(c) for c in row] for row in body]))
    else:
        parts.append("<p>No parameter set meets the constraints.</p>")

    parts.append("<h2>Plots</h2>")
    if d.get("mismatch"):
        parts.append(f"<p>Model error: {e(d['mismatch'])}</p>")
    for name, caption in PLOTS:
        path = folder / name
        if path.is_file():
            data = base64.b64encode(path.read_bytes()).decode("ascii")
            parts.append(f'<figure><img alt="{e(caption)}" src="data:image/png;base64,{data}">'
                         f"<figcaption>{e(caption)} ({e(name)})</figcaption></figure>")

    parts.append("<h2>Worst rollouts</h2><p>Re-simulate one alone: <code>erg-jax replay DIR --param-set P --scenario S</code>; "
                 "record the worst by any metric: <code>erg-jax viz DIR --worst K --by METRIC</code>.</p>")
    rows = []
    for w in d["worst"]:
        for r in w["rollouts"]:
            links = " ".join(f'<a href="viz/{e(x["file"])}">{e(x["file"])}</a>'
                             for x in by_pair.get((r["param_set"], r["scenario"]), []))
            rows.append([e(w["metric"]), e(w["which"]), str(r["param_set"]), str(r["scenario"]), e(report.worst_value(r)),
                         f"<code>erg-jax replay {e(str(folder))} --param-set {r['param_set']} --scenario {r['scenario']}</code>",
                         links or "—"])
    parts.append(_table(["metric", "worst is", "set", "scenario", "value", "re-run", "recording"], rows, left=2)
                 if rows else "<p>No rollout has a finite value of these metrics.</p>")

    parts.append("<h2>Recordings</h2>")
    if recs:
        parts.append("<p>Open with the rerun viewer (<code>rerun FILE.rrd</code>).</p>")
        parts.append(_table(["file", "by", "rank", "set", "scenario", "value", "re-simulation"], [
            [f'<a href="viz/{e(r["file"])}">{e(r["file"])}</a>', e(r["by"]), str(r["rank"]), str(r["param_set"]),
             str(r["scenario"]), "—" if r["value"] is None else f"{r['value']:.4g}",
             "equals the stored metrics" if r["match"]
             else '<span class="bad">differs: ' + e("; ".join(r["mismatch"])) + "</span>"] for r in recs], left=2))
    else:
        parts.append("<p>None yet: <code>erg-jax viz DIR --worst 3 --by min_distance</code> writes them.</p>")

    parts.append("<h2>Every parameter set</h2>")
    names = list(summary[0]["parameters"]) if summary else []
    perf = d["perf"]
    never = perf == "time_to_target_mean"
    rows = []
    for r in summary:
        rates = r["rates"]
        rows.append([str(r["param_set"]), *(f"{r['parameters'][k]:.4g}" for k in names),
                     *(e(stats.format_rate(rates[k])) for k in ("static_violation", "contact", "robot_moving_contact",
                                                                "energy_over_limit")),
                     *([e(stats.format_rate(rates["never_settled"]))] if never else []),
                     e(stats.format_mean(r["means"][perf])) if perf in r["means"] else "—",
                     *report.distance_cells(d, r["param_set"])])
    parts.append(_table(["set", *names, "static violation (Clopper–Pearson 95 %)", "contact", "robot-moving contact",
                         "energy over limit", *(["never settled"] if never else []), f"mean {perf} (95 % CI, n)",
                         *report.DISTANCE_COLUMNS], rows))
    body = "\n".join(parts)
    options = html.escape(json.dumps(constraints, sort_keys=True), quote=False)
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{e(d['title'])}</title>"
            f"<style>{_STYLE}</style><script>{report.IMAGE_CHECK_JS}</script></head>\n<body>\n{body}\n"
            f"<!-- {report.OPTIONS_MARK} {options} -->\n</body></html>\n")


def write(folder, **constraints) -> pathlib.Path:
    """Write ``folder/report.html`` atomically (recording ``constraints``, so :func:`refresh`
    writes it again as it was asked for); returns its path."""
    folder = pathlib.Path(folder)
    text = render(folder, **constraints)
    return files.write_text(folder / "report.html", text)


def refresh(folder) -> list[pathlib.Path]:
    """Write a results folder's report.md and report.html again, those that exist, with the
    options each was written with (``erg-jax viz`` after new recordings); returns those written."""
    folder = pathlib.Path(folder)
    done = []
    md = folder / "report.md"
    if md.is_file():
        report.markdown(folder, **(report.written_options(md) or {}))
        done.append(md)
    page = folder / "report.html"
    if page.is_file():
        done.append(write(folder, **(report.written_options(page) or {})))
    return done
