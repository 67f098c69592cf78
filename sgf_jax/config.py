"""Config files, variants, dotted overrides and typed views (STYLE 2, 3).

A config is a Python file under ``configs/`` with ``get_config(variant: str) -> ConfigDict``,
named as ``configs/FILE.py[:variant]``. Overrides ``--config.a.b=VALUE`` are parsed with the type of
the existing field; an unknown key is an error that lists the valid ones (the ConfigDict is locked).
Modules never see a ConfigDict: ``view(Cls, section)`` turns one section into the frozen
dataclass a module takes. Durations are in steps; ``durations(config)`` is the one place that
converts (epochs -> steps) and checks them.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib.util
import logging
import math
import sys
import typing
from pathlib import Path
from typing import Any, Sequence

import ml_collections

ConfigDict = ml_collections.ConfigDict
log = logging.getLogger("sgf_jax.config")

REPO_CONFIGS = Path(__file__).resolve().parent.parent / "configs"
DEFAULT_CONFIG = "configs/synth.py:tiny"


class ConfigError(ValueError):
    """A bad config file, variant, override or section (the message names it)."""


# ----------------------------------------------------------------------------- loading

def _resolve_path(path: str) -> Path:
    p = Path(path)
    if p.is_file():
        return p.resolve()
    if not p.is_absolute():
        for cand in (REPO_CONFIGS.parent / p, REPO_CONFIGS / p.name):
            if cand.is_file():
                return cand
    raise ConfigError(f"config file {path!r} not found (looked in {Path.cwd()} and {REPO_CONFIGS})")


def load_config(spec: str = DEFAULT_CONFIG) -> ConfigDict:
    """``'configs/synth.py:tiny'`` -> the locked ConfigDict of that file's ``get_config('tiny')``.

    Without ``:variant`` the file's default variant is used (``get_config()`` with no argument).
    """
    path, _, variant = spec.partition(":")
    file = _resolve_path(path)
    if str(file.parent) not in sys.path:  # configs import their shared `common.py`
        sys.path.insert(0, str(file.parent))
    mod_spec = importlib.util.spec_from_file_location(f"sgf_configs_{file.stem}", file)
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{file} has no get_config(variant) function")
    try:
        config = module.get_config(variant) if variant else module.get_config()
    except (ValueError, KeyError) as err:  # an unknown variant or ablation, as the file says it
        msg = str(err).strip("'\"")
        raise ConfigError(msg if path in msg or file.name in msg else f"{path}: {msg}") from err
    if not isinstance(config, ConfigDict):
        raise ConfigError(f"{file}: get_config must return an ml_collections.ConfigDict")
    config.lock()
    return config


def valid_keys(config: ConfigDict, prefix: str = "") -> list[str]:
    """All dotted leaf keys of a ConfigDict, sorted."""
    keys = []
    for k, v in config.items():
        if isinstance(v, ConfigDict):
            keys += valid_keys(v, f"{prefix}{k}.")
        else:
            keys.append(f"{prefix}{k}")
    return sorted(keys)


def _parse_value(text: str, old: Any, key: str) -> Any:
    """Parse ``text`` with the type of the existing value ``old``."""
    try:
        if isinstance(old, bool):
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError("expected true/false")
        if isinstance(old, int):
            return int(text)
        if isinstance(old, float):
            return float(text)
        if isinstance(old, str):
            return text
        if isinstance(old, (tuple, list)):
            try:
                val = ast.literal_eval(text)
            except (ValueError, SyntaxError):
                val = [s for s in text.split(",") if s]
            if not isinstance(val, (tuple, list)):
                val = [val]
            if old:
                val = [_parse_value(str(v), old[0], key) if not isinstance(v, type(old[0])) else v
                       for v in val]
            return type(old)(val)
        if old is None:  # no type to go by: a Python literal, else the string
            try:
                return ast.literal_eval(text)
            except (ValueError, SyntaxError):
                return text
    except ValueError as err:
        raise ConfigError(
            f"--config.{key}={text!r}: expected {_TYPE_WORDS.get(type(old), type(old).__name__)} like "
            f"the default {old!r} ({err})"
        ) from None
    raise ConfigError(f"--config.{key}: cannot override a field of type {type(old).__name__}")


_TYPE_WORDS = {int: "an integer", float: "a number", bool: "true or false", list: "a list",
               tuple: "a list"}


def set_by_path(config: ConfigDict, key: str, text: str) -> None:
    """Set dotted ``key`` from its string form; unknown keys raise a ConfigError listing valid ones."""
    node = config
    parts = key.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, ConfigDict) or part not in node:
            where = ".".join(parts[:i]) or "<top>"
            choices = valid_keys(node) if isinstance(node, ConfigDict) else []
            raise ConfigError(
                f"unknown config key {key!r} (no {part!r} in {where}); valid keys: "
                + ", ".join(choices)
            )
        if i < len(parts) - 1:
            node = node[part]
    leaf = parts[-1]
    old = node[leaf]
    if isinstance(old, ConfigDict):
        raise ConfigError(f"--config.{key} is a section; set one of: " + ", ".join(valid_keys(old)))
    with node.unlocked():
        node[leaf] = _parse_value(text, old, key)


def apply_overrides(config: ConfigDict, overrides: Sequence[str]) -> ConfigDict:
    """Apply ``['train.pose_steps=100', ...]`` (the ``--config.`` prefix is optional) in place."""
    for item in overrides:
        item = item.removeprefix("--").removeprefix("config.")
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} must look like --config.KEY=VALUE")
        set_by_path(config, key, value)
    return config


def parse_argv(argv: Sequence[str], default_workdir_fn=None) -> tuple[ConfigDict, dict[str, str]]:
    """Split ``--config FILE[:variant]``, ``--config.KEY=VALUE`` and other ``--flag=VALUE`` flags.

    Returns the overridden config and a dict of the remaining flags (without the dashes).
    """
    spec, overrides, flags = DEFAULT_CONFIG, [], {}
    args = list(argv)
    i = 0
    while i < len(args):
        a = args[i]
        if not a.startswith("--"):
            raise ConfigError(f"unexpected argument {a!r} (flags look like --name=value)")
        name, sep, value = a[2:].partition("=")
        if not sep and not name.startswith("config.") and i + 1 < len(args) \
                and not args[i + 1].startswith("--"):
            value, sep = args[i + 1], "="
            i += 1
        if name == "config":
            spec = value
        elif name.startswith("config."):
            if not sep:
                raise ConfigError(f"{a!r} needs a value: --{name}=VALUE")
            overrides.append(f"{name}={value}")
        else:
            flags[name.replace("-", "_")] = value if sep else "true"
        i += 1
    config = apply_overrides(load_config(spec), overrides)
    with config.unlocked():
        if "config_spec" in config:
            config.config_spec = spec
    return config, flags


# ----------------------------------------------------------------------------- saved configs

def from_saved(saved: dict | ConfigDict, source: str = "the saved config") -> ConfigDict:
    """A run's saved config (WORKDIR/config.json, a checkpoint's meta) laid over the current
    defaults of the config it was made from (its ``config_spec``; the shared defaults of
    ``configs/common.py`` where that file is gone or the config has none).

    So a run written before a key existed reads that key as its default (a new key's default keeps
    the old behaviour), and a key the current code no longer has is dropped with a warning instead
    of failing a typed view. Every saved value wins; the result is unlocked.
    """
    if isinstance(saved, ConfigDict):
        saved = saved.to_dict()
    if not isinstance(saved, dict):
        raise ValueError(f"{source}: expected a JSON object of config sections, got "
                         f"{type(saved).__name__}")
    saved = dict(saved)
    spec = saved.get("config_spec") or ""
    try:
        defaults = load_config(spec).to_dict() if spec else None
    except Exception as err:  # noqa: BLE001 - any failure of that file: fall back, say why
        log.warning("%s was made from %r, which does not load now (%s): filling keys it lacks "
                    "from configs/common.py's defaults", source, spec, err)
        defaults = None
    if defaults is None:
        try:
            defaults = _common_defaults()
        except OSError as err:  # no configs/ beside the package (not a source checkout)
            log.warning("%s: no current defaults to read it over (%s): using it as saved", source, err)
            return ConfigDict(saved)
    added, dropped = [], []
    merged = _lay_over(defaults, saved, "", added, dropped)
    said = (tuple(added), tuple(dropped))
    if said not in _REPORTED:  # once per process: a run's config.json and its checkpoint agree
        _REPORTED.add(said)
        if added:
            log.info("%s lacks %s (added to sgf_jax since): using the defaults", source,
                     ", ".join(added))
        if dropped:
            log.warning("%s has setting(s) this sgf_jax does not know, ignored: %s", source,
                        ", ".join(dropped))
    return ConfigDict(merged)


_REPORTED: set[tuple[tuple[str, ...], tuple[str, ...]]] = set()


def _common_defaults() -> dict:
    file = REPO_CONFIGS / "common.py"
    mod_spec = importlib.util.spec_from_file_location("sgf_configs_common_defaults", file)
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    return module.base().to_dict()


def _lay_over(defaults: dict, saved: dict, prefix: str, added: list, dropped: list) -> dict:
    out = {}
    for key, default in defaults.items():
        if key not in saved:
            added.append(prefix + key)
            out[key] = default
        elif isinstance(default, dict) and isinstance(saved[key], dict):
            out[key] = _lay_over(default, saved[key], f"{prefix}{key}.", added, dropped)
        elif isinstance(default, tuple) and isinstance(saved[key], list):  # JSON has no tuples
            out[key] = tuple(saved[key])
        else:
            out[key] = saved[key]
    dropped += [prefix + k for k in saved if k not in defaults]
    return out


# ----------------------------------------------------------------------------- typed views

def view(cls: type, section: ConfigDict | dict, **extra: Any):
    """Build frozen dataclass ``cls`` from a config section: keys must be fields of ``cls``.

    ``extra`` supplies fields the section does not hold (e.g. a grid size shared with data).
    Lists become tuples; missing fields keep the dataclass default.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    hints = typing.get_type_hints(cls) if cls.__module__ in sys.modules else {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = dict(section.items()) if section is not None else {}
    values.update(extra)
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(
            f"{cls.__name__}: unknown setting(s) {unknown}; valid: {sorted(fields)}")
    kwargs = {}
    for k, v in values.items():
        if isinstance(v, ConfigDict):
            sub = hints.get(k)
            v = view(sub, v) if dataclasses.is_dataclass(sub) else v.to_dict()
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[k] = v
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as err:  # the dataclass's own checks (its message names the field)
        raise ConfigError(str(err)) from err


# ----------------------------------------------------------------------------- durations

@dataclasses.dataclass(frozen=True)
class Durations:
    """Every duration of a run, in optimizer steps.

    ``stages``: ((stage name, number of steps), ...) in order; global steps count across stages.
    """

    stages: tuple[tuple[str, int], ...]
    log_every: int
    checkpoint_every: int
    eval_every: int = 0  # validate every N global steps during training too (0: at the end only)

    @property
    def total(self) -> int:
        return sum(n for _, n in self.stages)

    def stage_at(self, step: int) -> tuple[str, int, int]:
        """(stage, first global step, end global step) of the stage that runs global ``step``."""
        start = 0
        for name, n in self.stages:
            if step < start + n:
                return name, start, start + n
            start += n
        name, n = self.stages[-1]
        return name, start - n, start


def _steps(value: float, steps_per_epoch: float, unit: str, key: str) -> int:
    if unit == "steps":
        return int(value)
    if unit == "epochs":
        return max(1, round(value * steps_per_epoch))
    raise ConfigError(f"train.duration_unit must be 'steps' or 'epochs', got {unit!r}")


def durations(config: ConfigDict) -> Durations:
    """The one place durations are converted: ``train.{pose,shape}_steps`` in ``train.duration_unit``."""
    t = config.train
    if config.data.batch_size <= 0:
        raise ConfigError(f"data.batch_size must be > 0, got {config.data.batch_size}")
    steps_per_epoch = max(1.0, config.data.num_train / config.data.batch_size)
    unit = t.get("duration_unit", "steps")
    stages = []
    for name in t.stages:
        if name not in ("pose", "shape"):
            raise ConfigError(f"train.stages: unknown stage {name!r} (valid: 'pose', 'shape')")
        n = _steps(t[f"{name}_steps"], steps_per_epoch, unit, f"train.{name}_steps")
        if n <= 0:
            raise ConfigError(f"train.{name}_steps must be > 0 when stage {name!r} is listed")
        stages.append((name, n))
    if not stages:
        raise ConfigError("train.stages is empty: list 'pose' and/or 'shape'")
    for key in ("log_every", "checkpoint_every"):
        if t[key] <= 0:
            raise ConfigError(f"train.{key} must be > 0 steps, got {t[key]}")
    eval_every = t.get("eval_every", 0)  # .get: a saved config used as saved (no configs/)
    if eval_every < 0:
        raise ConfigError(f"train.eval_every must be >= 0 (0: validate at the end only), got "
                          f"{eval_every}")
    eval_every = _steps(eval_every, steps_per_epoch, unit, "train.eval_every") if eval_every else 0
    return Durations(tuple(stages), int(t.log_every), int(t.checkpoint_every), eval_every)


def count(least: int):
    """argparse type of the commands' integer flags: an integer >= ``least`` (otherwise a usage
    error naming the flag)."""
    def parse_count(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if n < least:
            raise argparse.ArgumentTypeError(f"expected an integer >= {least}, got {n}")
        return n
    return parse_count


def positive_number(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (x > 0 and math.isfinite(x)):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return x
