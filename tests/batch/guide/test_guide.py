"""``erg-jax guide``: every step picks what a brute-force search over its candidates picks,
an interrupted guide resumes at the step it was in, and the page and tuned.toml are written.

One compiled rollout for all the ERG steps: every role runs on one scenario of
configs/guide/tiny.toml (the scripted person, two model-error draws, chunk = the
scenario count, two candidates per call: a candidate alone, evaluated twice, has the same
shape as the guide's calls).
Brute force = one plain ``evaluate`` (or ``pd_responses``) call per candidate, with the
selection rule written out again here.
"""

import pathlib
import re
import subprocess

import numpy as np
import pytest

from erg_jax.app.cli import guide as guide_cli
from erg_jax.batch import evaluate
from erg_jax.batch.guide import procedure as guide, budget as guide_budget, context as guide_context, measure as guide_measure, steps as guide_steps
from erg_jax.batch.limits import FAIL_SAFE, guarded
from erg_jax.errors import InputError
from paths import REPO

CONFIG = REPO / "configs" / "guide" / "tiny.toml"
S = 2
# The candidates in an order that puts every step's choice after its first candidate (measured:
# pd 3 of 6, every other step 1 of 2), so that a step choosing its first candidate whatever it
# measured fails here (test_no_step_chooses_its_first_candidate_here).
TINY = guide_budget.Budget("tiny", duration=0.5, people=S, fast_people=S, worlds=0, draws=S, validation_people=S,
                    validation_draws=S, chunk=S, batch=2, latency_repeats=0, pd_step=0.2, pd_duration=0.8,
                    pd_scales=(0.5, 1.0, 2.0), horizons=((10, 0.004), (10, 0.002)), etas=(0.005, 0.05),
                    eta_obstacles=(1e-2, 1e-4), kappa_scales=(1.0, 3.0), e_terms=(0.5, 12.0), zetas=(0.5, 0.3),
                    deltas=(0.03, 0.01))
INTERRUPT_AT = 4  # "kappa"


def _context():
    from erg_jax import config
    from erg_jax.sim import mismatch

    ctx = guide_context.Context(CONFIG, TINY, mismatch="realistic", quiet=True)
    ex = config.build(ctx.cfg)
    draws = mismatch.draw(ctx.mismatch, S, 1, ex.t_erg)
    import jax
    import jax.numpy as jnp

    sc = guide_context.Scenario(ex, None, jax.vmap(jax.random.key)(jnp.arange(S)), draws, label="tiny")
    for role in ("free", "people", "fast", "validation", "validation_free"):
        ctx.use(role, sc, n_pred=10)
    return ctx, sc


@pytest.fixture(scope="module")
def guided(tmp_path_factory):
    out = tmp_path_factory.mktemp("guide")
    ctx, sc = _context()
    started = []

    def stop(name):
        started.append(name)
        if name == guide_steps.STEPS[INTERRUPT_AT].name:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        guide.run(ctx, out, on_step=stop)
    first = list(started)
    ctx2, _ = _context()
    ctx2._scen, ctx2._built = ctx._scen, ctx._built  # the same compiled scenario (a fresh process builds its own)
    ctx2.horizon = None
    started.clear()
    state = guide.run(ctx2, out, resume=True, on_step=started.append)
    return {"out": out, "state": state, "first": first, "second": list(started), "sc": sc, "ctx": ctx2}


def test_resume_after_an_interrupt_in_step_k_starts_at_k(guided):
    names = [s.name for s in guide_steps.STEPS]
    assert guided["first"] == names[:INTERRUPT_AT + 1]
    assert guided["second"] == names[INTERRUPT_AT:]
    assert guided["state"]["resumed"][0]["at"] == names[INTERRUPT_AT]
    assert list(guided["state"]["steps"]) == names


def _fixed_before(state, k):
    """The knobs the steps before k fixed (Params fields), from the stored results."""
    fixed = {}
    for s in guide_steps.STEPS[:k]:
        fixed.update({n: v for n, v in state["steps"][s.name]["choice"].items() if not n.startswith("_")
                      and n != "n_pred"})
    return fixed


def _plain(sc, fixed, cand):
    """One candidate alone: a plain evaluate call."""
    values = {**fixed, **{k: v for k, v in cand.items() if not k.startswith("_") and k != "n_pred"}}
    p = evaluate.set_params(sc.ex.params, {k: np.asarray(v, np.float64) for k, v in values.items()})
    import jax

    # the candidate twice: the batch shape of the guide's calls (TINY.batch), so nothing compiles again
    m = evaluate.evaluate(sc.ex, jax.tree.map(lambda x: jax.numpy.stack([x, x]), p), sc.tracks, sc.keys,
                          mismatch=sc.draws, chunk=S, extra=guide_measure.guide_metrics)
    return {k: np.asarray(v)[0] for k, v in m.items()}


def _feasible(m, dsm):
    static = sum(int(np.sum(m[k] > 0)) for k in guarded(dsm))
    return static == 0 and not m["nonfinite"].any() and not (m["contact_robot_moving"] > 0).any() \
        and not (m["contact_energy_ratio_max"] > 1.0).any()


def _excess(m, dsm):
    """The constraint excess as ``erg-jax tune`` counts it, written out: each scenario's violated
    guarded class and each non-finite rollout count 1, the rates of robot-moving contacts and of
    onsets over the energy limit (none allowed) add their value."""
    static = sum(int(np.sum(m[k] > 0)) for k in guarded(dsm))
    return (static + int(np.sum(m["nonfinite"])) + float(np.mean(m["contact_robot_moving"] > 0))
            + float(np.mean(m["contact_energy_ratio_max"] > 1.0)))


def _step(state, name):
    k = [s.name for s in guide_steps.STEPS].index(name)
    return k, state["steps"][name]


def test_pd_step_picks_the_brute_force_choice(guided):
    state, ctx = guided["state"], guided["ctx"]
    _, r = _step(state, "pd")
    ex = ctx.experiment("free")
    rows = []
    n = len(r["candidates"])
    for c in r["candidates"]:  # each alone (repeated to the step's batch shape: nothing compiles again)
        over, settle, fin = guide_measure.pd_responses(ex.world.plant, ex.params, ex.world.q0,
                                                       np.asarray([c["kp"]] * n), np.asarray([c["kd"]] * n),
                                                       TINY.pd_step, int(round(TINY.pd_duration / 0.001)))
        over, settle, fin = over[:1], settle[:1], fin[:1]
        t = np.inf if np.isnan(settle).any() else float(settle.max())
        k = float(guide_measure.flange_stiffness(ex.params.model, ex.world.q0, np.asarray([c["kp"]]))[0])
        rows.append((t, float(over.max()), k, bool(fin[0])))
    feas = [i for i, (t, o, k, f) in enumerate(rows) if np.isfinite(t) and o <= guide_steps.MAX_OVERSHOOT and f]
    assert feas, rows
    front = [i for i in feas if not any(rows[j][0] <= rows[i][0] and rows[j][2] <= rows[i][2]
                                        and (rows[j][0], rows[j][2]) != (rows[i][0], rows[i][2]) for j in feas)]
    ts, ks = np.array([rows[i][0] for i in front]), np.array([rows[i][2] for i in front])
    norm = lambda x: (x - x.min()) / (x.max() - x.min()) if x.max() > x.min() else 0 * x  # noqa: E731
    w = guide_steps.PREFER["balanced"]
    want = front[int(np.argmin(w * norm(ts) + (1 - w) * norm(ks)))]
    assert r["index"] == want, (rows, r["reason"])


def test_horizon_step_picks_the_brute_force_choice(guided):
    state, sc = guided["state"], guided["sc"]
    k, r = _step(state, "horizon")
    fixed = _fixed_before(state, k)
    counts = []
    for c in r["candidates"]:
        m = _plain(sc, fixed, c)
        counts.append((int(np.sum(m["contact_robot_moving"] > 0)), int(np.sum(m["contact_count"] > 0))))
    best = min(counts)
    want = min((i for i in range(len(counts)) if counts[i] == best), key=lambda i: r["candidates"][i]["n_pred"]
               * r["candidates"][i]["dt_pred"])
    assert r["index"] == want, (counts, r["reason"])


@pytest.mark.parametrize("name,metric", [("eta", "qv_chatter_reference"), ("eta_obstacles", "qv_chatter_obstacle")])
def test_smoothing_steps_pick_the_brute_force_choice(guided, name, metric):
    state, sc = guided["state"], guided["sc"]
    k, r = _step(state, name)
    fixed = _fixed_before(state, k)
    key = "eta" if name == "eta" else "eta_s"
    quiet = []
    for c in r["candidates"]:
        m = _plain(sc, fixed, c)
        ok = m[metric].max() <= guide_steps.CHATTER_MAX and not m["nonfinite"].any()
        if name == "eta":
            ok = ok and not np.isnan(m["qv_converge_time"]).any()
        quiet.append(ok)
    values = [c[key] for c in r["candidates"]]
    ok = [i for i in np.argsort(values) if quiet[i]]
    want = ok[0] if ok else int(np.argmax(values))
    assert r["index"] == want, (quiet, r["reason"])


def test_kappa_step_picks_the_brute_force_choice(guided):
    state, sc, ctx = guided["state"], guided["sc"], guided["ctx"]
    k, r = _step(state, "kappa")
    fixed = _fixed_before(state, k)
    res = []
    for c in r["candidates"]:
        m = _plain(sc, fixed, c)
        res.append((_feasible(m, ctx.cfg.erg["dsm"]), float(np.mean(m["tracking_error_integral"]))))
    scales = [c["_scale"] for c in r["candidates"]]
    feas = [i for i in np.argsort(scales) if res[i][0]]
    if feas:
        best = min(res[i][1] for i in feas)
        want = next(i for i in feas if res[i][1] <= best + guide_steps.NO_FURTHER_GAIN * abs(best))
    else:
        want = int(np.argmin(scales))
    assert r["index"] == want, (res, r["reason"])


def test_e_term_step_picks_the_brute_force_choice(guided):
    state, sc = guided["state"], guided["sc"]
    k, r = _step(state, "e_term")
    fixed = _fixed_before(state, k)
    hit = []
    for c in r["candidates"]:
        m = _plain(sc, fixed, c)
        hit.append(any((m[n] > 0).any() for n in FAIL_SAFE) or m["nonfinite"].any())
    values = [c["e_term"] for c in r["candidates"]]
    want = None
    for i in np.argsort(values):
        if hit[i]:
            break
        want = int(i)
    assert r["index"] == (int(np.argmin(values)) if want is None else want), (hit, r["reason"])


@pytest.mark.parametrize("name", ["zeta", "delta"])
def test_margin_steps_pick_the_brute_force_choice(guided, name):
    state, sc, ctx = guided["state"], guided["sc"], guided["ctx"]
    k, r = _step(state, name)
    fixed = _fixed_before(state, k)
    res = []
    for c in r["candidates"]:
        m = _plain(sc, fixed, c)
        res.append((_feasible(m, ctx.cfg.erg["dsm"]), float(np.mean(m["tracking_error_integral"]))))
    values = [c[f"{name}_s"] for c in r["candidates"]]
    feas = [i for i in range(len(values)) if res[i][0]]
    if name == "zeta":
        feas = [i for i in feas if values[i] <= ctx.sensing_range]
        want = min(feas, key=lambda i: (res[i][1], values[i])) if feas else int(np.argmax(values))
    elif feas:  # the smallest feasible δ
        want = min(feas, key=lambda i: values[i])
    else:  # none feasible: the least excess, then the largest δ
        excess = [_excess(_plain(sc, fixed, c), ctx.cfg.erg["dsm"]) for c in r["candidates"]]
        want = min(range(len(values)), key=lambda i: (excess[i], -values[i]))
    assert r["index"] == want, (res, r["reason"])


def test_no_step_chooses_its_first_candidate_here(guided):
    """The tiny budget's candidates are ordered so that every step's brute-force choice is not its
    first candidate: the step tests above then fail on a step that takes its first candidate
    whatever it measured (``i = 0`` in procedure.run, or a rule returning its first feasible
    candidate unsorted), which they could not see while most choices were the first."""
    state = guided["state"]
    assert all(state["steps"][s.name]["index"] != 0 for s in guide_steps.STEPS), \
        {s.name: state["steps"][s.name]["index"] for s in guide_steps.STEPS}


def test_every_selection_rule_picks_what_the_rule_written_out_picks_on_random_tables():
    """Each step's rule (steps.pd_rule ... steps.smallest_feasible) on 400 random tables of 1-6
    candidates (ties, none feasible, NaN objectives, a choice at any position) against the rule
    written out again. Fails on a rule that returns its first feasible candidate in the order
    given rather than by value (``idx[0]`` unsorted in smallest_feasible), on a fallback taking the
    smallest instead of the largest (best_feasible, smallest_quiet), and on a tie broken the other
    way (horizon_rule's shortest horizon)."""
    rng = np.random.default_rng(0)
    picked = {name: set() for name in ("pd", "horizon", "quiet", "kappa", "eterm", "best", "smallest")}
    for trial in range(400):
        n = int(rng.integers(1, 7))
        values = rng.permutation(np.round(rng.uniform(0.01, 1.0, 32), 3))[:n]  # distinct, in random order
        feasible = rng.random(n) < (0.0 if trial % 7 == 0 else 0.6)
        objective = rng.choice([0.1, 0.2, 0.2, 0.5, np.nan], n) * (1 + 0.001 * rng.integers(0, 3, n))

        # step 1: feasible = settles, overshoot ≤ MAX_OVERSHOOT, finite; the non-dominated (time, stiffness)
        # front; the least w·T̂ + (1 − w)·k̂ over the front, each scaled to [0, 1] over it
        t = np.where(feasible, rng.choice([0.2, 0.3, 0.3, 0.5], n), np.where(rng.random(n) < 0.5, np.inf, 0.4))
        k = rng.choice([100.0, 200.0, 200.0, 400.0], n)
        over = np.where(rng.random(n) < 0.8, 0.01, 1.0) * rng.random(n)
        fin = rng.random(n) < 0.9
        w = float(rng.choice([0.0, 0.5, 1.0]))
        table = {"settling_s": t.tolist(), "stiffness_n_per_m": k.tolist(), "overshoot": over.tolist(),
                 "finite": fin.tolist(), "kp_scale": values.tolist()}
        ok = [i for i in range(n) if np.isfinite(t[i]) and over[i] <= guide_steps.MAX_OVERSHOOT and fin[i]]
        if not ok:
            want = int(np.argmin(over))
        else:
            front = [i for i in ok if not any(t[j] <= t[i] and k[j] <= k[i] and (t[j], k[j]) != (t[i], k[i]) for j in ok)]
            sc = lambda x: (x - x.min()) / (x.max() - x.min()) if x.max() > x.min() else 0 * x  # noqa: E731
            score = w * sc(t[front]) + (1 - w) * sc(k[front])
            want = front[int(np.argmin(score))]
        assert guide_steps.pd_rule(table, w)[0] == want, (trial, table, w)
        picked["pd"].add(want)

        # step 2: within the budget and free of violations; the fewest (robot-moving, all) fast contacts; the
        # shortest horizon of those (then the fewest samples); none feasible: the fewest violations
        n_pred = rng.choice([10, 20, 40], n)
        dt = rng.choice([0.002, 0.004], n)
        lat = [None if rng.random() < 0.2 else float(x) for x in rng.choice([1.0, 3.0], n)]
        budget = None if trial % 5 == 0 else 2.0
        table = {"n_pred": n_pred.tolist(), "dt_pred": dt.tolist(), "horizon_s": (n_pred * dt).tolist(),
                 "latency_p50_ms": lat, "world_violations": rng.choice([0, 0, 1, 2], n).tolist(),
                 "nonfinite": rng.choice([0, 0, 0, 1], n).tolist(), "fast_robot_moving": rng.choice([0, 1], n).tolist(),
                 "fast_contacts": rng.choice([0, 1, 2], n).tolist(), "worlds": [4] * n, "fast_people": [8] * n}
        rt = [budget is None or lat[i] is None or lat[i] <= budget for i in range(n)]
        ok = [i for i in range(n) if rt[i] and table["world_violations"][i] == 0 and table["nonfinite"][i] == 0]
        if not ok:
            want = sorted(range(n), key=lambda i: (table["world_violations"][i] + table["nonfinite"][i], not rt[i],
                                                   table["horizon_s"][i], i))[0]
        else:
            best = min((table["fast_robot_moving"][i], table["fast_contacts"][i]) for i in ok)
            ties = [i for i in ok if (table["fast_robot_moving"][i], table["fast_contacts"][i]) == best]
            want = sorted(ties, key=lambda i: (table["horizon_s"][i], table["n_pred"][i], i))[0]
        assert guide_steps.horizon_rule(table, budget)[0] == want, (trial, table, budget)
        picked["horizon"].add(want)

        # steps 3-4: the smallest value that does not chatter (and converges, and stays finite); else the largest
        chatter = rng.choice([0.1, 0.4, 0.6, 0.9], n)
        converge = np.where(rng.random(n) < 0.8, 1.0, np.inf)
        nonfinite = rng.choice([0, 0, 0, 1], n)
        quiet = [i for i in np.argsort(values) if chatter[i] <= guide_steps.CHATTER_MAX and np.isfinite(converge[i])
                 and nonfinite[i] == 0]
        want = int(quiet[0]) if quiet else int(np.argmax(values))
        assert guide_steps.smallest_quiet(values, chatter, converge, nonfinite)[0] == want, trial
        picked["quiet"].add(want)

        # step 5: the smallest feasible scale within NO_FURTHER_GAIN of the best feasible objective; else the smallest
        ok = [i for i in range(n) if feasible[i] and np.isfinite(objective[i])]
        if ok:
            best = min(objective[i] for i in ok)
            want = min((i for i in ok if objective[i] <= best + guide_steps.NO_FURTHER_GAIN * abs(best)),
                       key=lambda i: values[i])
        else:
            want = int(np.argmin(values))
        assert guide_steps.kappa_rule(values, feasible, objective)[0] == want, trial
        picked["kappa"].add(want)

        # step 6: increasing E_term, the largest before the first that reaches a fail-safe limit; else the smallest
        hits = rng.choice([0, 0, 0, 1, 2], n)
        below = [i for i in range(n) if all(hits[j] == 0 for j in range(n) if values[j] <= values[i])]
        want = max(below, key=lambda i: values[i]) if below else int(np.argmin(values))
        assert guide_steps.eterm_rule(values, hits)[0] == want, trial
        picked["eterm"].add(want)

        # step 7: the feasible one of least objective (ties: the smaller value); else the largest
        want = min(ok, key=lambda i: (objective[i], values[i])) if ok else int(np.argmax(values))
        assert guide_steps.best_feasible(values, feasible, objective)[0] == want, trial
        picked["best"].add(want)

        # step 8: the smallest feasible value; else the least excess, then the largest value
        excess = rng.choice([0.25, 1.0, 1.0, 3.0], n)
        want = (min((i for i in range(n) if feasible[i]), key=lambda i: values[i]) if feasible.any()
                else min(range(n), key=lambda i: (excess[i], -values[i])))
        assert guide_steps.smallest_feasible(values, feasible, excess)[0] == want, trial
        picked["smallest"].add(want)
    assert all(len(v) >= 4 for v in picked.values()), "every rule's choice must fall at many positions"


@pytest.mark.subprocess
def test_the_guide_writes_its_page_and_a_loadable_tuned_toml(guided, browser_or_none):
    from erg_jax.deploy import export

    out, state = guided["out"], guided["state"]
    tuned = export.load(out / "tuned.toml")
    for name in ("kappa", "zeta", "delta"):
        for k, v in state["steps"][name]["choice"].items():
            if not k.startswith("_"):
                assert tuned.erg[k] == pytest.approx(v), k
    assert tuned.pd["kp"] == pytest.approx(state["steps"]["pd"]["choice"]["kp"])
    assert export.provenance_of(out / "tuned.toml")["command"] == "erg-jax guide"
    text = (out / "guide.html").read_text()
    assert len(re.findall(r'<img[^>]* src="data:image/png;base64,', text)) == len(guide_steps.STEPS)
    for s in guide_steps.STEPS:
        assert f"Guideline {s.guideline}:" in text and s.knobs[0] in text
    assert len(state["summary"]) == len(guide_steps.STEPS)
    if browser_or_none:
        p = subprocess.run([browser_or_none, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                            "--dump-dom", (out / "guide.html").resolve().as_uri()], capture_output=True, text=True,
                           timeout=120)
        assert f'data-images-loaded="{len(guide_steps.STEPS)}/{len(guide_steps.STEPS)}"' in p.stdout


@pytest.fixture
def browser_or_none():
    import os
    import shutil

    for name in (os.environ.get("ERG_JAX_BROWSER"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def test_bad_input_is_named_before_anything_compiles(tmp_path):
    import argparse

    base = dict(config=str(CONFIG), people=None, mismatch="realistic", budget="small", prefer="balanced",
                sensing_range=0.6, set=None, out=str(tmp_path / "g"), force=False, resume=False, backend=None)
    for key, value, msg in (("budget", "huge", "--budget = 'huge': allowed: small, full"),
                            ("mismatch", "wild", "--mismatch = 'wild': allowed: realistic, none"),
                            ("people", 1, "--people = 1: must be an integer ≥ 2"),
                            ("prefer", "quick", "--prefer = 'quick': must be one of"),
                            ("sensing_range", -1.0, "--sensing-range = -1.0: must be a positive distance")):
        with pytest.raises(InputError) as e:
            guide_cli.cmd_guide(argparse.Namespace(**{**base, key: value}))
        assert str(e.value).startswith(msg), str(e.value)
    assert not (tmp_path / "g").exists()

