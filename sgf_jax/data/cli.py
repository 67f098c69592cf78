"""The source flags the data commands share (`python -m sgf_jax.data.prepare`, `... .data.show`).

Either a training config's data, as `python -m sgf_jax.train` builds it (`--config FILE[:variant]`
and `--config.KEY=VALUE` overrides; with neither flag nor --source, the default config), or a
source named directly (`--source NAME`, its constructor arguments `--arg KEY=VALUE`, the cube
`--cube-mm`). A config gives the source, its settings (image size, object sphere level, the
dataset settings: `task.source_kwargs`) and data.cube_mm, so the frames these commands crop or
draw are the ones that config trains on.
"""
from __future__ import annotations

import argparse
import ast
from typing import NamedTuple

from sgf_jax import config as config_lib
from sgf_jax.data import sources


class Chosen(NamedTuple):
    """The source a command line chose: ``config`` is None for --source; ``described`` the
    choice for a record (meta.json); ``kwargs`` the source's constructor arguments (from --arg
    or the config: what the source is, however the config was named)."""
    source: object
    name: str
    cube_mm: float
    config: object
    described: dict
    kwargs: dict


def add_source_arguments(p: argparse.ArgumentParser, what: str, frames_only: bool = False) -> None:
    """--config, --source, --arg and --cube-mm on ``p``; ``what`` ends the --config help;
    ``frames_only``: the command reads frames, so 'shards' is not offered."""
    p.add_argument("--config", default=None, metavar="FILE[:variant]",
                   help=f"{what} (with --config.KEY=VALUE overrides; the default without "
                        f"--source: {config_lib.DEFAULT_CONFIG})")
    names = sorted(set(sources.SOURCES) - ({"shards"} if frames_only else set()) | set(sources.PLUGINS))
    p.add_argument("--source", default=None, help=f"a source instead of a config: "
                                                    f"{names} or a registered plugin")
    p.add_argument("--arg", action="append", default=[], metavar="KEY=VALUE",
                   help="with --source: a source constructor argument (Python literal or string), "
                        "repeatable")
    p.add_argument("--cube-mm", type=config_lib.positive_number, default=None,
                   help="with --source (default 200); a config gives data.cube_mm")


def parse(p: argparse.ArgumentParser, argv) -> argparse.Namespace:
    """``p.parse_args`` that also takes --config.KEY=VALUE (into ``args.overrides``) and refuses
    a source beside a config, and --arg / --cube-mm without --source, as usage errors."""
    args, rest = p.parse_known_args(argv)
    bad = [a for a in rest if not a.startswith("--config.")]
    if bad:
        p.error(f"unrecognized arguments: {' '.join(bad)}")
    args.overrides = rest
    if args.source is not None and (args.config is not None or rest):
        p.error("--source names a source and its --arg settings; --config (and --config.KEY=VALUE) "
                "take them from a training config: give one or the other")
    if args.source is None and (args.arg or args.cube_mm is not None):
        p.error("--arg and --cube-mm go with --source; with a config set --config.data.* "
                "(e.g. --config.data.cube_mm=250)")
    return args


def source_kwargs(pairs) -> dict:
    """['width=320', 'root=/data'] -> {'width': 320, 'root': '/data'} (Python literals, else str)."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise SystemExit(f"--arg {pair!r}: expected KEY=VALUE")
        k, v = pair.split("=", 1)
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


_NOT_FRAMES = ("{what}: prepare reads a frame source (synth, ho3d_v3, dexycb_s1, ...), not crop "
               "records (e.g. --source synth, or --config.data.source=synth)")


def open_source(args: argparse.Namespace, split: str, frames_only: bool = False) -> Chosen:
    """The chosen source of ``split``; a bad config, source, split or folder exits with one line.
    ``frames_only``: a source of crop records (shards) is refused, named as it was chosen."""
    try:
        if args.source is not None:
            name, kwargs, config = args.source, source_kwargs(args.arg), None
            cube_mm = 200.0 if args.cube_mm is None else args.cube_mm
            described = {"source_kwargs": repr(kwargs)}
        else:
            from sgf_jax.training import task
            spec = args.config or config_lib.DEFAULT_CONFIG
            config = config_lib.apply_overrides(config_lib.load_config(spec), args.overrides)
            name = config.data.source
            if frames_only and name == "shards":  # before data.root is looked at
                raise config_lib.ConfigError(_NOT_FRAMES.format(what="data.source=shards"))
            kwargs, cube_mm = task.source_kwargs(config, split), float(config.data.cube_mm)
            described = {"config": spec, "config_overrides": list(args.overrides)}
        source = sources.make_source(name, split, **kwargs)
        if frames_only and getattr(source, "kind", "frame") != "frame":
            raise ValueError(_NOT_FRAMES.format(what=f"--source {name}"))
    except (ValueError, FileNotFoundError) as e:  # ConfigError is a ValueError
        raise SystemExit(f"error: {e}") from None
    return Chosen(source, name, cube_mm, config, described, kwargs)
