"""The train step's gradient accumulation (train.accumulate): the same update as the whole batch
where the loss is a per-example mean, BatchNorm and dropout per micro-batch, the memory of one."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sgf_jax.training import sharding as sharding_lib, step as step_lib
from sgf_jax.training.state import create_state
from tests.training.standin import StandInTask, make_example, tiny_config


def _batch(n, offset=0):
    examples = [make_example(i + offset) for i in range(n)]
    return {k: jnp.asarray(np.stack([e[k] for e in examples])) for k in ("vox", "target")}


class _Linear(nn.Module):  # no BatchNorm, no dropout: the batch's gradient is the micro-batches' mean
    @nn.compact
    def __call__(self, vox):
        return nn.Dense(3, name="posenet")(vox.reshape(len(vox), -1))


class _LinearTask:
    net = _Linear()

    def trained_modules(self, stage):
        return ("posenet",)

    def loss(self, variables, batch, rng, stage):
        pred = self.net.apply({"params": variables["params"]}, batch["vox"])
        loss = jnp.mean((pred - batch["target"]) ** 2)
        return loss, ({"mse": loss}, variables["batch_stats"])


def _state(task, batch, tx, stage="pose"):
    rng = jax.random.PRNGKey(0)
    if isinstance(task, _LinearTask):
        variables = {"params": task.net.init(rng, batch["vox"])["params"], "batch_stats": {}}
    else:
        variables = task.init(rng, batch)
    return create_state(variables, tx, task.trained_modules(stage), rng)


def _step(task, state, batch, tx, accumulate, stage="pose"):
    return jax.jit(lambda s, b: step_lib.train_step(s, b, task=task, tx=tx, stage=stage,
                                                    accumulate=accumulate))(state, batch)


def test_accumulated_micro_batches_give_the_whole_batch_update():
    task, tx, batch = _LinearTask(), optax.sgd(0.1), _batch(8)
    state = _state(task, batch, tx)
    whole, m1 = _step(task, state, batch, tx, 1)
    for k in (2, 4, 8):
        new, mk = _step(task, state, batch, tx, k)
        np.testing.assert_allclose(mk["loss"], m1["loss"], rtol=1e-6)
        np.testing.assert_allclose(mk["grad_norm"], m1["grad_norm"], rtol=1e-5)
        for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(whole.params)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
        assert int(new.step) == 1 and int(mk["finite"]) == 1


@pytest.mark.parametrize("stage", ["pose", "shape"])  # pose: BatchNorm in training; shape: dropout
def test_each_micro_batch_is_rows_j_j_plus_k_with_its_own_statistics_and_dropout_key(stage):
    """Micro-batch j = rows j, j + k, ...; BatchNorm normalises it by its own statistics and its
    running averages are updated after each in turn; dropout's key is the step's folded with j."""
    # plain SGD: the update is the gradient (Adam's first step divides the conv bias's ~1e-8
    # gradient, zero but for round-off under the BatchNorm, by its own size)
    task, tx, batch, k = StandInTask(tiny_config()), optax.sgd(0.1), _batch(6), 2
    state = _state(task, batch, tx, stage)
    new, metrics = _step(task, state, batch, tx, k, stage)

    step_rng = jax.random.split(state.rng)[1]
    trained = task.trained_modules(stage)
    stats, grads, losses = state.batch_stats, [], []
    for j in range(k):
        part = {key: v[j::k] for key, v in batch.items()}

        def loss_fn(tp):
            params = {**{m: v for m, v in state.params.items() if m not in trained}, **tp}
            return task.loss({"params": params, "batch_stats": stats}, part,
                             jax.random.fold_in(step_rng, j), stage)
        (loss, (_, stats)), g = jax.value_and_grad(loss_fn, has_aux=True)(
            {m: state.params[m] for m in trained})
        grads.append(g)
        losses.append(loss)
    np.testing.assert_allclose(metrics["loss"], np.mean(losses), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(new.batch_stats), jax.tree.leaves(stats)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    mean_grad = jax.tree.map(lambda *g: sum(g) / k, *grads)
    updates, _ = tx.update(mean_grad, state.opt_state, {m: state.params[m] for m in trained})
    want = optax.apply_updates({m: state.params[m] for m in trained}, updates)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves({**state.params, **want})):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    if stage == "pose":  # BatchNorm on 3 rows at a time is not BatchNorm on 6
        whole, _ = _step(task, state, batch, tx, 1, stage)
        assert not np.allclose(jax.tree.leaves(whole.batch_stats)[0], jax.tree.leaves(stats)[0])


def test_accumulation_holds_one_micro_batch_of_activations():
    """XLA's memory analysis of the compiled step: the temporaries shrink with the micro-batch."""
    task, tx, batch = StandInTask(tiny_config()), optax.adam(1e-3), _batch(64)
    state = _state(task, batch, tx)
    sharding = sharding_lib.Sharding.create()
    temp = {}
    for k in (1, 8):
        compiled = step_lib.compile_train_step(task, tx, "pose", sharding, state, batch,
                                               k).lower(state, batch).compile()
        temp[k] = compiled.memory_analysis().temp_size_in_bytes
    assert temp[8] < 0.4 * temp[1], temp


def test_an_accumulation_that_does_not_divide_the_batch_is_refused():
    task, tx, batch = _LinearTask(), optax.sgd(0.1), _batch(6)
    state = _state(task, batch, tx)
    with pytest.raises(ValueError, match=r"accumulate=4: expected a positive divisor of the batch \(6\)"):
        step_lib.compile_train_step(task, tx, "pose", sharding_lib.Sharding.create(), state, batch, 4)
