"""The optimizer: optax Adam (paper: lr 1e-3), optional warmup + schedule and gradient clipping."""

from __future__ import annotations

import dataclasses

import optax

SCHEDULES = ("constant", "cosine", "step")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """lr: peak learning rate. schedule: 'constant' | 'cosine' | 'step' (x0.1 at 2/3).
    warmup_steps: linear warmup from 0. clip_norm: global-norm clipping, 0 = off.
    b1, b2, eps: Adam. weight_decay: decoupled (AdamW) when > 0."""

    lr: float = 1e-3
    schedule: str = "constant"
    warmup_steps: int = 0
    clip_norm: float = 0.0
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.0

    def __post_init__(self):
        bad = [f"lr={self.lr} (must be > 0)"] if not self.lr > 0 else []
        bad += [f"{k}={getattr(self, k)} (must be >= 0)"
                for k in ("warmup_steps", "clip_norm", "weight_decay") if not getattr(self, k) >= 0]
        bad += [f"{k}={getattr(self, k)} (must be in [0, 1))" for k in ("b1", "b2")
                if not 0 <= getattr(self, k) < 1]
        bad += [f"eps={self.eps} (must be > 0)"] if not self.eps > 0 else []
        if self.schedule not in SCHEDULES:
            bad.append(f"schedule={self.schedule!r} (must be one of {SCHEDULES})")
        if bad:
            raise ValueError("OptimConfig: " + ", ".join(bad))


def learning_rate(cfg: OptimConfig, num_steps: int) -> optax.Schedule:
    """Learning rate per step of one stage (steps counted from the stage start)."""
    decay_steps = max(1, num_steps - cfg.warmup_steps)
    if cfg.schedule == "constant":
        main = optax.constant_schedule(cfg.lr)
    elif cfg.schedule == "cosine":
        main = optax.cosine_decay_schedule(cfg.lr, decay_steps)
    elif cfg.schedule == "step":
        main = optax.piecewise_constant_schedule(cfg.lr, {int(decay_steps * 2 / 3): 0.1})
    else:
        raise ValueError(f"optim.schedule must be 'constant', 'cosine' or 'step', got {cfg.schedule!r}")
    if cfg.warmup_steps <= 0:
        return main
    warm = optax.linear_schedule(0.0, cfg.lr, cfg.warmup_steps)
    return optax.join_schedules([warm, main], [cfg.warmup_steps])


def make_optimizer(cfg: OptimConfig, num_steps: int) -> optax.GradientTransformation:
    """Adam(W) with the schedule of one stage, preceded by clipping when ``clip_norm > 0``."""
    lr = learning_rate(cfg, num_steps)
    if cfg.weight_decay > 0:
        opt = optax.adamw(lr, cfg.b1, cfg.b2, cfg.eps, weight_decay=cfg.weight_decay)
    else:
        opt = optax.adam(lr, cfg.b1, cfg.b2, cfg.eps)
    if cfg.clip_norm > 0:
        return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), opt)
    return opt
