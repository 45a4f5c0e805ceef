"""Optuna studies: the study file (`studyfile`), the storage (`storage`), the runner that asks for
trials and runs each one as a job on `aegis.jobs`'s scheduler (`runner`, `trials`), the trial's
worker process (`trial_worker`) and objective (`objective`), and the report (`report`).

It may import `aegis.jobs`, `aegis.tracking`, `aegis.run` and below, never the sweep package
(`aegis.sweep`); the worker side (`trial_worker`, `objective`) imports neither optuna nor mlflow.
"""
