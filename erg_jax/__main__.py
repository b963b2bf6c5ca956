"""``python -m erg_jax ...`` is ``erg-jax ...``."""

import sys

from erg_jax.app.cli import main

sys.exit(main())
