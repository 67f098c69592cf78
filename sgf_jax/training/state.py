"""The one TrainState pytree (STYLE 4) and the stage-wise split of parameters into trained / frozen."""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax

PyTree = Any


@flax.struct.dataclass
class TrainState:
    """Everything that changes during training; a plain pytree (checkpointed as is).

    step: () int32 global step (counts across stages). params / batch_stats: the model's
    variables (all sub-networks, frozen ones included). opt_state: optax state of the trained
    subset for the current stage. rng: (2,) uint32 key, split once per step.
    """

    step: jax.Array
    params: PyTree
    batch_stats: PyTree
    opt_state: PyTree
    rng: jax.Array

    @property
    def variables(self) -> dict:
        return {"params": self.params, "batch_stats": self.batch_stats}


def split_params(params: dict, trained: tuple[str, ...]) -> tuple[dict, dict]:
    """Top-level split: ({name: tree} trained in this stage, {name: tree} frozen)."""
    missing = [k for k in trained if k not in params]
    if missing:
        raise KeyError(f"trained modules {missing} not among the model's {sorted(params)}")
    return ({k: v for k, v in params.items() if k in trained},
            {k: v for k, v in params.items() if k not in trained})


def create_state(variables: dict, tx: optax.GradientTransformation, trained: tuple[str, ...],
                 rng: jax.Array, step: int = 0) -> TrainState:
    """A TrainState whose optimizer covers only the ``trained`` top-level modules."""
    params = variables["params"]
    trainable, _ = split_params(params, trained)
    return TrainState(step=jnp.asarray(step, jnp.int32), params=params,
                      batch_stats=variables.get("batch_stats", {}),
                      opt_state=tx.init(trainable), rng=rng)


def count_params(tree: PyTree) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))


def parameter_overview(params: dict, trained: tuple[str, ...] = ()) -> str:
    """A table of parameter counts per module (two levels deep) and the total."""
    lines = [f"{'module':<48} {'params':>12}  trained"]
    for top, sub in params.items():
        mark = "yes" if top in trained else "no"
        lines.append(f"{top:<48} {count_params(sub):>12,}  {mark}")
        if isinstance(sub, dict):
            for name, leaf in sub.items():
                lines.append(f"  {top}/{name:<44} {count_params(leaf):>12,}"[:64 + 12])
    lines.append(f"{'total':<48} {count_params(params):>12,}")
    return "\n".join(lines)
