"""The pure, module-level train step (STYLE 4) and the evaluation step.

``train_step`` is jitted once per stage by ``compile_train_step`` (the stage changes which
modules are trained, hence the optimizer state's structure) with the state donated.
A step whose loss or gradients are not finite leaves the state unchanged and reports
``finite = 0`` so the loop can stop with the last good state.

Gradient accumulation (``accumulate`` = k > 1, train.accumulate): the global batch is taken as k
micro-batches, one after another in a ``lax.scan``, so the step holds one micro-batch's
activations; the optimizer applies the mean of their gradients once. Micro-batch j is rows j,
j + k, j + 2k, ... of the batch, so every device's rows of the 'data'-sharded batch stay on it.
The loss and metrics are the micro-batches' means (equal to the batch's where every example
counts alike; a masked term, e.g. frames without a valid hand, averages each micro-batch over its
own valid examples); BatchNorm normalises each micro-batch by its own statistics and updates its
running averages after each, as k smaller steps would; dropout draws micro-batch j from the
step's key folded with j.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax import lax

from sgf_jax.training.sharding import Sharding
from sgf_jax.training.state import TrainState, split_params


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(g.astype(jnp.float32))) for g in jax.tree.leaves(tree)))


def _micro_batches(batch: dict, k: int) -> dict:
    """(B, ...) leaves -> (B / k, k, ...): [:, j] is micro-batch j, rows j, j + k, ... (a reshape
    that keeps each device's block of a 'data'-sharded batch on that device)."""
    return jax.tree.map(lambda x: x.reshape((x.shape[0] // k, k) + x.shape[1:]), batch)


def _accumulated(grad_fn, trainable, batch_stats, batch: dict, rng, k: int):
    """grad_fn over k micro-batches in turn -> ((mean loss, (mean metrics, batch_stats after the
    last)), mean gradients); one micro-batch's activations live at a time."""
    micro = _micro_batches(batch, k)

    def body(carry, j):
        grad_sum, stats = carry
        part = jax.tree.map(lambda x: lax.dynamic_index_in_dim(x, j, axis=1, keepdims=False), micro)
        (loss, (metrics, stats)), grads = grad_fn(trainable, stats, part, jax.random.fold_in(rng, j))
        return (jax.tree.map(jnp.add, grad_sum, grads), stats), (loss, metrics)

    zeros = jax.tree.map(jnp.zeros_like, trainable)
    (grad_sum, stats), (losses, metrics) = lax.scan(body, (zeros, batch_stats), jnp.arange(k))
    mean = lambda t: jax.tree.map(lambda x: jnp.mean(x, axis=0), t)  # noqa: E731
    return (jnp.mean(losses), (mean(metrics), stats)), jax.tree.map(lambda g: g / k, grad_sum)


def train_step(state: TrainState, batch: dict, *, task: Any, tx: optax.GradientTransformation,
               stage: str, accumulate: int = 1) -> tuple[TrainState, dict]:
    """One optimizer step of ``stage`` on a global batch -> (new state, scalar metrics);
    ``accumulate`` > 1: the batch's gradient as that many micro-batches (module docstring)."""
    rng, step_rng = jax.random.split(state.rng)
    trainable, frozen = split_params(state.params, task.trained_modules(stage))

    def loss_fn(tp, batch_stats, part, key):
        variables = {"params": {**frozen, **tp}, "batch_stats": batch_stats}
        return task.loss(variables, part, key, stage)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    if accumulate > 1:
        (loss, (metrics, new_stats)), grads = _accumulated(grad_fn, trainable, state.batch_stats,
                                                           batch, step_rng, accumulate)
    else:
        (loss, (metrics, new_stats)), grads = grad_fn(trainable, state.batch_stats, batch, step_rng)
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
                       sharding: Sharding, state: TrainState, batch: dict, accumulate: int = 1):
    """``train_step`` jitted with replicated state, 'data'-sharded batch and the state donated;
    ``accumulate`` micro-batches per step (the batch a multiple of it)."""
    size = len(jax.tree.leaves(batch)[0])
    if accumulate < 1 or size % accumulate:
        raise ValueError(f"accumulate={accumulate}: expected a positive divisor of the batch "
                         f"({size})")
    state_sh = sharding.state_shardings(state)
    return jax.jit(functools.partial(train_step, task=task, tx=tx, stage=stage,
                                     accumulate=accumulate),
                   in_shardings=(state_sh, sharding.batch_shardings(batch)),
                   out_shardings=(state_sh, sharding.replicated), donate_argnums=0)


def compile_eval_step(task: Any, sharding: Sharding, variables: dict, batch: dict):
    return jax.jit(functools.partial(eval_step, task=task),
                   in_shardings=(sharding.state_shardings(variables),
                                 sharding.batch_shardings(batch)),
                   out_shardings=sharding.batch)
