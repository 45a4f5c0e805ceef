"""Sweeps: a sweep file's jobs (`sweepfile`), the launcher that runs them on `aegis.jobs`'s
scheduler and makes each an MLflow run (`launcher`), and the process one job runs in (`worker`).

It may import `aegis.jobs`, `aegis.tracking`, `aegis.run` and below; nothing imports it but the
CLI (and the benchmarks).
"""
