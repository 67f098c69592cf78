"""Multi-host start-up and the one sharding object (STYLE 5).

One mesh over every device of every process with a single 'data' axis: batches are sharded
along it, parameters and optimizer state are replicated. Host-local batches become global
arrays with ``jax.make_array_from_process_local_data``.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from sgf_jax.config import ConfigError


# How long a process that ends waits at exit for the others (jax.distributed's shutdown barrier;
# jax's default is 300 s). A run's processes leave train_and_evaluate together (end_together),
# so this is only ever waited out when one process stops on an error the others do not meet
# (a file only process 0 writes, a bad file in one process's shard of the data): then
# the barrier fails and jax's runtime stops the others, which were waiting for it in a
# collective, sooner than the default would.
SHUTDOWN_TIMEOUT_S = 60


def initialize_distributed(coordinator: str = "", num_processes: int = 0, process_id: int = -1,
                           cpu_collectives: str = "", shutdown_timeout: int = SHUTDOWN_TIMEOUT_S) -> None:
    """Start jax.distributed when the run spans several processes; a no-op for one process.

    Explicit ``coordinator`` ('host:port') + ``num_processes`` + ``process_id`` win; otherwise a
    SLURM job with more than one task is auto-detected (jax reads SLURM_* itself). For CPU
    processes ``cpu_collectives='gloo'`` selects gloo cross-process collectives.
    ``shutdown_timeout``: seconds, SHUTDOWN_TIMEOUT_S (where jax.distributed.initialize takes
    shutdown_timeout_seconds: not jax 0.6, which keeps its own 5 minutes).
    """
    if coordinator:  # the flags' errors name them, before anything starts
        host, colon, port = coordinator.rpartition(":")
        if not (colon and host and port.isdigit()):
            raise ValueError(f"--coordinator {coordinator!r}: expected HOST:PORT (e.g. 10.0.0.1:1234)")
        if num_processes <= 0 or process_id < 0:
            raise ValueError("--coordinator needs --num_processes > 0 and --process_id >= 0")
        if process_id >= num_processes:
            raise ValueError(f"--process_id {process_id}: expected 0..{num_processes - 1} (--num_processes "
                             f"{num_processes})")
    if shutdown_timeout < 0:
        raise ValueError(f"--shutdown_timeout must be >= 0 seconds, got {shutdown_timeout}")
    if cpu_collectives:
        try:
            jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
        except ValueError as err:  # jax's list of the implementations it has
            raise ValueError(f"--cpu_collectives {cpu_collectives!r}: {err}") from None
    kwargs = {}
    if "shutdown_timeout_seconds" in inspect.signature(jax.distributed.initialize).parameters:
        kwargs["shutdown_timeout_seconds"] = int(shutdown_timeout)
    if coordinator:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, **kwargs)
    elif int(os.environ.get("SLURM_NTASKS", "1")) > 1 and "SLURM_JOB_ID" in os.environ:
        jax.distributed.initialize(**kwargs)  # SLURM cluster auto-detection


def end_together(what: str) -> None:
    """Wait until every process of the run has come here (a no-op for one process): the
    processes then exit together and none waits out the shutdown barrier (SHUTDOWN_TIMEOUT_S)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices(what)


@dataclasses.dataclass(frozen=True)
class Sharding:
    """mesh: 1-D mesh ('data',) over all devices. Maps state -> replicated, batch -> sharded."""

    mesh: jax.sharding.Mesh

    @classmethod
    def create(cls) -> "Sharding":
        # Auto axis: the compiler propagates shardings (jax >= 0.7 defaults to Explicit types,
        # which would make every op inside the models sharding-typed).
        return cls(jax.make_mesh((jax.device_count(),), ("data",),
                                 axis_types=(jax.sharding.AxisType.Auto,)))

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, P())

    @property
    def batch(self) -> NamedSharding:
        return NamedSharding(self.mesh, P("data"))

    @property
    def num_devices(self) -> int:
        return self.mesh.size

    def state_shardings(self, state: Any) -> Any:
        return jax.tree.map(lambda _: self.replicated, state)

    def batch_shardings(self, batch: Any) -> Any:
        return jax.tree.map(lambda _: self.batch, batch)

    def check_batch_size(self, global_batch: int, key: str = "data.batch_size") -> int:
        """The per-process batch for ``global_batch`` (config ``key``); a ConfigError when it is
        not a positive multiple of the mesh's devices."""
        if global_batch <= 0 or global_batch % self.num_devices:
            raise ConfigError(f"{key}={global_batch} must be a positive multiple of the "
                              f"{self.num_devices} device(s) of the mesh")
        return global_batch // jax.process_count()

    def global_batch(self, local: dict[str, np.ndarray]) -> dict[str, jax.Array]:
        """Process-local numpy batch -> global jax arrays sharded along 'data'."""
        out = {}
        for k, v in local.items():
            v = np.asarray(v)
            if v.dtype == np.int64:
                v = v.astype(np.int32)
            elif v.dtype == np.float64:
                v = v.astype(np.float32)
            out[k] = jax.make_array_from_process_local_data(self.batch, v)
        return out

    def put_replicated(self, tree: Any) -> Any:
        """Host pytree (identical on every process) -> replicated global arrays."""
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(self.replicated, np.asarray(x)), tree)
