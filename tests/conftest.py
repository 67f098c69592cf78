"""Test-wide settings (CPU only, deterministic, quiet) and the shared short training run."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# Same PRNG as the training configs (configs/common.py: prng_impl): parameter initialisers
# compile 3-4x faster under jit on XLA:CPU than with threefry (benchmarks/init_compile.py).
# Inherited by test subprocesses.
os.environ.setdefault("JAX_DEFAULT_PRNG_IMPL", "rbg")


import pytest  # noqa: E402


def spheres_config(*overrides: str):
    """configs/synth.py on the analytic 'spheres' source at grid 16 / 8 with tiny widths (the real
    task and HandObjectNet), 2 pose steps and 1 shape step; ``overrides`` 'key=value' on top."""
    from sgf_jax import config as config_lib

    config = config_lib.load_config("configs/synth.py")
    return config_lib.apply_overrides(config, [
        "data.source=spheres", "data.pose_grid=16", "data.shape_grid=8", "data.batch_size=2",
        "data.num_train=8", "data.num_val=2", "model.posenet.width=0.25",
        "model.voxelnet.width=0.25", "model.graformer.hidden=16", "model.graformer.num_layers=1",
        "model.shape.fv_features=8", "model.shape.shape_features=8", "model.shape.refine=false",
        "train.pose_steps=2", "train.shape_steps=1", "train.log_every=1",
        "train.checkpoint_every=1", "eval.batch_size=2", "eval.num_batches=1",
        "eval.baseline_batches=1", "train.compilation_cache=", *overrides])


# pytest-timeout's limit (pyproject: 600 s) counts a test's fixture setup, and the first test to
# ask for spheres_run trains it (far longer in a busy hour: a suite run on a machine losing ~40% of
# its CPU time to steal had four errors, as many as spheres_run has tests; a session fixture's
# error is cached, so one timeout fails them all). They get this longer limit; every other test
# keeps the 600 s.
SPHERES_RUN_TIMEOUT_S = 1800


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "spheres_run" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.timeout(SPHERES_RUN_TIMEOUT_S))


@pytest.fixture(scope="session")
def spheres_run(tmp_path_factory):
    """One short real run of spheres_config, both stages: -> (config, workdir, result of
    train_and_evaluate). Shared by the tests that need a trained workdir (training one costs
    ~90-130 s on 2 cores, mostly compiles); treat the workdir as read-only (copy it to change it)."""
    from sgf_jax.training import loop

    config = spheres_config()
    work = tmp_path_factory.mktemp("spheres_run") / "run"
    result = loop.train_and_evaluate(config, work)
    return config, work, result
