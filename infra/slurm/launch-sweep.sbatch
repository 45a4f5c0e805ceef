#!/bin/bash
# Runs the sweep LAUNCHER as a small, long CPU job. It submits each sweep job as its own Slurm job
# (the sweep file's [slurm] table), relays their results to MLflow and must outlive them all,
# so give it the whole sweep's wall time. Alternative: run the same command in tmux on a login node.
#
#   sbatch [--partition=P] infra/slurm/launch-sweep.sbatch SWEEP_FILE [OVERRIDES] [OPTIONS]
#   e.g. sbatch -p cpu infra/slurm/launch-sweep.sbatch infra/slurm/table4-alpha.toml seed=0,1
#
# Everything after the sweep file goes to `aegis sweep` (overrides such as seed=0, --workers 8).
# No partition here: the cluster's default, or sbatch's -p.
#SBATCH --job-name=aegis-sweep
#SBATCH --cpus-per-task=1
#SBATCH --mem=4G
#SBATCH --time=3-00:00:00
#SBATCH --output=aegis-sweep-%j.log

set -euo pipefail
SWEEP_FILE=${1:?usage: sbatch launch-sweep.sbatch SWEEP_FILE [OVERRIDES] [OPTIONS]}
shift

# Submit from the directory sbatch ran in: runs/<sweep>/ must be on a file system that every
# node sees (the jobs write job.log and result.json there; submitit keeps its files in .submitit/).
cd "${SLURM_SUBMIT_DIR:-.}"

# The environment with aegis installed, on the shared file system too (jobs run its python).
source "${AEGIS_VENV:-.venv}/bin/activate"

# Where runs are recorded. A tracking server (infra/compose.yaml) is safest; a SQLite file is
# fine when only this launcher writes it and it is not on NFS (SQLite locking is unreliable there).
export MLFLOW_TRACKING_URI=${MLFLOW_TRACKING_URI:-sqlite:///$PWD/mlflow.db}

# Re-running the same command later skips FINISHED jobs and reruns failed or killed ones.
exec aegis sweep "$SWEEP_FILE" "$@" --backend slurm --no-progress
