"""The pure, module-level train step (STYLE 4) and the evaluation step.

``train_step`` is jitted once per stage by ``compile_train_step`` (the stage changes which
modules are trained, hence the optimizer state's structure) with the state donated.
A step whose loss or gradients are not finite leaves the state unchanged and reports
``finite = 0`` so the loop can stop with the last good state.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax

from sgf_jax.training.sharding import Sharding
from sgf_jax.training.state import TrainState, split_params


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(g.astype(jnp.float32))) for g in jax.tree.leaves(tree)))


def train_step(state: TrainState, batch: dict, *, task: Any, tx: optax.GradientTransformation,
               stage: str) -> tuple[TrainState, dict]:
    """One optimizer step of ``stage`` on a global batch -> (new state, scalar metrics)."""
    rng, step_rng = jax.random.split(state.rng)
    trainable, frozen = split_params(state.params, task.trained_modules(stage))

    def loss_fn(tp):
        variables = {"params": {**frozen, **tp}, "batch_stats": state.batch_stats}
        return task.loss(variables, batch, step_rng, stage)

    (loss, (metrics, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
    updates, new_opt = tx.update(grads, state.opt_state, trainable)
    new_trainable = optax.apply_updates(trainable, updates)
    grad_norm = _global_norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)

    def keep_if_finite(new, old):
        return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)

    new_state = TrainState(
        step=state.step + 1,
        params=keep_if_finite({**state.params, **new_trainable}, state.params),
        batch_stats=keep_if_finite(new_stats, state.batch_stats),
        opt_state=keep_if_finite(new_opt, state.opt_state),
        rng=rng)
    metrics = {**metrics, "loss": loss, "grad_norm": grad_norm,
               "finite": finite.astype(jnp.int32)}
    return new_state, metrics


def eval_step(variables: dict, batch: dict, *, task: Any) -> dict:
    """Per-example evaluation metrics (eval-mode BatchNorm), each (B,)."""
    return task.evaluate(variables, batch)


def compile_train_step(task: Any, tx: optax.GradientTransformation, stage: str,
                       sharding: Sharding, state: TrainState, batch: dict):
    """``train_step`` jitted with replicated state, 'data'-sharded batch and the state donated."""
    state_sh = sharding.state_shardings(state)
    return jax.jit(functools.partial(train_step, task=task, tx=tx, stage=stage),
                   in_shardings=(state_sh, sharding.batch_shardings(batch)),
                   out_shardings=(state_sh, sharding.replicated), donate_argnums=0)


def compile_eval_step(task: Any, sharding: Sharding, variables: dict, batch: dict):
    return jax.jit(functools.partial(eval_step, task=task),
                   in_shardings=(sharding.state_shardings(variables),
                                 sharding.batch_shardings(batch)),
                   out_shardings=sharding.batch)
