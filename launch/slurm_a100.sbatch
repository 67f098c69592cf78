#!/bin/bash
# ShapeGraFormer training on N nodes x 8 A100 GPUs: ONE PROCESS PER NODE, each driving its 8 GPUs.
# jax.distributed.initialize() auto-detects the SLURM job (coordinator = first node, process id =
# SLURM_PROCID), so the run needs no address flags. The global batch (data.batch_size) is split
# over all N*8 GPUs; it must be a multiple of N*8.
#
#   sbatch --nodes=2 launch/slurm_a100.sbatch                       # HO-3D v3, paper config
#   sbatch --nodes=4 launch/slurm_a100.sbatch configs/dexycb_s1.py --config.data.root=/data/dex-ycb
#
# Environment: WORKDIR (default runs/<config file name>), BATCH (the global batch; default 32 per
# GPU), PYTHON (the interpreter, flags allowed). Flags after the config reach every task as given.
# A batch per GPU larger than its memory holds: add --config.train.accumulate=K (each step as K
# micro-batches; BATCH a multiple of K x the GPUs).
# tests/test_launch.py runs this script under a stand-in srun.
#
# Preemption / time limit: SLURM sends SIGTERM (here 120 s before the end, --signal); the run saves
# a checkpoint and exits 0; resubmitting the same command with the same workdir resumes exactly.
# Resubmitted with another --nodes (a data position per process), it stops saying so; add
# --config.train.on_data_mismatch=restart to go on from the checkpoint with a fresh data stream.
# An error in one task only (a full disk under process 0's files, a bad frame in one shard) is
# printed by that task, which then waits --shutdown_timeout s (60) before jax ends every task.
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
read -ra PY <<< "${PYTHON:-python}"  # PYTHON may carry interpreter flags
BATCH_SIZE="${BATCH:-$((32 * 8 * SLURM_NNODES))}"  # 32 per GPU

cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9}"
# One task per node, python itself (SIGTERM reaches it). The extra flags pass through as given
# (spaces and quotes intact) after the default batch size, so a --config.data.batch_size there wins.
srun --kill-on-bad-exit=1 "${PY[@]}" -m sgf_jax.train --config "${CONFIG}" --workdir "${WORKDIR}" \
  "--config.data.batch_size=${BATCH_SIZE}" "$@"
