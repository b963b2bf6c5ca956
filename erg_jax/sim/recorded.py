"""Human motion the user brings: NPZ or CSV tracks of the body's points, validated.

Layout (SI units: seconds and metres, base frame of the robot):

* CSV: a header row, then one row per sample, columns
  ``t, head_x, head_y, head_z, shoulder_x, …, elbow_x, …, wrist_x, …``
  (any order, extra columns ignored).
* NPZ: arrays ``t`` (T,) and ``head``, ``shoulder``, ``elbow``, ``wrist`` (T, 3).

Time must increase strictly; the sampling rate may be anything (it is
resampled linearly to the controller's rate). Checked, with the file, row and
field named: missing columns, non-numeric or non-finite values, time that
does not increase, jumps faster than ``max_speed`` (m/s), values that look
like millimetres.
"""

from __future__ import annotations

import csv
import pathlib

import numpy as np

from erg_jax.errors import ErgJaxError

__all__ = ["MotionFileError", "POINTS", "read_tracks", "load_motion"]

POINTS = ("head", "shoulder", "elbow", "wrist")
_COLUMNS = ("t",) + tuple(f"{p}_{a}" for p in POINTS for a in "xyz")


class MotionFileError(ErgJaxError, ValueError):
    """A recorded-motion file is malformed; the message names file, row and field."""


def _fail(path, msg):
    raise MotionFileError(f"{path}: {msg}")


def _read_csv(path: pathlib.Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            _fail(path, "the file is empty; expected a header row with columns " + ", ".join(_COLUMNS))
        missing = [c for c in _COLUMNS if c not in header]
        if missing:
            _fail(path, f"missing column(s) {missing}; required: {list(_COLUMNS)}")
        index = {c: header.index(c) for c in _COLUMNS}
        rows = []
        for n, row in enumerate(reader, start=2):  # row 1 is the header
            if not row or all(not x.strip() for x in row):
                continue
            vals = []
            for c in _COLUMNS:
                i = index[c]
                text = row[i].strip() if i < len(row) else ""
                try:
                    vals.append(float(text))
                except ValueError:
                    _fail(path, f"row {n}, field {c}: {text!r} is not a number")
            rows.append((n, vals))
    if len(rows) < 2:
        _fail(path, f"{len(rows)} data row(s); at least 2 are needed")
    data = np.asarray([v for _, v in rows])
    out = {"t": data[:, 0], "_rows": np.asarray([n for n, _ in rows])}
    for k, p in enumerate(POINTS):
        out[p] = data[:, 1 + 3 * k: 4 + 3 * k]
    return out


def _read_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("t",) + POINTS if k not in z.files]
        if missing:
            _fail(path, f"missing array(s) {missing}; required: t (T,) and {list(POINTS)} (T, 3)")
        out = {k: np.asarray(z[k], dtype=np.float64) for k in ("t",) + POINTS}
    n = out["t"].shape
    if len(n) != 1 or n[0] < 2:
        _fail(path, f"array t has shape {out['t'].shape}; expected (T,) with T >= 2")
    for p in POINTS:
        if out[p].shape != (n[0], 3):
            _fail(path, f"array {p} has shape {out[p].shape}; expected ({n[0]}, 3) like t")
    out["_rows"] = np.arange(n[0])
    return out


def read_tracks(path, max_speed: float = 5.0) -> dict[str, np.ndarray]:
    """Read and validate a motion file. Returns ``t`` (T,) s and each point (T, 3) m."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise MotionFileError(f"{path}: no such file")
    if path.suffix.lower() == ".csv":
        d = _read_csv(path)
        label = "row"
    elif path.suffix.lower() == ".npz":
        d = _read_npz(path)
        label = "sample"
    else:
        raise MotionFileError(f"{path}: unknown format {path.suffix!r}; use .csv or .npz")
    rows = d.pop("_rows")
    for name in ("t",) + POINTS:
        bad = ~np.isfinite(d[name])
        if bad.any():
            i = np.argwhere(bad)[0]
            field = name if name == "t" else f"{name}_{'xyz'[i[1]]}"
            _fail(path, f"{label} {rows[i[0]]}, field {field}: {d[name][tuple(i)]} is not a finite number")
    dt = np.diff(d["t"])
    if (dt <= 0).any():
        i = int(np.argmax(dt <= 0)) + 1
        _fail(path, f"{label} {rows[i]}, field t: {d['t'][i]} s is not after the previous {label}'s {d['t'][i - 1]} s")
    biggest = max(float(np.abs(d[p]).max()) for p in POINTS)
    if biggest > 10.0:
        _fail(path, f"coordinates up to {biggest:g} look like millimetres; the file must be in metres")
    for p in POINTS:
        speed = np.linalg.norm(np.diff(d[p], axis=0), axis=1) / dt
        if (speed > max_speed).any():
            i = int(np.argmax(speed > max_speed)) + 1
            _fail(
                path,
                f"{label} {rows[i]}, field {p}: moves {speed[i - 1] * dt[i - 1]:.3g} m in {dt[i - 1]:.3g} s "
                f"({speed[i - 1]:.3g} m/s), faster than the {max_speed:g} m/s bound",
            )
    return d


def load_motion(path, n_steps: int, dt: float, max_speed: float = 5.0, dtype=np.float64):
    """A validated file resampled to ``n_steps`` samples ``dt`` apart (linear; held
    at the last sample past the file's end), as :class:`erg_jax.sim.human.Motion`."""
    import jax.numpy as jnp

    from erg_jax.sim.human import Motion

    d = read_tracks(path, max_speed)
    t = np.arange(n_steps) * dt + d["t"][0]
    res = {p: np.stack([np.interp(t, d["t"], d[p][:, a]) for a in range(3)], axis=-1) for p in POINTS}
    return Motion(**{p: jnp.asarray(res[p], dtype) for p in POINTS}, family=jnp.asarray(-1))
