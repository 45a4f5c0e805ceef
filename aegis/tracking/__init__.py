"""MLflow tracking: the store's URI, a buffered Tracker for `run_job`, and the runs' tags.

Only this package and the sweep launcher import mlflow; the trainer sees `aegis.hooks.Tracker`.
Import the submodules (`aegis.tracking.store`, `.tracker`, `.runs`) directly: this file imports
nothing, so `aegis --help` and the workers stay fast.
"""
