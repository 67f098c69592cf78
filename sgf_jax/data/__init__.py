"""Data: sources (frames or stored crops) -> transform chain (numpy) -> grain loader -> device expansion.

- `transforms`: frame -> crop record -> example (TransformConfig).
- `sources`: grain RandomAccessDataSources and the `SOURCES` registry (`make_source`).
- `pipeline`: `make_loader` / `make_iterator` (DataConfig): shuffling, batching, workers, sharding
  by JAX process, checkpointable iterator state.
- `shards` / `prepare`: ArrayRecord shards of crop records.
- `device.expand_batch`: bits and heatmap factors -> dense arrays, inside jit.
See docs/data.md.
"""
from sgf_jax.data.transforms import EmptyCropError, FrameError, Transform, TransformConfig
