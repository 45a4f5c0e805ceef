"""Where jobs run, and the one loop that runs them: the layer under sweeps and studies.

- `backend`: the seam (`Backend`: submit, poll, cancel), the work item, job states, failures as
  values; `local` (processes here) and `slurm` (submitit) fill it in.
- `scheduler`: submit up to N, poll, timeout, retry, cancel on a signal, and callbacks for a
  job's start, its events and its end: the only job loop; `drive` runs it for an application.
- `events`: how a worker reports (a JSON-lines file of tracker calls the parent relays).
- `worker`: what every worker process does first (threads before torch, output, death with its
  parent, its result file; `WorkerEntry`: a worker module's entry points); `guards`: what the
  parent holds (one parent per directory, signals).
- `limits`: workers, threads, retries and timeout, as files give them and flags override them.
- `liveness`, `logtail`, `display`, `faults` (test-only fault injection).

It may import `aegis.errors`, `aegis.logs`, `aegis.learner.hooks`, `aegis.atomic` and
`aegis.tomlcheck`, never mlflow, optuna, `aegis.tracking`, the sweep package or the study package.
"""
