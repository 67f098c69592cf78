"""Export a trained model as a self-contained inference artifact (python -m sgf_jax.export).

    python -m sgf_jax.export --workdir W --out DIR [--config FILE[:variant]] [--config.KEY=V ...]
        [--step N] [--platforms cpu,cuda] [--verify-batch N] [--portable-only]

DIR gets manifest.json, function.jax (jax.export, symbolic batch), params.npz and sgf_artifact.py,
a loader that needs only jax + numpy: `import sgf_artifact; m = sgf_artifact.load(DIR)`. Exported
on a CPU where sgf_jax's C++ kernels run, it also gets the CPU program that calls them, their
source and builder: the loader builds them with the system C++ compiler and runs that program on
CPU (as fast as sgf_jax in-process), else the portable one (--portable-only: leave them out).
Without --config the run's own config (saved with its checkpoints) is used.
"""
from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sgf_jax.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="training workdir (its latest checkpoint is exported)")
    p.add_argument("--out", required=True, help="artifact folder to write")
    p.add_argument("--config", help="config FILE[:variant] (default: the workdir's saved config)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the latest good one)")
    p.add_argument("--platforms", default="cpu,cuda", help="lowering platforms, comma-separated")
    p.add_argument("--portable-only", action="store_true",
                   help="no CPU program with the C++ kernels, only the portable one")
    p.add_argument("--verify-batch", type=int, default=0,
                   help="compare the artifact with the in-process model on N validation examples")
    a, rest = p.parse_known_args(argv)
    from sgf_jax.inference.exporter import PLATFORMS
    platforms = tuple(x.strip() for x in a.platforms.split(","))
    if not all(x in PLATFORMS for x in platforms):  # before the checkpoint is read
        print(f"error: --platforms={a.platforms}: expected a comma-separated list of "
              f"{', '.join(PLATFORMS)}", file=sys.stderr)
        return 2

    import flax

    from sgf_jax import runtime
    from sgf_jax.evaluate.runner import resolve_config
    from sgf_jax.inference import export_run

    runtime.setup_logging(stream=sys.stderr, force=False)  # stdout: the manifest summary (JSON)
    try:
        config = resolve_config(a.workdir, a.config, rest, a.step)
        result = export_run.run(config, a.workdir, a.out, a.step, platforms, a.verify_batch,
                                cpu_kernels=not a.portable_only)
    except (OSError, ValueError, RuntimeError) as e:  # a file or folder it cannot read or write
        print(f"error: {e}", file=sys.stderr)
        return 2
    except flax.errors.ScopeParamShapeError as e:  # a --config whose model is not the trained one
        print(f"error: the checkpoint in {a.workdir} does not fit this config's model (a --config "
              f"or override that changes the model?): {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
