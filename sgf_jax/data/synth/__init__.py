"""Synthetic hand-object frames (the default data, no download): grasp sampler, depth renderer,
frame source. `SynthFrames(SynthConfig(), split)[i]` -> a frame dict (docs/interfaces.md)."""
from sgf_jax.data.synth.config import SPLIT_CODES, SynthConfig
from sgf_jax.data.synth.frames import SynthFrames, penetration_stats
from sgf_jax.data.synth.grasp import Grasp, penetration_depth, sample_grasp
from sgf_jax.data.synth.render import render_depth, sensor_noise

__all__ = ["SPLIT_CODES", "SynthConfig", "SynthFrames", "penetration_stats", "Grasp",
           "penetration_depth", "sample_grasp", "render_depth", "sensor_noise"]
