"""``train_and_evaluate(config, workdir)``: both stages, resumable, sharded, observable.

The loop asks a *task* (``sgf_jax.training.task``) for the model-specific parts: variables
init, the stage loss, per-example validation errors, data iterators and the picture. Everything
else lives here: mesh, TrainState, optimizer per stage, checkpoint / resume, signal handling,
NaN stop, progress lines, metrics.jsonl, final validation.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import logging
import os
import signal
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sgf_jax import config as config_lib, runtime
from sgf_jax.io.files import is_disk_full, unwritable_folder, write_text_atomic
from sgf_jax.training import checkpointing, optim, sharding as sharding_lib, step as step_lib
from sgf_jax.training.metrics import MetricsWriter
from sgf_jax.training.state import TrainState, create_state, parameter_overview, split_params

log = logging.getLogger("sgf_jax.train")


class NonFiniteLossError(RuntimeError):
    """The loss or gradients became NaN/inf; the message names the step and the last checkpoint."""


@contextlib.contextmanager
def _closing(it):
    """Close ``it`` (if it can be closed) when the block ends, however it ends."""
    try:
        yield it
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()


class _TrainStream:
    """This process's training data iterator and the number of its stream (pipeline.stream_seed):
    0 is the run's own; a resume that cannot take up the saved data position and restarts the
    stream (train.on_data_mismatch=restart) at step s draws stream s, another order and other
    augmentations, rather than the run's first examples again. Each checkpoint's meta records the
    number ('data_stream'), so a later resume opens the same stream to take up its position."""

    def __init__(self, task, local_bs: int):
        self._open = functools.partial(task.train_iterator, local_bs, jax.process_index(),
                                       jax.process_count())
        self._task = type(task).__name__
        self.number, self.it = 0, self._open()

    def open(self, number: int):
        """The iterator of stream ``number`` at its beginning (this one when it is that stream)."""
        if number != self.number:
            params = inspect.signature(self._open).parameters
            if "stream" not in params and not any(p.kind is p.VAR_KEYWORD for p in params.values()):
                raise TypeError(f"{self._task}.train_iterator takes no stream= argument: a task "
                                f"must take it to restart its data stream (train.on_data_mismatch"
                                f"=restart) or resume a restarted one (stream {number}; the task "
                                f"protocol: sgf_jax/training/task.py)")
            self.close()
            self.number, self.it = number, self._open(stream=number)
        return self.it

    def close(self) -> None:
        close = getattr(self.it, "close", None)
        if close is not None:
            close()


class WorkdirInUseError(RuntimeError):
    """Another live training process holds the workdir (the same run launched twice)."""


def check_workdir(workdir: Path) -> None:
    """ConfigError naming the workdir when it could not be made or written
    (io.files.unwritable_folder)."""
    why = unwritable_folder(workdir)
    if why:
        raise config_lib.ConfigError(f"workdir {workdir}: {why}")


@contextlib.contextmanager
def _workdir_lock(workdir: Path, is_main: bool):
    """An exclusive flock on WORKDIR/.lock, held by process 0 for the run, so a second run in
    the same workdir stops before it touches the checkpoints (its CheckpointManager would delete
    the first run's unfinished saves, and both would write the same steps). The kernel releases it
    when the process ends, however it ends: a killed or preempted run leaves no stale lock. On a
    filesystem without flock (some Lustre mounts) it warns and goes on unlocked."""
    import fcntl
    import socket

    fd, ok, holder = None, True, "its process id and host were not recorded"
    if is_main:
        fd = os.open(workdir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            ok, holder = False, os.pread(fd, 200, 0).decode(errors="replace").strip() or holder
            os.close(fd)
            fd = None
        except OSError as err:  # ENOLCK / EOPNOTSUPP: no file locks on this filesystem
            log.warning("%s: file locks unavailable (%s); nothing stops a second run in this "
                        "workdir", workdir, err)
        else:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    if jax.process_count() > 1:  # every process stops if process 0 found the workdir in use
        from jax.experimental import multihost_utils
        ok = bool(multihost_utils.broadcast_one_to_all(np.int32(ok)))
    if not ok:
        raise WorkdirInUseError(f"{workdir} is in use by another training run ({holder}): wait "
                                f"for it to end, or train in another --workdir")
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock


class _StopFlag:
    """SIGTERM / SIGINT -> save a checkpoint at the next step boundary and return."""

    def __init__(self):
        self.signum = 0
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handlers
                pass
        return self

    def _handle(self, signum, frame):
        if self.signum and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C stops at once
        self.signum = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def requested(self) -> bool:
        flag = np.asarray([self.signum != 0], np.int32)
        if jax.process_count() > 1:  # any process signalled -> all stop at the same step
            from jax.experimental import multihost_utils
            flag = multihost_utils.process_allgather(flag)
        return bool(np.any(flag))


def setup_logging(level: int = logging.INFO) -> None:
    """Our progress lines on stdout; orbax / absl chatter only from WARNING up."""
    runtime.setup_logging(level)


def _fmt_time(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def _abstract_state(task, tx, trained, variables_shape, sharding) -> TrainState:
    """ShapeDtypeStructs (with replicated shardings) of a TrainState for restoring."""
    shapes = jax.eval_shape(lambda v: create_state(v, tx, trained, jax.random.PRNGKey(0)),
                            variables_shape)
    repl = sharding.replicated
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=repl), shapes)


def _init_from(variables: dict, source_workdir: str, modules: tuple[str, ...]
               ) -> tuple[dict, tuple[str, ...]]:
    """Replace top-level ``modules`` (all shared ones when empty) by another run's checkpoint;
    -> (variables, the modules replaced)."""
    _, src = checkpointing.restore_for_inference(source_workdir)
    names = modules or tuple(k for k in variables["params"] if k in src["params"])
    if not names:
        raise config_lib.ConfigError(
            f"train.init_from={source_workdir!r} shares no module with this model "
            f"({sorted(variables['params'])} vs {sorted(src['params'])})")
    out = {"params": dict(variables["params"]), "batch_stats": dict(variables["batch_stats"])}
    for name in names:
        for coll in ("params", "batch_stats"):
            if name not in variables[coll]:
                continue
            if name not in src[coll]:
                raise config_lib.ConfigError(
                    f"train.init_from: {source_workdir} has no {coll}/{name}")
            want = jax.tree.map(lambda x: (x.shape, str(x.dtype)), variables[coll][name])
            got = jax.tree.map(lambda x: (x.shape, str(x.dtype)), src[coll][name])
            if want != got:
                raise config_lib.ConfigError(
                    f"train.init_from: {coll}/{name} in {source_workdir} has other shapes than "
                    f"this config's model (different sizes?)")
            out[coll][name] = jax.tree.map(jnp.asarray, src[coll][name])
    log.info("initialised %s from %s", ", ".join(names), source_workdir)
    return out, names


def _summary(acc: dict[str, list[float]]) -> dict[str, float]:
    return {k: float(np.mean(v)) for k, v in acc.items() if v}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path, *, task: Any = None
                       ) -> dict[str, Any]:
    """Train every stage of ``config.train.stages`` in ``workdir`` (resuming from its latest
    checkpoint if any), then validate. Returns the final metrics dict ('status' says how it ended:
    'done' or 'preempted'). Raises NonFiniteLossError on a NaN/inf loss, WorkdirInUseError when
    another run holds the workdir, and ConfigError (a workdir that cannot be written included) /
    FileNotFoundError before writing anything."""
    workdir = Path(workdir)
    runtime.enable_compilation_cache(config.train.compilation_cache)
    jax.config.update("jax_default_prng_impl", config.prng_impl)
    is_main = jax.process_index() == 0
    dur = config_lib.durations(config)
    sharding = sharding_lib.Sharding.create()
    local_bs = sharding.check_batch_size(config.data.batch_size)
    accumulate = config.train.accumulate
    if accumulate < 1:
        raise config_lib.ConfigError(f"train.accumulate={accumulate}: expected the number of "
                                     f"micro-batches per step, 1 or more")
    if config.data.batch_size % (accumulate * sharding.num_devices):
        raise config_lib.ConfigError(
            f"train.accumulate={accumulate}: data.batch_size={config.data.batch_size} must be a "
            f"multiple of train.accumulate times the {sharding.num_devices} device(s) of the mesh "
            f"(the step's micro-batches of data.batch_size / train.accumulate are split over them)")
    if config.eval.num_batches > 0:  # now, not after training
        sharding.check_batch_size(config.eval.batch_size, "eval.batch_size")
    if is_main:
        check_workdir(workdir)  # now, not after the data and models are built
    if task is None:
        from sgf_jax.training.task import build_task  # the real models, imported lazily
        task = build_task(config)
    val_frames = len(getattr(task, "val_source", ()))  # validation is one pass over the split
    if config.eval.num_batches > 0 and 0 < val_frames < config.eval.batch_size:
        raise config_lib.ConfigError(
            f"split {config.data.val_split!r}: {val_frames} frames, fewer than one validation "
            f"batch (eval.batch_size={config.eval.batch_size}; or eval.num_batches=0)")
    if config.train.on_data_mismatch not in ("stop", "restart"):
        raise config_lib.ConfigError(f"train.on_data_mismatch={config.train.on_data_mismatch!r}: "
                                     f"expected 'stop' or 'restart'")
    optim_cfg = config_lib.view(optim.OptimConfig, config.optim)
    if is_main:
        try:
            workdir.mkdir(parents=True, exist_ok=True)
        except OSError as err:  # a full disk has its own message (train.py)
            if is_disk_full(err):
                raise
            raise config_lib.ConfigError(f"workdir {workdir}: cannot make it ({err.strerror})") from None
    with _workdir_lock(workdir, is_main):  # before the Checkpointer clears unfinished saves
        result = _train(config, workdir, task, dur, sharding, local_bs, optim_cfg, is_main)
    sharding_lib.end_together("sgf_jax: train_and_evaluate done")  # after process 0's last writes
    return result


def _train(config, workdir: Path, task, dur: config_lib.Durations, sharding, local_bs: int,
           optim_cfg, is_main: bool) -> dict[str, Any]:
    """train_and_evaluate after its checks, holding the workdir's lock."""
    writer = MetricsWriter(workdir, enabled=is_main)
    ckpt = checkpointing.Checkpointer(workdir, keep=config.train.keep_checkpoints,
                                      async_save=config.train.async_checkpoint)
    k = config.train.accumulate
    log.info("devices: %d x %s over %d process(es); global batch %d (%d per process)%s",
             jax.device_count(), jax.devices()[0].platform, jax.process_count(),
             config.data.batch_size, local_bs,
             f" in {k} micro-batches of {config.data.batch_size // k}" if k > 1 else "")

    stream = _TrainStream(task, local_bs)
    example = sharding.global_batch(task.example_batch(local_bs))
    rng = jax.random.PRNGKey(config.seed)
    init_rng, state_rng = jax.random.split(rng)

    init = jax.jit(task.init, out_shardings=sharding.replicated)

    def optimizer_for(stage_name: str):
        _, first, end = next(s for s in _stage_spans(dur) if s[0] == stage_name)
        return optim.make_optimizer(optim_cfg, end - first)

    # ---- resume, init_from, or fresh
    state, state_stage = None, None
    latest = ckpt.latest_step()
    if latest is not None:
        variables_shape = jax.eval_shape(task.init, init_rng, example)

        def restore(step_no):
            meta = ckpt.read_meta(step_no)
            tx_saved = optimizer_for(meta["stage"])
            abstract = _abstract_state(task, tx_saved, task.trained_modules(meta["stage"]),
                                       variables_shape, sharding)
            ckpt.check_shapes(step_no, {"params": abstract.params, "batch_stats":
                                        abstract.batch_stats, "opt_state": abstract.opt_state})
            data_iter = stream.open(int(meta.get("data_stream", 0)))  # older checkpoints: 0
            differs = ckpt.data_mismatch(step_no, data_iter)
            if differs and config.train.on_data_mismatch != "restart":
                raise checkpointing.IncompatibleCheckpointError(
                    f"checkpoint step {step_no} in {ckpt.directory}: its data position cannot "
                    f"resume this run's data stream ({'; '.join(differs)}). Resume with the "
                    f"run's process count and data settings (its config.json), or add "
                    f"--config.train.on_data_mismatch=restart to restore the model and "
                    f"optimizer of step {step_no} and start a new data stream (another order "
                    f"and augmentation, from the seed and the step)")
            if differs:
                if is_main:
                    log.warning("checkpoint step %d: restoring the model and optimizer only; a "
                                "new data stream starts (number %d: another order and "
                                "augmentation; train.on_data_mismatch=restart: %s)", step_no,
                                step_no, "; ".join(differs))
                stream.open(step_no)
                data_iter = None
            return meta["stage"], ckpt.restore(step_no, abstract, data_iter)
        found = ckpt.restore_latest_good(restore)
        if found is None:
            raise RuntimeError(f"{ckpt.directory} has checkpoints {ckpt.steps()} but none restores; "
                               "move them away to start afresh")
        latest, (state_stage, state) = found
        log.info("resumed from %s step %d (stage %s)", ckpt.directory, latest, state_stage)
    else:
        variables, loaded = init(init_rng, example), ()
        if config.train.init_from:
            variables, loaded = _init_from(variables, config.train.init_from,
                                           tuple(config.train.init_from_modules))
        never = sorted(set(variables["params"]) - set(loaded)
                       - {m for s, _ in dur.stages for m in task.trained_modules(s)})
        if never and is_main:  # e.g. stages=shape without init_from: PoseNet stays random
            log.warning("%s: trained by no stage of train.stages=%s and not loaded by "
                        "train.init_from, so frozen at initialisation (set "
                        "--config.train.init_from=A_RUN_THAT_TRAINED_THEM)", ", ".join(never),
                        ",".join(s for s, _ in dur.stages))
        first_stage = dur.stages[0][0]
        tx0 = optimizer_for(first_stage)
        state = sharding.put_replicated(jax.device_get(
            create_state(jax.device_get(variables), tx0, task.trained_modules(first_stage),
                         jax.device_get(state_rng))))
        state_stage = first_stage
    if is_main:  # a config that builds and fits the workdir's checkpoints (a typo on resume
        # leaves the run's config.json alone)
        write_text_atomic(workdir / "config.json", config.to_json(indent=2))
        log.info("parameters:\n%s", parameter_overview(
            state.params, task.trained_modules(state_stage)))

    step = int(jax.device_get(state.step))
    result: dict[str, Any] = {"status": "done", "step": step}
    val_cache: dict[tuple[str, str], Any] = {}  # validate's compiled step and baseline per stage
    # _closing: the training iterator's worker processes stop (and their prefetched shared-memory
    # batches are released) when training ends, is preempted or fails, not at interpreter exit.
    train_iter = stream.it
    with _StopFlag() as stop, _closing(stream):
        for stage_name, first, end in _stage_spans(dur):
            if step >= end:
                continue
            tx = optimizer_for(stage_name)
            trained = task.trained_modules(stage_name)
            if stage_name != state_stage:  # stage change: new optimizer over the new subset
                trainable, _ = split_params(state.params, trained)
                state = state.replace(opt_state=sharding.put_replicated(
                    jax.device_get(tx.init(jax.device_get(trainable)))))
                state_stage = stage_name
                log.info("stage %s: training %s, frozen %s", stage_name, ", ".join(trained),
                         ", ".join(sorted(set(state.params) - set(trained))) or "-")
            t_compile = time.time()
            step_fn = step_lib.compile_train_step(task, tx, stage_name, sharding, state, example,
                                                  config.train.accumulate)
            acc: dict[str, list[float]] = {}
            t_last, n_last, t_stage = time.time(), step, time.time()
            while step < end:
                batch = sharding.global_batch(next(train_iter))
                state, metrics = step_fn(state, batch)
                metrics = jax.device_get(metrics)
                if not metrics["finite"]:
                    bad = sorted(k for k, v in metrics.items() if not np.all(np.isfinite(v)))
                    good = ckpt.latest_step()
                    ckpt.close()
                    writer.write(step + 1, {"nonfinite": 1, **{k: metrics[k] for k in bad}})
                    writer.close()
                    raise NonFiniteLossError(
                        f"non-finite {', '.join(bad) or 'loss'} at step {step + 1} (stage "
                        f"{stage_name}, loss={metrics['loss']}); run stopped, nothing saved after "
                        f"it; last good checkpoint: "
                        + (f"step {good} in {ckpt.directory}" if good is not None else "none"))
                step += 1
                if step == first + 1:
                    log.info("stage %s: first step (compile + run) took %.1f s", stage_name,
                             time.time() - t_compile)
                    t_last, n_last = time.time(), step
                for k, v in metrics.items():
                    if k != "finite":
                        acc.setdefault(k, []).append(float(v))
                if step % dur.log_every == 0 or step == end:
                    now = time.time()
                    rate = (step - n_last) / max(now - t_last, 1e-9) if step > n_last else 0.0
                    eta = (end - step) / rate if rate > 0 else float("nan")  # this stage
                    summary = _summary(acc)
                    if is_main:
                        shown = " ".join(f"{k}={v:.4g}" for k, v in summary.items()
                                         if k not in ("grad_norm",))
                        log.info("[%s] step %d/%d  %s  %.2f steps/s  stage ETA %s", stage_name,
                                 step, dur.total, shown, rate, _fmt_time(eta) if rate > 0 else "?")
                    writer.write(step, {"stage": stage_name, **summary, "steps_per_s": rate})
                    acc, t_last, n_last = {}, now, step
                stopping = stop.requested()
                if step % dur.checkpoint_every == 0 or step == end or stopping:
                    ckpt.save(step, state, train_iter, {"stage": stage_name, "step": step,
                                                        "data_stream": stream.number,
                                                        "config": config.to_dict()},
                              assets=getattr(task, "model_assets", None))
                if dur.eval_every and step % dur.eval_every == 0 and step < dur.total \
                        and not stopping:  # the last step's validation follows the loop
                    validate(config, task, state, sharding, stage_name, workdir, writer, step,
                             val_cache)
                    t_last, n_last = time.time(), step  # steps/s: training time only
                if stopping:
                    ckpt.close()
                    log.warning("signal %d: saved step %d in %s, exiting; run again to resume",
                                stop.signum, step, ckpt.directory)
                    writer.close()
                    return {"status": "preempted", "step": step}
            log.info("stage %s done in %s", stage_name, _fmt_time(time.time() - t_stage))
    ckpt.close()
    result["step"] = step
    result.update(validate(config, task, state, sharding, state_stage, workdir, writer, step,
                           val_cache))
    writer.close()
    return result


def _stage_spans(dur: config_lib.Durations) -> list[tuple[str, int, int]]:
    spans, start = [], 0
    for name, n in dur.stages:
        spans.append((name, start, start + n))
        start += n
    return spans


def validate(config, task, state: TrainState, sharding, stage: str, workdir: Path,
             writer: MetricsWriter, step: int, cache: dict | None = None) -> dict[str, float]:
    """Per-example errors over ``eval.num_batches`` held-out batches, the mean-prediction
    baseline, a picture; logged and written to metrics.jsonl (split 'val'; val_metrics.json and
    the picture hold the latest). ``cache`` keeps the compiled step and the baseline per stage
    across calls (the periodic validations of one run). Reads no training state but the
    variables: the run's data order and rng are untouched."""
    from jax.experimental import multihost_utils

    if config.eval.num_batches <= 0:
        return {}
    t0 = time.time()
    local_bs = sharding.check_batch_size(config.eval.batch_size, "eval.batch_size")
    val_iter = task.val_iterator(local_bs, jax.process_index(), jax.process_count())
    variables = state.variables
    cache = {} if cache is None else cache
    eval_fn = cache.get(("eval_fn", stage))
    per_example: dict[str, list[np.ndarray]] = {}
    val_batches = []
    first_pred = None
    for _ in range(config.eval.num_batches):  # at most one pass over the split
        try:
            local = next(val_iter)
        except StopIteration:
            local = None
        if jax.process_count() > 1:  # skipped frames can end one process's pass sooner: stop together
            if not np.all(multihost_utils.process_allgather(np.int32(local is not None))):
                break
        if local is None:
            break
        val_batches.append(local)
        batch = sharding.global_batch(local)
        if eval_fn is None:
            eval_fn = cache["eval_fn", stage] = jax.jit(lambda v, b: task.evaluate(v, b, stage),
                                                        out_shardings=sharding.batch)
        out, pred = eval_fn(variables, batch)
        if first_pred is None:  # the picture's prediction: this process's share of batch 1
            first_pred = {k: np.asarray(v.addressable_data(0)) for k, v in pred.items()}
        for k, v in out.items():
            per_example.setdefault(k, []).append(np.asarray(
                multihost_utils.process_allgather(v, tiled=True)))
    if hasattr(val_iter, "close"):
        val_iter.close()
    if not val_batches:
        log.warning("validation after %d steps: the split %r gave no batch (every frame skipped?)",
                    step, config.data.val_split)
        return {}
    results = {k: float(np.mean(np.concatenate(v))) for k, v in per_example.items()}
    n = sum(len(a) for a in next(iter(per_example.values())))  # batches came: every key has some
    if ("baseline", stage) not in cache:  # the same numbers every time: computed once
        cache["baseline", stage] = task.baseline(val_batches, stage)  # this process's examples
    baseline = cache["baseline", stage]
    results.update({f"baseline_{k}": v for k, v in baseline.items() if k in results})
    results["num_examples"] = n
    if jax.process_index() == 0:
        log.info("validation on %d held-out examples (%s) after %d steps, %.1f s:", n,
                 config.eval.split, step, time.time() - t0)
        for k, v in results.items():
            if k.startswith("baseline_") or k == "num_examples":
                continue
            base = results.get(f"baseline_{k}")
            log.info("  %-22s %9.2f%s", k, v,
                     f"   (mean-prediction baseline {base:.2f})" if base is not None else "")
        if val_batches:
            path = task.picture(first_pred, val_batches[0], stage, workdir / "val_prediction.png")
            if path:
                log.info("picture: %s", path)
        write_text_atomic(workdir / "val_metrics.json", json.dumps({"step": step, **results}, indent=2))
    writer.write(step, results, split="val")
    return results
