"""The SLURM launch scripts, run under a stand-in `srun` (each task a local process with its
SLURM_PROCID / SLURM_LOCALID) and a stand-in python that records its argv and GPU: no cluster,
no JAX; checks what each task is started with."""
import os
import pathlib
import shutil
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]

SRUN = """#!/bin/bash
while [[ "$1" == --* ]]; do shift; done
for ((i = 0; i < SLURM_NTASKS; i++)); do SLURM_PROCID=$i SLURM_LOCALID=$i "$@" & done
wait
"""
PYTHON = """#!/bin/bash
{ printf '%s\\n' "${CUDA_VISIBLE_DEVICES:-unset}"; printf '%s\\n' "$@"; } > "$LOG_DIR/$SLURM_PROCID"
"""


def _run(tmp_path, script, args, **env):
    bin_dir, logs = tmp_path / "bin", tmp_path / "logs"
    bin_dir.mkdir(parents=True)
    logs.mkdir()
    for name, text in (("srun", SRUN), ("python", PYTHON)):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    full_env = {k: v for k, v in os.environ.items() if k not in ("BATCH", "WORKDIR")}
    full_env.update(PATH=f"{bin_dir}:{os.environ['PATH']}", LOG_DIR=str(logs),
                    SLURM_SUBMIT_DIR=str(REPO), PYTHON=str(bin_dir / "python"), **env)
    r = subprocess.run(["bash", str(REPO / "launch" / script), *args], env=full_env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = {}
    for f in sorted(logs.iterdir()):
        gpu, *argv = f.read_text().splitlines()
        out[int(f.name)] = (gpu, argv)
    return out


EXTRA = ["--config.model.dtype=bfloat16", "--config.data.root=/data/HO3D v3", "--config.data.valid_sequences=it's"]


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
@pytest.mark.parametrize("script, env, gpus, batch", [
    ("slurm_h100.sbatch", {"SLURM_NTASKS": "3", "SLURM_NNODES": "1"}, ["0", "1", "2"], 96),
    ("slurm_a100.sbatch", {"SLURM_NTASKS": "2", "SLURM_NNODES": "2"}, ["unset", "unset"], 512),
])
def test_each_task_gets_the_command_line_as_given(tmp_path, script, env, gpus, batch):
    tasks = _run(tmp_path, script, ["configs/ho3d_v3.py", *EXTRA], **env)
    assert sorted(tasks) == list(range(len(gpus)))
    for i, (gpu, argv) in tasks.items():
        assert gpu == gpus[i]  # H100: one GPU per task; A100: one task per node sees all 8
        assert argv == ["-m", "sgf_jax.train", "--config", "configs/ho3d_v3.py",
                        "--workdir", "runs/ho3d_v3", f"--config.data.batch_size={batch}", *EXTRA]


def test_batch_and_workdir_from_the_environment(tmp_path):
    """BATCH and WORKDIR (with a space) from the environment; the workdir named after the config
    file without its variant; a --config.data.batch_size flag wins over the default."""
    tasks = _run(tmp_path, "slurm_a100.sbatch", ["configs/dexycb_s1.py:paper"], SLURM_NTASKS="1",
                 SLURM_NNODES="1", BATCH="48", WORKDIR="/scratch/run 1")
    assert tasks[0][1][2:] == ["--config", "configs/dexycb_s1.py:paper", "--workdir", "/scratch/run 1",
                               "--config.data.batch_size=48"]
    tasks = _run(tmp_path / "again", "slurm_h100.sbatch",
                 ["configs/dexycb_s1.py:paper", "--config.data.batch_size=16"], SLURM_NTASKS="1",
                 SLURM_NNODES="1")
    argv = tasks[0][1]
    assert argv[5] == "runs/dexycb_s1" and argv[-2:] == ["--config.data.batch_size=32",
                                                          "--config.data.batch_size=16"]
    from sgf_jax import config as config_lib  # the last value of a repeated override wins
    config, _ = config_lib.parse_argv(["--config", "configs/synth.py", *argv[-2:]])
    assert config.data.batch_size == 16
