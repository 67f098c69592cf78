"""``python -m sgf_jax.train [--config configs/FILE.py[:variant]] [--config.KEY=VALUE ...]
[--workdir DIR] [--coordinator HOST:PORT --num_processes N --process_id I] [--cpu_collectives gloo]
[--shutdown_timeout 60]``

Parses flags and calls ``sgf_jax.training.loop.train_and_evaluate(config, workdir)``. Without
arguments: the synthetic tiny config (configs/synth.py:tiny) in ./workdir/synth_tiny. A workdir
holding checkpoints resumes by itself. Several hosts: jax.distributed starts from the explicit
flags, or by itself under SLURM (see launch/); a process that stops on an error the others do not
meet (a file only process 0 writes, a bad file in its shard) waits --shutdown_timeout seconds for them,
then jax's runtime stops them (sharding.SHUTDOWN_TIMEOUT_S). On Linux with glibc >= 2.35 the process first
restarts itself (same pid and arguments) with glibc's transparent-huge-page tunable, which spares
XLA:CPU's per-step buffers most of their page faults (sgf_jax/runtime.py; SGF_JAX_THP=0: not).
"""

from __future__ import annotations

import sys


def default_workdir(spec: str) -> str:
    """'configs/synth.py:tiny' -> './workdir/synth_tiny'."""
    path, _, variant = spec.partition(":")
    stem = path.rsplit("/", 1)[-1].removesuffix(".py")
    return f"./workdir/{stem}_{variant.replace(',', '_')}" if variant else f"./workdir/{stem}"


def main(argv: list[str] | None = None) -> int:
    from sgf_jax import config as config_lib
    from sgf_jax.io import DataFileError, UnsafePickleError, is_disk_full
    from sgf_jax.training import checkpointing, loop, sharding

    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    loop.setup_logging()
    try:
        config, flags = config_lib.parse_argv(argv)
    except config_lib.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    known = {"workdir", "coordinator", "num_processes", "process_id", "cpu_collectives",
             "shutdown_timeout"}
    unknown = sorted(set(flags) - known)
    if unknown:
        print(f"error: unknown flag(s) {unknown}; valid: --config, --config.KEY=VALUE, "
              + ", ".join(f"--{k}" for k in sorted(known)), file=sys.stderr)
        return 2
    numbers = {}
    for name, default in (("num_processes", 0), ("process_id", -1),
                          ("shutdown_timeout", sharding.SHUTDOWN_TIMEOUT_S)):
        try:
            numbers[name] = int(flags.get(name, default))
        except ValueError:
            print(f"error: --{name} must be an integer, got {flags[name]!r}", file=sys.stderr)
            return 2
    try:
        sharding.initialize_distributed(flags.get("coordinator", ""), numbers["num_processes"],
                                        numbers["process_id"], flags.get("cpu_collectives", ""),
                                        numbers["shutdown_timeout"])
    except ValueError as err:  # a multi-host flag out of range or misspelt: named, nothing started
        print(f"error: {err}", file=sys.stderr)
        return 2
    workdir = flags.get("workdir") or default_workdir(config.config_spec or config_lib.DEFAULT_CONFIG)
    try:
        result = loop.train_and_evaluate(config, workdir)
    except (config_lib.ConfigError, FileNotFoundError, DataFileError, UnsafePickleError,
            loop.WorkdirInUseError) as err:
        # a setting that does not build (stages, sections), a missing, corrupt or refused dataset
        # or MANO file, a workdir another run trains in: one line naming it, as for the flags
        # above; other errors keep their traceback
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (loop.NonFiniteLossError, checkpointing.CheckpointWriteError) as err:
        print(f"error: {err}", file=sys.stderr)  # the run's last good checkpoint is kept
        return 1
    except OSError as err:
        if not is_disk_full(err):
            raise
        steps = checkpointing.complete_steps(checkpointing.checkpoint_dir(workdir))
        then = f"resumes from step {steps[-1]}" if steps else "starts afresh (no checkpoint yet)"
        print(f"error: writing in {workdir} ({err.filename or 'a file'}): {err.strerror}. Free "
              f"space there, then the same command {then}", file=sys.stderr)
        return 1
    return 0 if result["status"] in ("done", "preempted") else 1


if __name__ == "__main__":
    from sgf_jax import runtime

    runtime.reexec_with_thp()  # glibc's transparent huge pages: fewer page faults (runtime.py)
    sys.exit(main())
