"""``erg-jax guide``'s validation: the chosen setting measured again on people and model error the steps never saw.

:func:`validate` runs the guide's setting, the config's own (the paper's, for
configs/exp6.toml) and the guide's setting with each step's knobs put back to the config's
value, on people and model-error draws the procedure never saw (seeds
:data:`~erg_jax.batch.guide.context.VALIDATION_SEED`), and the obstacle-free steps with
unseen draws; rates with exact Clopper–Pearson intervals, means with Student-t intervals,
each knob's effect as the paired difference over the same people. :func:`summary_rows`
makes one row per step of it (knobs, the config's value, the guide's, the effect), the
summary of the page and of the command's output.
"""

from __future__ import annotations

import numpy as np

from erg_jax.batch.guide.context import Context

__all__ = ["validate", "summary_rows", "format_values"]



def _variants(ctx, results: dict) -> dict:
    """name → (values, n_pred): the config's setting, the guide's, and the guide's with each
    step's knobs put back to the config's values."""
    paper_n = int(ctx.cfg.erg["n_pred"])
    guide = ctx.chosen()
    out = {"config (paper)": ({}, paper_n), "guide": (guide, int(guide.get("n_pred", paper_n)))}
    for name, r in results.items():
        back = dict(guide)
        for k in r["choice"]:
            if k.startswith("_"):
                continue
            if k == "n_pred":
                back.pop("n_pred", None)
            else:
                back[k] = ctx.paper(k)
        out[f"guide, {name} at the config's value"] = (back, int(back.get("n_pred", paper_n)))
    return out


def validate(ctx: Context, results: dict) -> dict:
    """The variants (:func:`_variants`) on unseen people and draws (see the module docstring)."""
    from erg_jax.batch import stats
    from erg_jax.batch.limits import FAIL_SAFE

    variants = _variants(ctx, results)
    saved = dict(ctx.fixed), ctx.horizon
    people, free = {}, {}
    by_n: dict[int, list[str]] = {}
    for name, (_, n) in variants.items():
        by_n.setdefault(n, []).append(name)
    try:
        ctx.fixed = {}
        for n, names in by_n.items():
            cands = [{k: v for k, v in variants[nm][0].items() if k != "n_pred"} for nm in names]
            ctx.say(f"  validation: {len(names)} setting(s) at n_pred = {n}")
            if ctx.has_people:
                m = ctx.evaluate("validation", cands, n_pred=n)
                for j, nm in enumerate(names):
                    people[nm] = {k: np.asarray(v[j]) for k, v in m.items()}
            main = [nm for nm in names if nm in ("config (paper)", "guide")]
            if main:
                m = ctx.evaluate("validation_free", [cands[names.index(nm)] for nm in main], n_pred=n)
                for j, nm in enumerate(main):
                    free[nm] = {k: np.asarray(v[j]) for k, v in m.items()}
    finally:
        ctx.fixed, ctx.horizon = saved
    guarded = ctx.guarded()
    out = {"people": ctx.scenario("validation").label if ctx.has_people else None,
           "free": ctx.scenario("validation_free").label, "variants": {}}
    for name in variants:
        row = {"values": {k: v for k, v in variants[name][0].items()}, "n_pred": variants[name][1]}
        if name in people:
            m = people[name]
            static = np.zeros(m["nonfinite"].shape, bool)
            for k in guarded:
                static |= m[k] > 0
            unsafe = static | (m["contact_robot_moving"] > 0) | (m["contact_energy_ratio_max"] > 1.0) | m["nonfinite"]
            row.update(tracking_error=stats.mean(m["tracking_error_integral"]), min_distance=stats.mean(m["min_distance"]),
                       static_violation=stats.rate_of(static), robot_moving_contact=stats.rate_of(
                           m["contact_robot_moving"] > 0), contact=stats.rate_of(m["contact_count"] > 0),
                       unsafe=stats.rate_of(unsafe), _te=m["tracking_error_integral"].tolist(),
                       _unsafe=unsafe.tolist())
        if name in free:
            m = free[name]
            fs = np.asarray(m["nonfinite"], bool).copy()
            for k in FAIL_SAFE:
                fs |= m[k] > 0
            per = np.asarray(m["time_to_target_mean"], float)  # NaN where a step never settled
            row.update(fail_safe=stats.rate_of(fs), time_to_target=stats.mean(per))
        out["variants"][name] = row
    g = out["variants"]["guide"]
    for name, row in out["variants"].items():
        if name != "guide" and "_te" in row and "_te" in g:
            d = np.asarray(g["_te"]) - np.asarray(row["_te"])
            row["effect_tracking_error"] = stats.mean(d)  # guide − this variant, paired over the same people
            row["effect_unsafe"] = int(np.sum(g["_unsafe"])) - int(np.sum(row["_unsafe"]))
    for row in out["variants"].values():
        row.pop("_te", None)
        row.pop("_unsafe", None)
    return out


def summary_rows(ctx: Context, steps, results: dict, validation: dict) -> list[dict]:
    """One row per step of ``steps`` (:class:`~erg_jax.batch.guide.steps.Step`, those with a result,
    in order): knobs, the config's (paper's) value, the guide's, the measured effect on validation."""
    from erg_jax.batch import stats

    rows = []
    for step in steps:
        if step.name not in results:
            continue
        choice = {k: v for k, v in results[step.name]["choice"].items() if not k.startswith("_")}
        paper = {k: ctx.paper(k) for k in choice}
        v = validation["variants"].get(f"guide, {step.name} at the config's value", {})
        eff = v.get("effect_tracking_error")
        effect = "—" if eff is None else (f"tracking error {stats.format_mean(eff, 4)} rad·s; unsafe rollouts "
                                          f"{v['effect_unsafe']:+d}")
        rows.append({"step": step.name, "guideline": step.guideline, "knobs": ", ".join(step.knobs),
                     "paper": format_values(paper), "guide": format_values(choice), "effect": effect})
    return rows


def format_values(values: dict) -> str:
    """A choice's values as text: ``field = value`` joined by "; " (a number to 4 significant
    digits, a list's entries to 3), e.g. ``e_term = 6; kp = [600, 600, 600, 600, 250, 150, 50]``."""
    parts = []
    for k, v in values.items():
        if isinstance(v, (list, tuple)):
            parts.append(f"{k} = [" + ", ".join(f"{x:.3g}" for x in v) + "]")
        else:
            parts.append(f"{k} = {v:.4g}")
    seen, out = set(), []
    for p in parts:  # the κ's or ζ_s = ζ_c shown once if equal
        if p not in seen:
            seen.add(p)
            out.append(p)
    return "; ".join(out)
