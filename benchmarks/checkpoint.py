"""Checkpoint save time of a run's TrainState (sgf_jax.training.checkpointing.Checkpointer).

    python benchmarks/checkpoint.py [--config configs/synth.py:tiny] [--stage shape] [--reps 7]

The state is the config's shape-stage TrainState (every network's parameters and batch
statistics, Adam's moments of the trained ones), random values of the right shapes (no init
compile).
Forms, in turns, each into its own directory (keep 3, as the loop): the baseline hands orbax the
jax.Arrays (orbax's default path: replica slices, host transfers, sharding metadata per array);
'host copy' (the default on one process) hands it numpy copies (jax.device_get). Prints the
median wall and CPU seconds per save and the ratio; checks that both restore the saved state.
"""
from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np


def build_state(spec: str, stage: str):
    from sgf_jax import config as config_lib
    from sgf_jax.training import loop, optim, task as task_lib
    from sgf_jax.training.sharding import Sharding

    config = config_lib.load_config(spec)
    task = task_lib.build_task(config)
    example = task.example_batch(config.data.batch_size)
    variables_shape = jax.eval_shape(task.init, jax.random.PRNGKey(0), example)
    tx = optim.make_optimizer(config_lib.view(optim.OptimConfig, config.optim), 1000)
    sharding = Sharding.create()
    abstract = loop._abstract_state(task, tx, task.trained_modules(stage), variables_shape,
                                    sharding)
    rng = np.random.default_rng(0)

    def fill(s):  # random values: the restore check below compares something
        x = (rng.standard_normal(s.shape) if jnp.issubdtype(s.dtype, jnp.floating)
             else rng.integers(0, 1000, s.shape))
        return jax.device_put(np.asarray(x, s.dtype), s.sharding)
    return jax.tree.map(fill, abstract), abstract


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/synth.py:tiny")
    ap.add_argument("--stage", default="shape")
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args()
    logging.getLogger("absl").setLevel(logging.ERROR)
    from sgf_jax.training import checkpointing

    state, abstract = build_state(args.config, args.stage)
    leaves = jax.tree.leaves(state)
    mb = sum(x.nbytes for x in leaves) / 2**20
    print(f"{args.config} stage {args.stage}: TrainState of {len(leaves)} arrays, {mb:.1f} MiB")
    forms = {"jax.Arrays (baseline)": False, "host copy (default)": True}
    with tempfile.TemporaryDirectory() as tmp:
        ckpts = {name: checkpointing.Checkpointer(f"{tmp}/{i}", keep=3, host_copy=host)
                 for i, (name, host) in enumerate(forms.items())}
        times = {name: [] for name in forms}
        for step in range(1, args.reps + 2):  # the first save of each (directory set-up) untimed
            for name, ck in ckpts.items():
                w, c = time.perf_counter(), time.process_time()
                ck.save(step, state, None, {"step": step})
                if step > 1:
                    times[name].append((time.perf_counter() - w, time.process_time() - c))
        restored = {name: ck.restore(args.reps + 1, abstract, None) for name, ck in ckpts.items()}
        for ck in ckpts.values():
            ck.close()
    a, b = (jax.tree.leaves(r) for r in restored.values())
    same = all(np.array_equal(np.asarray(x), np.asarray(o)) and np.array_equal(
        np.asarray(y), np.asarray(o)) and x.sharding == y.sharding == o.sharding
        for x, y, o in zip(a, b, leaves))
    print(f"both restore the saved state (values and shardings): {same}")
    med = {k: tuple(statistics.median(t[i] for t in v) for i in range(2)) for k, v in times.items()}
    for name, (w, c) in med.items():
        print(f"  {name:24s} {w:6.3f} s wall  {c:6.3f} s cpu  per save (median of {args.reps})")
    (bw, bc), (hw, hc) = med.values()
    print(f"  host copy speed-up: {bw / hw:.2f}x wall, {bc / hc:.2f}x cpu")


if __name__ == "__main__":
    main()
