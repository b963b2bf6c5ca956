"""The application: the ``erg-jax`` command, run folders, reports, recordings, benchmarks."""
