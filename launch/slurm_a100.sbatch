#!/bin/bash
# ShapeGraFormer training on N nodes x 8 A100 GPUs: ONE PROCESS PER NODE, each driving its 8 GPUs.
# jax.distributed.initialize() auto-detects the SLURM job (coordinator = first node, process id =
# SLURM_PROCID), so the run needs no address flags. The global batch (data.batch_size) is split
# over all N*8 GPUs; it must be a multiple of N*8.
#
#   sbatch --nodes=2 launch/slurm_a100.sbatch                       # HO-3D v3, paper config
#   sbatch --nodes=4 launch/slurm_a100.sbatch configs/dexycb_s1.py --config.data.root=/data/dex-ycb
#
# Preemption / time limit: SLURM sends SIGTERM (here 120 s before the end, --signal); the run saves
# a checkpoint and exits 0; resubmitting the same command with the same workdir resumes exactly.
#SBATCH --job-name=sgf_jax
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=24:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=%x-%j.out
set -euo pipefail

CONFIG="${1:-configs/ho3d_v3.py}"
shift || true
WORKDIR="${WORKDIR:-runs/$(basename "${CONFIG%%:*}" .py)}"
PYTHON="${PYTHON:-python}"

cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9}"
# srun starts one task per node; `exec` inside lets SIGTERM reach python directly.
srun --kill-on-bad-exit=1 bash -c "exec ${PYTHON} -m sgf_jax.train --config '${CONFIG}' \
  --workdir '${WORKDIR}' $* --config.data.batch_size=\${BATCH:-$((32 * 8 * SLURM_NNODES))}"
