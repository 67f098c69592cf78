#!/usr/bin/env bash
# Two CPU processes on this machine form one 2-device jax.distributed run (gloo collectives,
# coordinator 127.0.0.1:PORT): the multi-host code path without a cluster.
#
#   launch/local_multihost.sh                        # synth tiny, a short run in /tmp/sgf_multihost
#   launch/local_multihost.sh --config.train.pose_steps=20 --workdir=/tmp/w
# Extra flags go to both processes. Exit status: non-zero if either process failed.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python}"
PORT="${PORT:-$((20000 + RANDOM % 20000))}"
WORKDIR="${WORKDIR:-/tmp/sgf_multihost}"
NUM=2
ARGS=(--workdir="${WORKDIR}" --config.train.pose_steps=4 --config.train.shape_steps=2
      --config.train.log_every=1 --config.train.checkpoint_every=2 --config.eval.num_batches=1
      "$@")
pids=()
for ((i = 0; i < NUM; i++)); do
  JAX_PLATFORMS=cpu "${PYTHON}" -m sgf_jax.train --coordinator="127.0.0.1:${PORT}" \
    --num_processes="${NUM}" --process_id="${i}" --cpu_collectives=gloo "${ARGS[@]}" \
    > >(sed "s/^/[process ${i}] /") 2>&1 &
  pids+=($!)
done
# forward Ctrl-C / SIGTERM to both (they checkpoint and exit together)
trap 'kill -TERM "${pids[@]}" 2>/dev/null' INT TERM
status=0
for pid in "${pids[@]}"; do wait "${pid}" || status=$?; done
exit "${status}"
