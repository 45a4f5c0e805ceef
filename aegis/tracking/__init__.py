"""MLflow tracking: the store's URI and readers, a buffered Tracker for `run_job`, the relay that
feeds a job's run from its worker's events file, the runs' tags, and the vocabulary every writer
and reader shares (`names`: statuses, kinds, tags, metric keys).

Only this package imports mlflow, and only parent processes write through it (a sweep's
launcher, a study's runner): every worker, sweep job or trial, reports through its events file,
which the parent relays (`relay`), so each store has one writer. It may import `aegis.jobs.events`
(the events format) and nothing of the sweep or study packages.
Import the submodules (`aegis.tracking.names`, `.store`, `.tracker`, `.runs`, `.relay`)
directly: this file imports nothing, so `aegis --help` and the workers stay fast.
"""
