#!/bin/bash
# ShapeGraFormer training on N nodes x 8 H100 GPUs: ONE PROCESS PER GPU (8 tasks per node).
# Each process sees one GPU (CUDA_VISIBLE_DEVICES=SLURM_LOCALID); jax.distributed.initialize()
# auto-detects SLURM (SLURM_PROCID / SLURM_NTASKS, coordinator on the first node).
#
#   sbatch --nodes=2 launch/slurm_h100.sbatch configs/ho3d_v3.py --config.model.dtype=bfloat16
#
# Environment: WORKDIR (default runs/<config file name>), BATCH (the global batch; default 32 per
# GPU), PYTHON (the interpreter, flags allowed). Flags after the config reach every task as given.
# A batch per GPU larger than its memory holds: add --config.train.accumulate=K (each step as K
# micro-batches; BATCH a multiple of K x the GPUs).
# tests/test_launch.py runs this script under a stand-in srun.
#
# SIGTERM (sent 120 s before the time limit) -> checkpoint + clean exit; resubmit to resume (with
# another --nodes it stops saying so: --config.train.on_data_mismatch=restart goes on from the
# checkpoint with a fresh data stream). An error in one task only (a full disk under process 0's
# files, a bad frame in one shard) is printed by that task, which then waits --shutdown_timeout s
# (60) before jax ends every task.
#SBATCH --job-name=sgf_jax
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=%x-%j.out
set -euo pipefail

CONFIG="${1:-configs/ho3d_v3.py}"
shift || true
WORKDIR="${WORKDIR:-runs/$(basename "${CONFIG%%:*}" .py)}"
read -ra PY <<< "${PYTHON:-python}"  # PYTHON may carry interpreter flags
BATCH_SIZE="${BATCH:-$((32 * SLURM_NTASKS))}"  # 32 per GPU

cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"
# Each task sees only its own GPU, then becomes python (`exec`: SIGTERM reaches it). The extra
# flags pass through as given (spaces and quotes intact) after the default batch size, so a
# --config.data.batch_size there wins.
srun --kill-on-bad-exit=1 bash -c 'export CUDA_VISIBLE_DEVICES="${SLURM_LOCALID}"; exec "$@"' task \
  "${PY[@]}" -m sgf_jax.train --config "${CONFIG}" --workdir "${WORKDIR}" \
  "--config.data.batch_size=${BATCH_SIZE}" "$@"
