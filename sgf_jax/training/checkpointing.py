"""One orbax CheckpointManager per workdir: train state + grain iterator state + metadata (STYLE 6).

Layout: ``WORKDIR/checkpoints/<step>/{state, data, meta, assets}``. orbax writes each step into a
temporary directory and renames it when complete, so a killed save leaves only a
``*.orbax-checkpoint-tmp-*`` directory: it is never listed as a step, is reported and deleted
when the manager opens. A step directory that still fails to restore is reported and the
next older step is used. ``meta`` holds the stage that wrote it and the run's config (JSON);
``assets`` the task's model assets (numpy arrays the model is built from besides the config, e.g.
its template meshes), so that a checkpoint rebuilds its model without the dataset.
"""

from __future__ import annotations

import logging
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import grain
import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from sgf_jax.config import ConfigError
from sgf_jax.io.files import disk_full_reason

log = logging.getLogger(__name__)

TMP_MARKER = ".orbax-checkpoint-tmp"
ITEMS = ("state", "data", "meta", "assets")
_DATA_FILE = re.compile(r"process_(\d+)-of-(\d+)\.json")  # grain's handler: a file per process


class IncompatibleCheckpointError(ConfigError):
    """A checkpoint whose variables or optimizer state are not those this config builds (other
    model or optimizer settings): not damage, so no older step is tried and nothing is moved."""


class CheckpointWriteError(RuntimeError):
    """A checkpoint that could not be written (a full disk or quota, permissions): the run stops;
    the complete steps before it are kept and the same command resumes from the newest."""


def _handlers() -> dict:
    """Every item's handler, given up front: without them ``item_metadata`` is None for items
    not yet restored (and orbax warns for each)."""
    return {"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler(),
            "assets": ocp.StandardCheckpointHandler(), "data": grain.checkpoint.CheckpointHandler()}


def _shapes(tree: Any) -> dict[str, tuple]:
    return {jax.tree_util.keystr(path, simple=True, separator="/"): tuple(leaf.shape)
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def checkpoint_dir(workdir: str | Path) -> Path:
    return Path(workdir).resolve() / "checkpoints"


def complete_steps(directory: Path) -> list[int]:
    """The steps whose checkpoint directories are complete (orbax renames a step's temporary
    directory to its number once it is), oldest first; [] when there are none."""
    try:
        return sorted(int(p.name) for p in Path(directory).iterdir() if p.name.isdigit())
    except OSError:
        return []


def unfinished(directory: Path) -> list[Path]:
    """Temporary directories of saves that never finished (killed mid-write)."""
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if TMP_MARKER in p.name)


class Checkpointer:
    """Saves / restores (TrainState, grain iterator, meta) at global steps, keeping the last ``keep``."""

    def __init__(self, workdir: str | Path, keep: int = 3, async_save: bool = False,
                 host_copy: bool | None = None):
        """``host_copy``: hand orbax numpy copies of the state's arrays instead of the
        jax.Arrays (default: when one process holds every array). orbax's per-array work for a
        jax.Array (replica slices, host transfer, sharding metadata) is ~1 ms of CPU, and a
        TrainState has hundreds of arrays: `python benchmarks/checkpoint.py`. Either way the
        checkpoint restores the same state (tests/training/test_checkpointing.py)."""
        self.directory = checkpoint_dir(workdir)
        self.host_copy = jax.process_count() == 1 if host_copy is None else host_copy
        stale = unfinished(self.directory)
        if stale and jax.process_index() == 0:
            log.warning("ignoring %d unfinished checkpoint write(s) in %s: %s", len(stale),
                        self.directory, ", ".join(p.name for p in stale))
        self.ignored = [p.name for p in stale]
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, cleanup_tmp_directories=True,
            enable_async_checkpointing=async_save)
        self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=ITEMS,
                                             item_handlers=_handlers())

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def save(self, step: int, state: Any, data_iter: Any, meta: dict,
             assets: dict | None = None) -> None:
        if self.host_copy:
            state = jax.device_get(state)
        args = {"state": ocp.args.StandardSave(state), "meta": ocp.args.JsonSave(meta)}
        if data_iter is not None:
            args["data"] = grain.checkpoint.CheckpointSave(data_iter)
        if assets:
            args["assets"] = ocp.args.StandardSave({k: np.asarray(v) for k, v in assets.items()})
        try:
            self.manager.save(step, args=ocp.args.Composite(**args), force=True)
        except Exception as err:  # noqa: BLE001 - orbax / tensorstore raise ValueError, OSError, ...
            raise self._write_failed(step, err) from err

    def _write_failed(self, step: int | None, err: Exception) -> CheckpointWriteError:
        text = str(err).strip()
        full = disk_full_reason(err)
        # tensorstore's messages run to several hundred characters of paths: the OS's reason
        reason = full or (text.splitlines()[0][:300] if text else type(err).__name__)
        complete = [s for s in complete_steps(self.directory) if s != step]
        what = f"checkpoint step {step}" if step is not None else "a checkpoint"
        then = (f"the same command resumes from step {complete[-1]} (the newest complete one)"
                if complete else "the same command starts afresh (no step is complete)")
        fix = "free space there (or lower train.keep_checkpoints), then" if full else \
            "once the folder can be written,"
        return CheckpointWriteError(f"{what} could not be written in {self.directory}: {reason}. "
                                    f"Training stopped; {fix} {then}")

    def wait(self) -> None:
        try:
            self.manager.wait_until_finished()
        except Exception as err:  # noqa: BLE001 - an async save's failure surfaces here
            raise self._write_failed(None, err) from err

    def read_meta(self, step: int) -> dict:
        out = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(out["meta"])

    def data_mismatch(self, step: int, data_iter: Any) -> list[str]:
        """Why ``step``'s saved data-iterator position cannot resume ``data_iter`` (this run's):
        it was saved by another number of processes (grain keeps a position per process), or what
        the iterator's ``state_mismatch`` finds (BatchIterator: the worker count, the sampler, the
        source). [] when it can, or when the step has no data item that reads (restore reports
        a damaged one)."""
        directory = self.directory / str(step) / "data"
        try:
            names = [p.name for p in directory.iterdir()]
        except OSError:
            return []
        counts = sorted({int(m[2]) for name in names if (m := _DATA_FILE.fullmatch(name))})
        if not counts:
            return []
        n, i = jax.process_count(), jax.process_index()
        if counts != [n]:
            return [f"processes: saved by {' and '.join(map(str, counts))}, this run has {n}"]
        check = getattr(data_iter, "state_mismatch", None)
        try:
            saved = (directory / f"process_{i}-of-{n}.json").read_bytes()
        except OSError:
            return []
        return list(check(saved)) if check is not None else []

    def check_shapes(self, step: int, expected: dict[str, Any]) -> None:
        """Raise IncompatibleCheckpointError when ``step``'s state items (``{'params': ...,
        'batch_stats': ..., 'opt_state': ...}``, in that order) do not have the leaves and shapes
        of ``expected`` (abstract arrays). A step whose metadata does not read is left to
        ``restore`` to report."""
        try:
            stored = self.manager.item_metadata(step)["state"]
            have = {k: _shapes(stored[k]) for k in expected}
        except Exception:  # noqa: BLE001 - damaged or partial: restore reports it
            return
        for item, tree in expected.items():
            want, got = _shapes(tree), have[item]
            problems = [f"{item}/{k}: stored {got[k]}, this config {want[k]}"
                        for k in sorted(want.keys() & got.keys()) if want[k] != got[k]]
            problems += [f"{item}/{k}: only in this config" for k in sorted(want.keys() - got.keys())]
            problems += [f"{item}/{k}: only in the checkpoint" for k in sorted(got.keys() - want.keys())]
            if not problems:
                continue
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            if item == "opt_state":  # the model fits: optimizer settings changed its state
                what, fix = ("another optimizer (optim.* settings such as clip_norm or "
                             "weight_decay) than this config builds", "or start a new --workdir "
                             f"from its weights with --config.train.init_from={self.directory.parent}")
            else:
                what, fix = "another model than this config builds", "or train in another --workdir"
            raise IncompatibleCheckpointError(
                f"checkpoint step {step} in {self.directory} was written by {what}: "
                f"{'; '.join(problems[:3])}{more}. Resume with the settings the run was trained "
                f"with (its config.json), {fix}")

    def restore(self, step: int, abstract_state: Any, data_iter: Any) -> Any:
        """The TrainState saved at ``step`` (shaped/sharded like ``abstract_state``); the
        iterator ``data_iter`` is set to its saved position in place."""
        args = {"state": ocp.args.StandardRestore(abstract_state)}
        if data_iter is not None:
            args["data"] = grain.checkpoint.CheckpointRestore(data_iter)
        out = self.manager.restore(step, args=ocp.args.Composite(**args))
        return out["state"]

    def restore_latest_good(self, restore_fn) -> tuple[int, Any] | None:
        """Try ``restore_fn(step)`` from the newest step down. A step that fails is reported and
        renamed ``<step>.damaged`` (kept for inspection, out of the way of the re-save)."""
        damaged = []
        found = None
        for step in reversed(self.steps()):
            try:
                found = step, restore_fn(step)
                break
            except IncompatibleCheckpointError:
                raise
            except Exception as err:  # noqa: BLE001 - a damaged step is reported, then skipped
                log.error("checkpoint step %d in %s cannot be restored (%s: %s); trying an "
                          "older one", step, self.directory, type(err).__name__,
                          str(err).splitlines()[0][:300])
                damaged.append(step)
        if found is not None and damaged and jax.process_index() == 0:
            for step in damaged:
                src = self.directory / str(step)
                if src.is_dir():
                    dst = self.directory / f"{step}.damaged"
                    shutil.rmtree(dst, ignore_errors=True)
                    src.rename(dst)
                    log.error("moved damaged checkpoint %s to %s", src, dst.name)
                self.ignored.append(str(step))
        if damaged:
            if jax.process_count() > 1:
                from jax.experimental import multihost_utils
                multihost_utils.sync_global_devices("checkpoint_damaged_moved")
            self.manager.reload()
        return found

    def close(self) -> None:
        self.wait()
        self.manager.close()


def _read_only_notice(record: logging.LogRecord) -> bool:
    """logging filter: drop orbax's notice that a read-only manager's directory is read only."""
    return not record.getMessage().startswith("Given directory is read only")


def restore_raw(workdir: str | Path, step: int | None = None
                ) -> tuple[int, dict, dict, dict | None]:
    """(step, meta, state as nested dicts of numpy arrays, model assets or None for checkpoints
    written without them) of a workdir's latest good checkpoint (or ``step``)."""
    directory = checkpoint_dir(workdir)
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoints in {directory} (train first: python -m sgf_jax.train "
                                f"--workdir {workdir})")
    # read_only with the settings it implies spelled out (orbax warns about each it changes)
    options = ocp.CheckpointManagerOptions(read_only=True, create=False, save_interval_steps=0)
    # Handlers up front (the grain state is never read here), and numpy restore_args: a restore
    # without them looks for the saving run's devices (fails for a checkpoint written by several
    # processes when read by one).
    handlers = {**_handlers(), "state": ocp.PyTreeCheckpointHandler(),
                "assets": ocp.PyTreeCheckpointHandler()}
    absl_log = logging.getLogger("absl")
    absl_log.addFilter(_read_only_notice)
    try:
        manager = ocp.CheckpointManager(directory, options=options, item_names=ITEMS,
                                        item_handlers=handlers)
    finally:
        absl_log.removeFilter(_read_only_notice)
    with manager:
        finished = sorted(manager.all_steps())
        if not finished:
            raise FileNotFoundError(f"{directory} holds no finished checkpoint")
        if step is not None and step not in finished:
            raise FileNotFoundError(f"{directory}: no finished checkpoint at step {step} (the "
                                    f"finished ones: {', '.join(map(str, finished))})")
        steps = finished if step is None else [step]
        errors = []
        for s in reversed(steps):
            try:
                meta = manager.restore(s, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
                item_meta = manager.item_metadata(s)
                args = {"state": ocp.args.PyTreeRestore(
                    restore_args=jax.tree.map(_numpy_restore_arg, item_meta["state"]))}
                has_assets = (directory / str(s) / "assets").is_dir()
                if has_assets:
                    args["assets"] = ocp.args.PyTreeRestore(
                        restore_args=jax.tree.map(_numpy_restore_arg, item_meta["assets"]))
                with warnings.catch_warnings():
                    # Restoring to numpy places nothing on devices, so no topology can mismatch;
                    # orbax (with jax >= 0.11) still warns that no sharding was given.
                    warnings.filterwarnings("ignore", message="Sharding info not provided")
                    out = manager.restore(s, args=ocp.args.Composite(**args))
                assets = ({k: np.asarray(v) for k, v in out["assets"].items()} if has_assets
                          else None)
                return s, dict(meta), out["state"], assets
            except Exception as err:  # noqa: BLE001
                errors.append(f"step {s}: {type(err).__name__}: {err}")
        raise RuntimeError(f"no checkpoint in {directory} could be restored: " + "; ".join(errors))


def _numpy_restore_arg(leaf_meta: Any) -> ocp.RestoreArgs:
    return ocp.RestoreArgs(restore_type=np.ndarray)


def restore_for_inference(workdir: str | Path, step: int | None = None
                          ) -> tuple[ml_collections.ConfigDict, dict]:
    """The run's config and model variables ``{'params', 'batch_stats'}`` (numpy arrays) from the
    latest good checkpoint of ``workdir`` (or ``step``). Works on any device count."""
    config, variables, _ = restore_model(workdir, step)
    return config, variables


def restore_model(workdir: str | Path, step: int | None = None
                  ) -> tuple[ml_collections.ConfigDict, dict, dict | None]:
    """restore_for_inference's (config, variables) and the model assets saved with the checkpoint
    (None for checkpoints written before assets were saved)."""
    _, meta, state, assets = restore_raw(workdir, step)
    from sgf_jax import config as config_lib
    config = config_lib.from_saved(meta["config"], f"the config in {workdir}'s checkpoint")
    variables = {"params": state["params"], "batch_stats": state.get("batch_stats", {})}
    return config, variables, assets


def is_step_dir(name: str) -> bool:
    return re.fullmatch(r"\d+", name) is not None
