"""The obstacle-motion DSM study, run through ``erg-jax study`` (intervals: tests/test_stats.py)."""

import json

from erg_jax.app import cli


def test_velocity_dsm_gives_fewer_or_softer_contacts_on_fast_intrusions(tmp_path, capsys):
    """Issue 3: fewer *or* softer, on the README's 64 seeded intrusions. (With 16 of
    them neither variant has a single robot-moving contact: no difference to see.)"""
    assert cli.main(["study", "obstacle-motion", "--n", "64", "--seed", "0", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    table = json.loads((tmp_path / "obstacle-motion-n64-seed0.json").read_text())["variants"]
    static, velocity = table["static"], table["velocity"]
    assert static["contact"]["n"] == 64 and static["contact"]["method"].startswith("Clopper–Pearson")
    assert static["contact"]["count"] > 0, "the intrusions must be fast enough to force contacts"
    fewer = velocity["contact"]["count"] < static["contact"]["count"]
    softer = (
        velocity["robot_moving_contact"]["count"] <= static["robot_moving_contact"]["count"]
        and velocity["energy_ratio_max"] < static["energy_ratio_max"]
    )
    assert fewer or softer, table
    assert not static["nonfinite"] and not velocity["nonfinite"]
    c = static["contact"]
    assert f"| static | {c['count']}/64 [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]" in printed
    assert "Clopper–Pearson" in printed
