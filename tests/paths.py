"""Where the repository's files are, for tests at any depth of tests/."""

import pathlib

#: the repository's root folder (configs/, sweeps/, results/, erg_jax/)
REPO = pathlib.Path(__file__).resolve().parent.parent
