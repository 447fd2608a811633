#!/bin/bash
#SBATCH --job-name=pblrl-fig2a
#SBATCH --array=0-1              # job i runs seeds 5i .. 5i+4
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --requeue                # a preempted job is queued again: the same command continues
#SBATCH --signal=B:TERM@120      # SIGTERM 2 min before the limit: pblrl checkpoints, exits 143
#SBATCH --output=runs/fig2a-jobs/%A_%a.log
set -euo pipefail
CONFIG=${CONFIG:-experiments/fig2a.yaml}
SEEDS=${SEEDS:-10}
PER_JOB=${PER_JOB:-5}
A=$(( SLURM_ARRAY_TASK_ID * PER_JOB ))
B=$(( A + PER_JOB < SEEDS ? A + PER_JOB : SEEDS ))
mkdir -p runs/fig2a-jobs
# --seed-groups 1: each job's 5 seeds in one vmapped call, so the merged run equals the
# 10-seed run made with --seed-groups 2 bit for bit.
exec pblrl run "$CONFIG" --seed-ids "$A:$B" --seed-groups 1 \
    --out "runs/fig2a-jobs/seeds-$A-$B" --resume-if-exists --quiet
