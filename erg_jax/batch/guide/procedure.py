"""The paper's eight tuning guidelines (Sec. 5.2) as one measured, resumable procedure: ``erg-jax guide``.

    erg-jax guide CONFIG [--people N] [--mismatch realistic|none] [--budget small|full]
                  [--prefer fast|balanced|soft|W] [--sensing-range R] [--out DIR] [--resume | --force]

(the command line: :mod:`erg_jax.app.cli`). :func:`run` takes the steps in the paper's
order, each a measurement that fixes its knobs before the next one starts, then validates
the result and writes it out. The procedure's parts, one module each:

- :mod:`erg_jax.batch.guide.budget`: how much each step measures (``--budget``);
- :mod:`erg_jax.batch.guide.measure`: the measurements the steps share (q_v's chattering,
  PD step responses, flange stiffness, the controller's update time);
- :mod:`erg_jax.batch.guide.context`: the scenarios of each role and the knobs fixed so far;
- :mod:`erg_jax.batch.guide.steps`: the eight steps, their candidates, measurements and rules;
- :mod:`erg_jax.batch.guide.validate`: the validation on unseen people and model error;
- :mod:`erg_jax.batch.guide.page`: the figures and ``guide.html``.

Outputs, in DIR: ``state.json`` (after every step: each finished step's table, choice
and reason, and the step in progress; an interrupted guide resumes at the step it was in,
the finished steps fixing their knobs again in order), ``figures/<step>.png``,
``guide.html`` (one self-contained page: the summary, every step's figure, table, choice
and reason, the validation, provenance), ``tuned.toml`` (the chosen controller,
:mod:`erg_jax.deploy.export`, loadable by ``erg-jax drive --tuned``), ``validation.json``,
``manifest.json``.

The folder follows the rule of every results folder
(:func:`erg_jax.batch.results.store.check_folder`): a complete guide is refused unless
``force``, an interrupted one unless ``resume`` (go on at the step it was in) or ``force``
(start again); a resume with other arguments is refused naming each argument that changed,
with its stored and its new value. Its state is the one ``state.json``, not the store's
chunks: a step's result is a table of candidates with its choice and reason (JSON), not
rows of arrays of one shape, and each step needs the choices of all before it.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from collections.abc import Callable


from erg_jax import files
from erg_jax.batch.results import store
from erg_jax.batch.guide.context import Context
from erg_jax.batch.guide.steps import STEPS, Step, apply_choice
from erg_jax.batch.guide.validate import format_values, summary_rows, validate
from erg_jax.errors import ErgJaxError, InputError

__all__ = ["run", "folder_state", "args_record", "STATE_VERSION"]

#: the layout of state.json; a folder whose state has another version is not resumed
STATE_VERSION = 1


def args_record(ctx: Context) -> dict:
    rec = {"config": str(ctx.path), "config_text": ctx.path.read_text(), "overrides": list(ctx.overrides),
           "budget": dataclasses.asdict(ctx.budget), "mismatch": ctx.mismatch_name, "prefer": ctx.prefer,
           "sensing_range": ctx.sensing_range, "realtime_fraction": ctx.realtime_fraction}
    return files.jsonable(rec)  # as stored in state.json (tuples as lists)


def folder_state(out) -> tuple[str | None, str]:
    """(state, detail) of a guide's folder for :func:`erg_jax.batch.results.store.check_folder`."""
    out = pathlib.Path(out)
    path = out / "state.json"
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return None, ""
    if not path.is_file():
        return store.FOREIGN, "no state.json"
    state = json.loads(path.read_text())
    done = f"{len(state.get('steps', {}))} of {len(STEPS)} steps done"
    if state.get("complete") or ("complete" not in state and (out / "guide.html").is_file()):
        return store.COMPLETE, done
    return store.INTERRUPTED, done + (f", interrupted in {state['current']}" if state.get("current") else "")


def run(ctx: Context, out, *, force: bool = False, resume: bool = False, steps: tuple[Step, ...] = STEPS,
        validate_result: bool = True, on_step: Callable[[str], None] | None = None) -> dict:
    """Run the guide's steps into ``out`` (see the module docstring): ``resume`` goes on where
    ``out/state.json`` says, ``force`` starts again; returns the state. ``on_step(name)`` is
    called as each step starts (tests use it to interrupt)."""
    from erg_jax import provenance

    out = pathlib.Path(out)
    state_path = out / "state.json"
    args = args_record(ctx)
    held, detail = folder_state(out)
    store.check_folder(out, held, resume=resume, force=force, detail=detail)
    state = None
    if resume:
        state = json.loads(state_path.read_text())
        old = state.get("args", {})
        if state.get("version") != STATE_VERSION:
            raise InputError("--resume", True, f"{state_path} has layout {state.get('version')!r}, this erg-jax "
                             f"reads {STATE_VERSION}; pass --force to start again")
        if old != args:
            raise InputError("--resume", True, f"{out} holds a guide run with other arguments: "
                             f"{'; '.join(_changes(old, args)[:3])}; pass --force to start again there, or give "
                             f"another --out")
    if state is None:
        state = {"version": STATE_VERSION, "args": args, "steps": {}, "current": None, "started": provenance.now_utc(),
                 "resumed": []}
    else:
        state["resumed"].append({"date": provenance.now_utc(), "at": state.get("current")})
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    t_all = time.perf_counter()
    for step in steps:  # the steps already done fix their knobs again, in order
        if step.name in state["steps"]:
            apply_choice(ctx, step.name, state["steps"][step.name]["choice"])
            continue
        state["current"] = step.name
        files.write_json(state_path, files.jsonable(state))
        if on_step is not None:
            on_step(step.name)
        ctx.say(f"erg-jax guide: step {step.guideline} ({step.name}): {step.title}")
        t0 = time.perf_counter()
        cands = step.candidates(ctx)
        if not cands:
            raise ErgJaxError(f"step {step.name}: no candidate (budget {ctx.budget.name})")
        table = step.measure(ctx, cands)
        i, reason = step.choose(ctx, cands, table)
        choice = cands[i]
        apply_choice(ctx, step.name, choice)
        result = {"candidates": files.jsonable(cands), "table": files.jsonable(table), "index": int(i), "choice": files.jsonable(choice),
                  "reason": reason, "seconds": time.perf_counter() - t0, "date": provenance.now_utc()}
        from erg_jax.batch.guide import page as guide_page

        result["figure"] = guide_page.plot_step(step, result, out / "figures" / f"{step.name}.png")
        state["steps"][step.name] = result
        state["current"] = None
        files.write_json(state_path, files.jsonable(state))
        ctx.say(f"  chose {format_values({k: v for k, v in choice.items() if not k.startswith('_')})}: {reason} "
                f"({result['seconds']:.0f} s)")
    state["steps_seconds"] = time.perf_counter() - t_all
    if validate_result:
        _finish(ctx, out, state, steps, {s.name: state["steps"][s.name] for s in steps})
        state["complete"] = True
    files.write_json(state_path, files.jsonable(state))
    return state


def _changes(old: dict, new: dict) -> list[str]:
    """``key old -> new`` of each argument that changed; the config's text by the config keys
    that changed in it."""
    out = []
    for k, a, b in store.changed_keys({k: v for k, v in old.items() if k != "config_text"},
                                      {k: v for k, v in new.items() if k != "config_text"}):
        out.append(f"{k} {a!r} -> {b!r}")
    if old.get("config_text") != new.get("config_text"):
        try:
            keys = store.changed_keys(files.parse_toml(old.get("config_text", ""), "the stored config"),
                                      files.parse_toml(new.get("config_text", ""), str(new.get("config"))))
        except ErgJaxError:
            keys = []
        out += [f"config {k} {a!r} -> {b!r}" for k, a, b in keys] or ["config text (comments or layout only)"]
    return out


def _finish(ctx, out, state, steps, results) -> None:
    """Validate (once: a resumed run keeps its stored validation), then write tuned.toml,
    validation.json, manifest.json and guide.html into ``out``."""
    from erg_jax import provenance
    from erg_jax.batch.guide import page as guide_page
    from erg_jax.deploy import export

    t0 = time.perf_counter()
    if "validation" not in state:
        ctx.say("erg-jax guide: validation on unseen people and model error")
        state["validation"] = files.jsonable(validate(ctx, results))
        state["validation_seconds"] = time.perf_counter() - t0
        files.write_json(out / "state.json", files.jsonable(state))
    summary = summary_rows(ctx, steps, results, state["validation"])
    state["summary"] = summary
    tuned = ctx.settings()
    prov = {"command": "erg-jax guide", "config": str(ctx.path), "overrides": list(ctx.overrides),
            "budget": ctx.budget.name, "mismatch": ctx.mismatch_name, "prefer": ctx.prefer,
            "sensing_range": ctx.sensing_range,
            "choices": json.dumps({k: files.jsonable(v["choice"]) for k, v in results.items()}),
            "validation": json.dumps({k: {kk: vv for kk, vv in v.items() if kk in ("tracking_error", "unsafe",
                                                                                     "fail_safe")}
                                      for k, v in state["validation"]["variants"].items()
                                      if k in ("guide", "config (paper)")}),
            "git": json.dumps(provenance.git_commit()), "date": provenance.now_utc()}
    export.export(tuned.controller, out / "tuned.toml", prov)
    files.write_json(out / "validation.json", state["validation"])
    manifest = {"command": "erg-jax guide", "args": state["args"], **provenance.stamp(),
                "steps_seconds": state.get("steps_seconds"), "validation_seconds": state.get("validation_seconds"),
                "resumed": state.get("resumed", [])}
    files.write_json(out / "manifest.json", manifest, default=str)
    state["manifest"] = manifest
    guide_page.write(out, state, ctx, steps, results)
