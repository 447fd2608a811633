#!/bin/bash
#SBATCH --job-name=pblrl-fig2a
#SBATCH --array=0-1              # job i runs seeds i*PER_JOB .. min((i+1)*PER_JOB, SEEDS)-1
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --requeue                # a preempted job is queued again: the same command continues
#SBATCH --signal=B:TERM@120      # SIGTERM 2 min before the limit: pblrl checkpoints, exits 143
#SBATCH --output=runs/fig2a-jobs/%A_%a.log
set -euo pipefail
CONFIG=${CONFIG:-experiments/fig2a.yaml}
SEEDS=${SEEDS:-10}
PER_JOB=${PER_JOB:-5}            # --array=0-$(( (SEEDS + PER_JOB - 1) / PER_JOB - 1 ))
A=$(( SLURM_ARRAY_TASK_ID * PER_JOB ))
B=$(( A + PER_JOB < SEEDS ? A + PER_JOB : SEEDS ))
# Every job's seeds in groups of W = gcd(SEEDS, PER_JOB) (W divides every job's count, the
# last one's too), so the jobs merge into the SEEDS-seed run made with --seed-groups
# SEEDS / W, bit for bit: 10 = 5 + 5 is one group of 5 a job; 7 = 3 + 3 + 1, groups of 1.
W=$SEEDS; R=$PER_JOB; while (( R )); do T=$(( W % R )); W=$R; R=$T; done
mkdir -p runs/fig2a-jobs
exec pblrl run "$CONFIG" --seed-ids "$A:$B" --seed-groups "$(( (B - A) / W ))" \
    --out "runs/fig2a-jobs/seeds-$A-$B" --resume-if-exists --quiet
