"""A results folder: its manifest, fingerprint and chunks, the one resumable runner, and the
report of what it holds. Imports the batch layer's floor 0.

  ``progress``  the progress line of a long run
  ``store``     manifest, fingerprint, chunks, and the one resumable runner
  ``report``    a results folder's plots, best settings and worst rollouts
"""
