"""The tests' shared tiny problems: one resolved config each, so every test file that uses it
builds (config.experiment caches it) and compiles it once per worker."""

import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

#: Exp 5 shortened to 0.6 s, the person moving from the start, fast (a contact is possible)
EXP5 = CONFIGS / "exp5.toml"
EXP5_TINY = ["scenario.duration=0.6", "human.start=0.0", "human.peak_speed=2.0"]
