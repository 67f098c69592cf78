"""Training: state, step, optimizer, sharding, checkpointing, metrics and the loop.

Entry point: ``sgf_jax.training.loop.train_and_evaluate(config, workdir)`` (``python -m sgf_jax.train``).
"""
