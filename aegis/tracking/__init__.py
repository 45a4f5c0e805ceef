"""MLflow tracking: the store's URI and readers, a buffered Tracker for `run_job`, the runs' tags,
and the vocabulary every writer and reader shares (`names`: statuses, kinds, tags, metric keys).

Only this package imports mlflow. The sweep launcher writes through it from the parent process
alone (its workers report through events files); study workers still write their trials' runs
through it themselves (issue 12 item 2 moves them onto the same path).
Import the submodules (`aegis.tracking.names`, `.store`, `.tracker`, `.runs`) directly: this
file imports nothing, so `aegis --help` and the workers stay fast.
"""
