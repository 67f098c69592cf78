"""A small stand-in task (tiny conv net + grain data) to test the training machinery quickly.

Two top-level modules like the real model: 'posenet' (trained in stage 'pose') and 'head'
(trained in stage 'shape', posenet frozen), BatchNorm and dropout included. Data: a grain
MapDataset of deterministic random voxel grids whose target is their occupied-voxel centroid.
``python tests/training/standin.py --workdir W [--config.KEY=V ...] [--coordinator H:P
--num_processes N --process_id I]`` runs train_and_evaluate with it (used by the subprocess tests).
"""

from __future__ import annotations

import functools
import os
import signal
import sys

import flax.linen as nn
import grain
import jax
import jax.numpy as jnp
import numpy as np

GRID = 8


def make_example(index: int, nan_index: int = -1) -> dict:
    rng = np.random.default_rng(int(index))
    vox = (rng.random((GRID, GRID, GRID, 1)) < 0.1 + 0.3 * rng.random()).astype(np.float32)
    idx = np.argwhere(vox[..., 0] > 0)
    target = (idx.mean(0) if len(idx) else np.zeros(3)) / GRID * 2 - 1
    if index == nan_index:
        target = np.full(3, np.nan)
    return {"vox": vox, "target": target.astype(np.float32), "index": np.int64(index)}


def _signal_at(position, index, *, batch, signals):
    """Send SIGKILL / SIGTERM to this process when batch ``position // batch`` starts."""
    if position % batch == 0 and position // batch in signals:
        os.kill(os.getpid(), getattr(signal, "SIG" + signals[position // batch]))
    return index


class _Backbone(nn.Module):
    @nn.compact
    def __call__(self, x, train):
        x = nn.Conv(4, (3, 3, 3))(x)
        x = nn.BatchNorm(use_running_average=not train)(x)
        x = nn.relu(x)
        x = x.mean(axis=(1, 2, 3))
        return nn.Dense(3)(x), x


class _Head(nn.Module):
    @nn.compact
    def __call__(self, feats, pred, train):
        h = nn.Dense(8)(jnp.concatenate([feats, pred], -1))
        h = nn.Dropout(0.1, deterministic=not train)(nn.relu(h))
        return pred + nn.Dense(3)(h)


class _Net(nn.Module):
    @nn.compact
    def __call__(self, vox, train, stage):
        pred, feats = _Backbone(name="posenet")(vox, train and stage == "pose")
        if stage == "pose":
            return pred, pred
        return pred, _Head(name="head")(jax.lax.stop_gradient(feats), pred, train)


class StandInTask:
    """The task protocol of sgf_jax.training.task with a tiny model (see module docstring)."""

    def __init__(self, config, nan_index: int = -1, signals: dict[int, str] | None = None):
        self.config = config
        self.nan_index = nan_index
        self.signals = signals or {}  # training-batch position -> 'KILL' | 'TERM' sent to self
        self.net = _Net()
        # Saved with every checkpoint, as the real task's template meshes are (here: the voxel
        # centres in the cube frame, in which the targets are expressed).
        self.model_assets = {"voxel_centres": ((np.arange(GRID) + 0.5) / GRID * 2 - 1).astype(np.float32)}

    def trained_modules(self, stage):
        return ("posenet",) if stage == "pose" else ("head",)

    def _dataset(self, batch, shard, count, seed, start, signals=None):
        ds = grain.MapDataset.range(start, start + 10_000).shuffle(seed=seed)
        ds = ds[shard::count]
        if signals:
            ds = ds.map_with_index(functools.partial(_signal_at, batch=batch, signals=signals))
        ds = ds.map(lambda i: make_example(i, self.nan_index))
        # no prefetch threads: a batch is built when the loop asks for it (signals land exactly)
        return ds.batch(batch, drop_remainder=True).to_iter_dataset(
            grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))

    def train_iterator(self, batch, shard, count, stream=0):
        from sgf_jax.data.pipeline import stream_seed
        seed = stream_seed(self.config.seed, stream)
        return iter(self._dataset(batch, shard, count, seed, 0, self.signals))

    def val_iterator(self, batch, shard, count):
        return iter(self._dataset(batch, shard, count, 1, 100_000))

    def example_batch(self, batch):
        return {k: np.stack([v] * batch) for k, v in make_example(0).items()}

    def init(self, rng, batch):
        return dict(self.net.init({"params": rng, "dropout": rng}, batch["vox"], False, "shape"))

    def loss(self, variables, batch, rng, stage):
        (p1, p2), upd = self.net.apply(variables, batch["vox"], True, stage,
                                       rngs={"dropout": rng}, mutable=["batch_stats"])
        pred = p1 if stage == "pose" else p2
        loss = jnp.mean((pred - batch["target"]) ** 2)
        return loss, ({"mse": loss}, upd["batch_stats"])

    def evaluate(self, variables, batch, stage):
        p1, p2 = self.net.apply(variables, batch["vox"], False, stage)
        return {"err": jnp.linalg.norm(p2 - batch["target"], axis=-1) * 100.0}, {"pred": p2}

    def baseline(self, val_batches, stage):
        it = self.train_iterator(4, 0, 1)
        mean = np.mean([next(it)["target"] for _ in range(2)], axis=(0, 1))
        val = np.concatenate([b["target"] for b in val_batches])
        return {"err": float(np.linalg.norm(val - mean, axis=-1).mean() * 100.0)}

    def picture(self, pred, batch, stage, path):
        assert pred["pred"].shape[1:] == (3,)
        return None


def tiny_config(**overrides):
    """configs/synth.py:tiny with small stand-in sizes; ``overrides`` as dotted key -> string."""
    from sgf_jax import config as config_lib
    config = config_lib.load_config("configs/synth.py:tiny")
    base = {"data.batch_size": "4", "eval.batch_size": "4", "eval.num_batches": "2",
            "eval.baseline_batches": "2", "train.pose_steps": "6", "train.shape_steps": "4",
            "train.log_every": "2", "train.checkpoint_every": "3",
            "train.compilation_cache": ""}  # honest test timings: no persistent XLA cache
    base.update({k: str(v) for k, v in overrides.items()})
    return config_lib.apply_overrides(config, [f"{k}={v}" for k, v in base.items()])


def main(argv):
    """Subprocess entry: flags like python -m sgf_jax.train plus --nan_index, --dump, --signals,
    --file_size_limit (bytes: RLIMIT_FSIZE, so that larger checkpoint files fail to write)."""
    import json

    from sgf_jax.training import loop, sharding

    loop.setup_logging()
    overrides = [a for a in argv if a.startswith("--config.")]
    flags = dict(a[2:].split("=", 1) for a in argv if not a.startswith("--config."))
    sharding.initialize_distributed(flags.get("coordinator", ""), int(flags.get("num_processes", 0)),
                                    int(flags.get("process_id", -1)), flags.get("cpu_collectives", ""),
                                    int(flags.get("shutdown_timeout", sharding.SHUTDOWN_TIMEOUT_S)))
    config = tiny_config(**dict(o[len("--config."):].split("=", 1) for o in overrides))
    signals = {int(k): v for k, v in (s.split(":") for s in flags.get("signals", "").split(",") if s)}
    task = StandInTask(config, nan_index=int(flags.get("nan_index", -1)), signals=signals)
    if "file_size_limit" in flags:  # writes past it fail (EFBIG), as on a full disk
        import resource
        import signal
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        limit = int(flags["file_size_limit"])
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    from sgf_jax.training import checkpointing
    try:
        result = loop.train_and_evaluate(config, flags["workdir"], task=task)
    except loop.NonFiniteLossError as err:
        print("NONFINITE:", err, flush=True)
        return 3
    except checkpointing.CheckpointWriteError as err:
        print("CHECKPOINT_WRITE:", err, flush=True)
        return 4
    if "dump" in flags and jax.process_index() == 0:
        from sgf_jax.training import checkpointing
        _, variables = checkpointing.restore_for_inference(flags["workdir"])
        flat = {"/".join(str(getattr(p, "key", p)) for p in path): np.asarray(v)
                for path, v in jax.tree_util.tree_leaves_with_path(variables)}
        np.savez(flags["dump"], **flat)
    print("RESULT", json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    sys.exit(main(sys.argv[1:]))
