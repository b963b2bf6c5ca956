"""Recorded motion files: round trip, resampling, and every malformation named."""

import csv

import numpy as np
import pytest

from erg_jax.sim import recorded
from erg_jax.sim.recorded import MotionFileError
from paths import REPO

T = np.linspace(0.0, 2.0, 121)  # 60 Hz


def _tracks():
    s = 0.5 * (1 - np.cos(np.pi * T / 2.0))
    shoulder = np.tile([0.9, 0.0, 0.45], (T.size, 1))
    wrist = shoulder + np.stack([-0.1 - 0.3 * s, 0.1 * s, -0.3 + 0.2 * s], axis=1)
    elbow = 0.5 * (shoulder + wrist) + np.array([0.0, 0.0, -0.05])
    head = shoulder + np.array([0.05, 0.18, 0.27])
    return {"t": T, "head": head, "shoulder": shoulder, "elbow": elbow, "wrist": wrist}


def _write_csv(path, d, mutate=None):
    header = list(recorded._COLUMNS)
    rows = [[d["t"][i]] + [d[p][i, a] for p in recorded.POINTS for a in range(3)] for i in range(T.size)]
    if mutate:
        header, rows = mutate(header, rows)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def test_csv_and_npz_round_trip_and_resample(tmp_path):
    d = _tracks()
    c = _write_csv(tmp_path / "m.csv", d)
    n = tmp_path / "m.npz"
    np.savez(n, **d)
    for path in (c, n):
        m = recorded.load_motion(path, n_steps=201, dt=0.01)
        assert m.wrist.shape == (201, 3)
        np.testing.assert_allclose(np.asarray(m.wrist[-1]), d["wrist"][-1], atol=1e-12)
        np.testing.assert_allclose(np.asarray(m.wrist[100]), [np.interp(1.0, T, d["wrist"][:, a]) for a in range(3)], atol=1e-12)


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda h, r: (h[:-1], [x[:-1] for x in r]), "missing column(s) ['wrist_z']"),
        (lambda h, r: (h, r[:5] + [[r[5][0] - 0.1] + r[5][1:]] + r[6:]), "row 7, field t: "),
        (lambda h, r: (h, r[:3] + [r[3][:4] + ["nan"] + r[3][5:]] + r[4:]), "row 5, field shoulder_x: nan is not a finite number"),
        (lambda h, r: (h, r[:8] + [r[8][:10] + ["abc"] + r[8][11:]] + r[9:]), "row 10, field wrist_x: 'abc' is not a number"),
        (lambda h, r: (h, [[x[0]] + [v * 1000 for v in x[1:]] for x in r]), "look like millimetres"),
        (lambda h, r: (h, r[:20] + [r[20][:10] + [r[20][10] + 0.5] + r[20][11:]] + r[21:]),
         "row 22, field wrist: moves 0.498 m in 0.0167 s (29.9 m/s), faster than the 5 m/s bound"),
    ],
    ids=["missing", "time", "nan", "text", "mm", "jump"],
)
def test_malformed_csv_is_named(tmp_path, mutate, message):
    path = _write_csv(tmp_path / "bad.csv", _tracks(), mutate)
    with pytest.raises(MotionFileError) as err:
        recorded.read_tracks(path)
    assert message in str(err.value) and str(path) in str(err.value)


def test_malformed_npz_and_format(tmp_path):
    d = _tracks()
    bad = dict(d)
    bad.pop("elbow")
    np.savez(tmp_path / "a.npz", **bad)
    with pytest.raises(MotionFileError, match=r"missing array\(s\) \['elbow'\]"):
        recorded.read_tracks(tmp_path / "a.npz")
    bad = dict(d, wrist=d["wrist"][:, :2])
    np.savez(tmp_path / "b.npz", **bad)
    with pytest.raises(MotionFileError, match=r"array wrist has shape \(121, 2\); expected \(121, 3\)"):
        recorded.read_tracks(tmp_path / "b.npz")
    (tmp_path / "c.txt").write_text("x")
    with pytest.raises(MotionFileError, match="unknown format '.txt'"):
        recorded.read_tracks(tmp_path / "c.txt")


def test_a_recorded_motion_drives_a_rollout_and_bad_files_stop_the_cli(tmp_path, capsys):
    import pathlib

    from erg_jax.app import cli

    exp5 = REPO / "configs" / "exp5.toml"
    d = _tracks()
    _write_csv(tmp_path / "person.csv", d)
    out = tmp_path / "run"
    sets = ["human.motion='file'", f"human.file='{tmp_path / 'person.csv'}'", "scenario.duration=2.0"]
    assert cli.main(["run", str(exp5), "--out", str(out)] + [a for s in sets for a in ("--set", s)]) == 0
    import json

    m = json.loads((out / "metrics.json").read_text())
    assert m["min_distance"] is not None and m["min_distance"] > 0.0
    # the person in the run is the file's: the recorded head distances are those of the
    # run's q to the file's head track (resampled at 100 Hz), by brute force
    import jax

    from erg_jax import config
    from erg_jax.law import dynamics

    ts = np.load(out / "timeseries.npz")
    cfg = config.load(exp5, sets)
    ex = config.build(cfg, backend="jax")
    t = np.arange(ts["q"].shape[0]) * ex.t_erg + T[0]
    head = np.stack([np.interp(t, T, d["head"][:, a]) for a in range(3)], axis=-1)
    pts = np.asarray(jax.vmap(lambda q: dynamics.points(ex.world.plant.arm, q))(ts["q"]))
    a, b = pts[:, :-1], pts[:, 1:]
    ab = b - a
    ab2 = np.sum(ab * ab, -1)
    lam = np.clip(np.sum((head[:, None] - a) * ab, -1) / np.where(ab2 > 0, ab2, 1.0), 0.0, 1.0)
    d_link = np.linalg.norm(a + lam[..., None] * ab - head[:, None], axis=-1) - np.asarray(ex.world.plant.link_radii)
    want = d_link.min(axis=1) - cfg.human["head_radius"]
    np.testing.assert_allclose(ts["sphere_dist"][:, 0], want, atol=1e-9, err_msg="head distance to the file's head")
    _write_csv(tmp_path / "bad.csv", d, lambda h, r: (h[:-1], [x[:-1] for x in r]))
    sets[1] = f"human.file='{tmp_path / 'bad.csv'}'"
    out2 = tmp_path / "run2"
    assert cli.main(["run", str(exp5), "--out", str(out2)] + [a for s in sets for a in ("--set", s)]) == 2
    assert "missing column(s) ['wrist_z']" in capsys.readouterr().err and not out2.exists()
