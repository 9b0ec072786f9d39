#!/bin/bash
# The job driver as a small, self-resubmitting SLURM job (docs/hpc.md). It submits the worker jobs
# (scripts/slurm/slurm.toml), holds the seed leases and writes the job log. Five minutes before its
# walltime SLURM sends it SIGTERM: it releases its leases, resubmits itself, and the next driver
# continues where this one stopped. Submit from the directory holding scripts/.
#SBATCH -J mmdl-driver
#SBATCH -c 2
#SBATCH --mem=8G
#SBATCH -t 24:00:00
#SBATCH -A astro
#SBATCH -p cpu
#SBATCH --signal=B:TERM@300
module load python
source "$HOME/venvs/mmdl/bin/activate"
cd "$SLURM_SUBMIT_DIR"
mmdl generate --preset paper --seeds 0-4999 --root "$SCRATCH/mmdl" --model "$HOME/models/paper" \
    --slurm --slurm-config scripts/slurm/slurm.toml --no-progress --lease-timeout 300 &
pid=$!
trap 'kill -TERM "$pid"; wait "$pid"; sbatch scripts/slurm/driver.sbatch; exit 0' TERM
wait "$pid"
