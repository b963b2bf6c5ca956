"""Recordings of the worst rollouts (read back with rerun's own reader) and the HTML report
(rendered in headless Chromium)."""

import json
import pathlib
import re
import shutil
import subprocess

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from erg_jax.app import cli, viz
from erg_jax.law import dynamics, robot, settings
from erg_jax.law.predict import margins
from erg_jax.batch import replay, sweep
from erg_jax.batch.results import report
from erg_jax.errors import ErgJaxError
from erg_jax.law.params import DSM_TERMS
from paths import REPO as ROOT


# Exp 5's scripted reach at 2 m/s into the standing arm, weak repulsion (ζ = 0.05 m), one wall
# behind the base, sensing 20 ms late with 5 mm noise: a contact, a wall line, moving and
# sensed people in 0.8 s.
SWEEP = """
name = "viz-small"
base = "{base}"
overrides = ["scenario.duration=0.8", "human.start=0.0", "human.peak_speed=2.0", "erg.zeta_s=0.05", "erg.zeta_c=0.05",
             "scenario.walls=[{{normal=[-1.0, 0.0, 0.0], offset=0.4}}]",
             "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']",
             "erg.nf=['joint','wall','sphere','cylinder']", "sensing.delay=0.02", "sensing.noise=0.005"]
[parameters]
method = "grid"
[parameters.ranges]
"erg.kappa_c" = {{ values = [50.0, 150.0] }}
[run]
chunk = 2
"""


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viz")
    path = tmp / "viz-small.toml"
    path.write_text(SWEEP.format(base=ROOT / "configs" / "exp5.toml"))
    out = tmp / "res"
    sweep.run(sweep.load(path), out, quiet=True)
    entries = viz.viz(out, "contact_energy_ratio_max", 2, quiet=True)
    return out, entries


def _chunks(path):
    by = {}
    for ch in RrdReader(str(path)).stream().to_chunks():
        by.setdefault(ch.entity_path, []).append(ch)
    return by


def _column(chunks, name):
    """(times s, values) of one component over an entity's temporal chunks, time-sorted."""
    ts, vs = [], []
    for ch in chunks:
        if ch.is_static:
            continue
        b = ch.to_record_batch()
        t = b.column("time").cast(pa.int64()).to_numpy() * 1e-9
        ts.append(t)
        vs += b.column(name).to_pylist()
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    return t[order], [vs[i] for i in order]


def _static(chunks, name):
    for ch in chunks:
        if ch.is_static:
            b = ch.to_record_batch()
            if name in b.schema.names:
                v = b.column(name).to_pylist()[0]
                return v[0] if isinstance(v, list) else v
    raise KeyError(name)


def test_worst_rollouts_rank_as_a_brute_force_sort_and_bad_requests_are_named(results):
    out, _ = results
    cols = pq.read_table(out / "metrics.parquet").to_pydict()
    for by in ("min_distance", "contact_energy_ratio_max", "tracking_error_integral"):
        got = viz.worst_rollouts(out, by, 2)
        vals = [(cols[by][i], cols["param_set"][i]) for i in range(len(cols[by]))]
        want = sorted(vals, key=lambda v: v[0], reverse=by not in viz.LOWEST)
        assert [g["value"] for g in got] == [w[0] for w in want]
    with pytest.raises(ErgJaxError, match=r"--by = 'min_distanse': not a metric of .*allowed: .*min_distance"):
        viz.worst_rollouts(out, "min_distanse", 1)
    with pytest.raises(ErgJaxError, match="--by = 'contact_force_max': no rollout .* has a finite value"):
        viz.worst_rollouts(out, "contact_force_max", 1)  # the JAX plant computes no contact forces
    with pytest.raises(ErgJaxError, match="--worst = 0: must be an integer ≥ 1"):
        viz.worst_rollouts(out, "min_distance", 0)
    with pytest.raises(ErgJaxError, match="not a sweep results folder"):
        viz.worst_rollouts(out / "viz", "min_distance", 1)
    tuned = out.parent / "tune-like"
    tuned.mkdir(exist_ok=True)
    (tuned / "manifest.json").write_text(json.dumps({"command": "erg-jax tune"}))
    with pytest.raises(ErgJaxError, match="a results folder of 'erg-jax tune', not of 'erg-jax sweep'"):
        viz.worst_rollouts(tuned, "min_distance", 1)
    with pytest.raises(ErgJaxError, match="a results folder of 'erg-jax tune', not of 'erg-jax sweep'"):
        report.markdown(tuned)
    assert cli.main(["viz", str(out), "--by", "nonsense"]) == 2


def test_worst_rollouts_rank_every_row_with_ties_and_nan_as_a_brute_force_sort(tmp_path):
    """48 rows (12 parameter sets x 4 scenarios) of values from a few levels, so that most values
    tie, with NaN among them: every row's rank against sorted() by (value, row), highest or
    lowest first by the metric, NaN left out or (time to target: never settled) worst first.
    Fails on an unstable sort of the ties (``np.argsort(key)`` without ``kind="stable"``, which
    numpy keeps stable only below 17 elements) and on ties ranked in reverse row order (the
    ascending order reversed for "highest first": ``np.argsort(x, kind="stable")[::-1]``), neither
    of which two rows can show."""
    rng = np.random.default_rng(7)
    n = 48
    levels = np.array([0.1, 0.2, 0.3, np.nan])
    cols = {"param_set": np.repeat(np.arange(12), 4).tolist(), "scenario": np.tile(np.arange(4), 12).tolist()}
    for name in ("min_distance", "contact_energy_ratio_max", "time_to_target_mean"):
        cols[name] = levels[rng.integers(0, 4, n)].tolist()
    folder = tmp_path / "ranked"
    folder.mkdir()
    pq.write_table(pa.table(cols), folder / "metrics.parquet")
    (folder / "manifest.json").write_text(json.dumps({"command": "erg-jax sweep"}))
    for by, lowest, nan_first in (("min_distance", True, False), ("contact_energy_ratio_max", False, False),
                                  ("time_to_target_mean", False, True)):
        x = np.asarray(cols[by])
        finite = [i for i in range(n) if not np.isnan(x[i])]
        assert len(finite) > len({x[i] for i in finite}) + 10, "the values must tie"
        want = sorted(finite, key=lambda i: (x[i] if lowest else -x[i], i))
        if nan_first:
            want = [i for i in range(n) if np.isnan(x[i])] + want
        got = viz.worst_rollouts(folder, by, n)
        assert [(g["param_set"], g["scenario"]) for g in got] == [(cols["param_set"][i], cols["scenario"][i])
                                                                  for i in want], by
        assert [g["rank"] for g in got] == list(range(1, len(want) + 1))
        assert [g["value"] for g in got] == [None if np.isnan(x[i]) else float(x[i]) for i in want], by
        assert {g["direction"] for g in got} == {"lowest" if lowest else "highest"}
        assert viz.worst_rollouts(folder, by, 5) == got[:5], "the first k of the ranking"


def test_a_recording_holds_the_scene_and_equals_the_rollout_record(results):
    out, entries = results
    assert [e["match"] for e in entries] == [True, True]
    e = entries[0]
    ex, sc, _, rec, m = replay.replay(out, e["param_set"], e["scenario"])  # the reference: a separate re-simulation
    r = {k: np.asarray(v, np.float64) for k, v in vars(rec).items()}
    path = out / "viz" / e["file"]
    reader = RrdReader(str(path))
    assert [s.kind for s in reader.blueprints()] == ["blueprint"]
    ch = _chunks(path)
    timelines = {t for cs in ch.values() for c in cs for t in c.timeline_names}
    assert timelines == {"time"}

    link = lambda name, i: f"/world/{name}" + "".join(f"/link{k + 1}" for k in range(i + 1))  # noqa: E731
    for name in ("robot", "applied", "target"):
        for i in range(7):
            assert f"{link(name, i)}/shape" in ch
    for ent in ("/world/people/spheres", "/world/people/capsules", "/world/walls/wall1", "/world/closest",
                "/world/contacts", "/world/target_pose", "/world/robot/link1/link2/link3/link4/link5/link6/link7/payload",
                "/plots/dsm/applied", "/plots/distance/min", "/plots/torque/limit", "/summary", "/log"):
        assert ent in ch, ent

    # time series equal the record
    for j in range(7):
        for field in ("q", "q_v", "q_r"):
            t, v = _column(ch[f"/plots/joint{j + 1}/{field}"], "Scalars:scalars")
            np.testing.assert_allclose(t, r["t"], atol=1e-9)
            np.testing.assert_array_equal(np.array(v)[:, 0], r[field][:, j])
    for i, name in enumerate(DSM_TERMS):
        np.testing.assert_array_equal(np.array(_column(ch[f"/plots/dsm/{name}"], "Scalars:scalars")[1])[:, 0],
                                      r["dsm_terms"][:, i])
    np.testing.assert_array_equal(np.array(_column(ch["/plots/dsm/applied"], "Scalars:scalars")[1])[:, 0], r["delta"])
    d = np.concatenate([r["wall_dist"], r["sphere_dist"], r["capsule_dist"]], axis=1)
    np.testing.assert_array_equal(np.array(_column(ch["/plots/distance/min"], "Scalars:scalars")[1])[:, 0], d.min(1))
    tau_max = np.asarray(ex.params.tau_max, np.float64)
    np.testing.assert_allclose(np.array(_column(ch["/plots/torque/joint1"], "Scalars:scalars")[1])[:, 0],
                               np.abs(r["tau_cmd"][:, 0]) / tau_max[0])

    # the transform hierarchy, composed from the logged translations and (column-major) matrices,
    # puts every link frame where MuJoCo C's mj_kinematics puts the controller's arm
    mj = robot.load_mjmodel(settings.robot_config(ex.config.robot))
    d = mujoco.MjData(mj)
    bodies = [mj.body(f"link{i + 1}").id for i in range(7)]

    def mujoco_frames(qs):
        pos, mat = [], []
        for q in qs:
            d.qpos[:] = q
            mujoco.mj_kinematics(mj, d)
            pos.append(d.xpos[bodies].copy())
            mat.append(d.xmat[bodies].reshape(7, 3, 3).copy())
        return np.asarray(pos), np.asarray(mat)

    for name, field in (("robot", "q"), ("applied", "q_v"), ("target", "q_r")):
        rot, pos = np.broadcast_to(np.eye(3), (len(r["t"]), 3, 3)), np.zeros((len(r["t"]), 3))
        pts, rots = [], []
        for i in range(7):
            _, tr = _column(ch[link(name, i)], "Transform3D:translation")
            _, mat = _column(ch[link(name, i)], "Transform3D:mat3x3")
            tr = np.array(tr, np.float64).reshape(-1, 3)
            mat = np.array(mat, np.float64).reshape(-1, 3, 3).transpose(0, 2, 1)
            pos = pos + np.einsum("tab,tb->ta", rot, tr)
            rot = np.einsum("tab,tbc->tac", rot, mat)
            pts.append(pos)
            rots.append(rot)
        want_pos, want_rot = mujoco_frames(r[field])
        # rerun stores float32: 2e-6 m and rad of rounding over seven composed frames
        np.testing.assert_allclose(np.stack(pts, 1), want_pos, atol=2e-6, err_msg=f"{name}: link origins")
        np.testing.assert_allclose(np.stack(rots, 1), want_rot, atol=2e-6, err_msg=f"{name}: link orientations")

    # people where the scenario had them; closest-point lines as long as the distances say
    obs = jax.tree.map(np.asarray, sc.obstacles)
    _, caps = _column(ch["/world/people/capsules"], "Capsules3D:translations")
    np.testing.assert_allclose(np.array(caps, np.float64), obs.capsule_start[: len(r["t"])], atol=1e-6)
    _, strips = _column(ch["/world/closest"], "LineStrips3D:strips")
    strips = np.array(strips, np.float64)  # (T, Nw + Ns + Nc, 2, 3)
    length = np.linalg.norm(strips[:, :, 1] - strips[:, :, 0], axis=-1)
    radii = np.concatenate([obs.sphere_radius[: len(r["t"])], obs.capsule_radius[: len(r["t"])]], axis=1)
    # a line joins the axes of the nearest link and of the obstacle: its length less the two radii is
    # the recorded surface distance for one of the robot's links (the plant's physical capsules)
    link_r = np.asarray(sc.plant.link_radii)
    assert link_r.min() > 0.05
    dist = np.concatenate([r["sphere_dist"], r["capsule_dist"]], 1)
    gap = np.abs((length[:, 1:] - radii)[..., None] - link_r - dist[..., None]).min(axis=-1)
    assert gap.max() < 1e-5, gap.max()
    point_r = np.concatenate([link_r[:1], np.maximum(link_r[:-1], link_r[1:]), link_r[-1:]])
    wall_gap = np.abs(length[:, :1] - point_r[None, :] - r["wall_dist"][:, :1]).min(axis=-1)
    assert wall_gap.max() < 1e-5, wall_gap.max()
    colors = np.array(_column(ch["/world/closest"], "LineStrips3D:colors")[1])
    red = int.from_bytes(bytes(viz._MARGIN_COLORS["contact"]), "big")
    np.testing.assert_array_equal(colors[:, 1:] == red, np.concatenate([r["sphere_dist"], r["capsule_dist"]], 1) < 0)

    # contact onsets with their energy ratio: the largest is the stored metric
    _, labels = _column(ch["/world/contacts"], "Points3D:labels")
    ratios = [float(x) for ls in labels for x in re.findall(r"E/E_max = ([0-9.e+-]+)", " ".join(ls))]
    assert m["contact_count"] == len(ratios) >= 1
    assert max(ratios) == pytest.approx(m["contact_energy_ratio_max"], rel=1e-2)
    # the term that sets Δ, logged at each change, is the smallest κ-scaled term there
    ts, texts = _column(ch["/log"], "TextLog:text")
    terms = np.where(np.isfinite(r["dsm_terms"]), r["dsm_terms"], np.inf)
    active = np.argmin(terms, axis=1)
    changes = [(t0, x) for t0, ls in zip(ts, texts) for x in ls if "Δ set by" in x]
    assert len(changes) == 1 + int(np.sum(active[1:] != active[:-1]))
    for t0, x in changes:
        k = int(np.argmin(np.abs(r["t"] - t0)))
        assert f"the {DSM_TERMS[active[k]]} term" in x
    # the controller's view: the track two updates late, with 5 mm noise on every position
    _, seen = _column(ch["/world/sensed/spheres"], "Ellipsoids3D:centers")
    err = np.array(seen, np.float64)[2:, 0] - obs.sphere_center[: len(r["t"]) - 2, 0]
    assert 0.003 < err.std() < 0.007 and abs(err.mean()) < 0.003
    text = _static(ch["/summary"], "TextDocument:text")
    assert "re-simulated metrics equal the stored ones" in text and "erg.kappa_c" in text


def test_wall_lines_end_at_the_arms_nearest_capsule_surface():
    """Defect 7: the line to a wall starts at the joint point whose *capsule surface* is
    nearest (point radii, not per-joint link radii). Brute force over the link capsules:
    capsule i's distance to the plane is its nearer end's minus its radius; the line's
    length minus the radius of a capsule at its start is the minimum (and is the wall
    distance of the DSM)."""
    radii = robot.SAFETY_SHIELD_RADII  # unequal link radii, 0.085-0.135 m
    model = dynamics.arm_model(robot.RobotConfig(), jnp.float64)
    rng = np.random.default_rng(7)
    n = 200
    q = rng.uniform(robot.Q_MIN, robot.Q_MAX, (n, 7))
    pts, _ = viz.arm_frames(model, q)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = np.max(np.einsum("tpa,ta->tp", pts, normal), axis=1) + rng.uniform(0.0, 0.3, n)  # all points admissible
    lines, idx = viz.wall_lines(pts, radii, normal, offset)

    plane = offset[:, None] - np.einsum("tpa,ta->tp", pts, normal)  # (T, 8)
    brute = np.min(np.minimum(plane[:, :-1], plane[:, 1:]) - radii[None, :], axis=1)  # capsule i: p_i → p_{i+1}
    length = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1)
    np.testing.assert_allclose(lines[:, 0], pts[np.arange(n), idx], atol=0, err_msg="starts at a joint point")
    np.testing.assert_allclose(np.einsum("ta,ta->t", lines[:, 1], normal), offset, atol=1e-12, err_msg="ends on the wall")
    adjacent = [[i - 1, i] if 0 < i < 7 else ([0] if i == 0 else [6]) for i in range(8)]  # capsules at point i
    best = np.asarray([min(abs(length[t] - radii[c] - brute[t]) for c in adjacent[idx[t]]) for t in range(n)])
    assert best.max() < 1e-12, f"{np.sum(best > 1e-12)} of {n} lines do not end on the nearest capsule surface"
    law = jax.vmap(lambda p, c, o: margins.obstacle_distances(jnp.asarray(radii), p, _wall(c, o))[0][0])(
        jnp.asarray(pts), jnp.asarray(normal), jnp.asarray(offset))
    np.testing.assert_allclose(brute, law, atol=1e-12, err_msg="brute force vs the DSM's wall distance")


def _wall(normal, offset):
    from erg_jax.law.params import Obstacles

    z3, z = jnp.zeros((0, 3)), jnp.zeros((0,))
    return Obstacles(normal[None], offset[None], z3, z, z3, z3, z)


def test_quaternions_for_rerun_are_xyzw_and_turn_z_onto_the_direction():
    """rerun's (x, y, z, w) order, checked with scipy (also scalar-last), for random
    directions of any length, ±z and a direction within 1e-9 rad of −z."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    v = np.concatenate([rng.normal(size=(30, 3)) * rng.uniform(0.01, 3.0, (30, 1)),
                        [[0, 0, 2.0], [0, 0, -0.5], [1e-9, 0, -1.0]]])
    got = viz.quaternions_xyzw(v.reshape(3, 11, 3)).reshape(-1, 4)
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    np.testing.assert_allclose(Rotation.from_quat(got).apply([0.0, 0.0, 1.0]), u, atol=1e-12)
    np.testing.assert_allclose(viz.quaternions_xyzw(np.zeros(3)), [0, 0, 0, 1.0], err_msg="zero: the identity")
    assert viz.quaternions_xyzw(np.zeros((0, 3))).shape == (0, 4)


def test_a_recording_that_does_not_reproduce_the_stored_metrics_says_so(results, tmp_path):
    out, _ = results
    bad = tmp_path / "bad"
    shutil.copytree(out, bad, ignore=shutil.ignore_patterns("viz"))
    t = pq.read_table(bad / "metrics.parquet")
    col = t.column("min_distance").to_numpy().copy()
    col[:] += 0.01
    pq.write_table(t.set_column(t.schema.get_field_index("min_distance"), "min_distance", pa.array(col)),
                   bad / "metrics.parquet")
    (e,) = viz.viz(bad, "min_distance", 1, quiet=True)
    assert not e["match"] and e["mismatch"][0].startswith("min_distance: stored")
    ch = _chunks(bad / "viz" / e["file"])
    logs = [x for ls in _column(ch["/log"], "TextLog:text")[1] for x in ls]
    assert any("differ from the stored ones: min_distance" in x for x in logs)
    assert "**The re-simulated metrics differ from the stored ones:**" in _static(ch["/summary"], "TextDocument:text")
    assert json.loads((bad / "viz" / "index.json").read_text())["recordings"][0]["match"] is False


def _render(exe, html_path):
    p = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                        "--dump-dom", html_path.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


@pytest.mark.subprocess
def test_the_html_report_is_self_contained_and_its_images_load_in_chromium(results, tmp_path, browser):
    out, entries = results
    assert cli.main(["report", str(out), "--html"]) == 0
    html_path = out / "report.html"
    text = html_path.read_text()
    srcs = re.findall(r'<img[^>]* src="([^"]*)"', text)
    assert len(srcs) == 3 and all(s.startswith("data:image/png;base64,") for s in srcs)
    links = re.findall(r'<a href="([^"]*)"', text)
    assert {f"viz/{e['file']}" for e in entries} <= set(links)
    assert all((out / h).is_file() for h in links)  # relative links that resolve from the page
    assert "equals the stored metrics" in text and "erg.kappa_c" in text

    exe = browser  # the declared test dependency (tests/conftest.py): skipped with the reason if absent
    dom = _render(exe, html_path)
    assert 'data-images-loaded="3/3"' in dom
    # the check can fail: one image's data broken → Chromium reports 2 of 3 and the page says so
    broken = tmp_path / "broken.html"
    broken.write_text(text.replace(srcs[1], "data:image/png;base64,AAAA", 1))
    dom = _render(exe, broken)
    assert 'data-images-loaded="2/3"' in dom and "image failed to load" in dom
