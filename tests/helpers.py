"""Shared test fixtures: small synthetic datasets and their ground truth."""

import functools
import tempfile
from pathlib import Path

import jax
import numpy as np

import data_synth
import difflight as dl
from data_synth import load_truth, neutral_scene


SMALL = (48, 48)
_ROOT = Path(tempfile.mkdtemp(prefix="difflight-tests-"))


@functools.cache
def dataset(name: str, size: tuple[int, int] = SMALL, **capture) -> Path:
    """A preset's folder written once per test session."""
    tag = "-".join(f"{k}{v}" for k, v in sorted(capture.items()))
    return data_synth.write_preset(
        name, _ROOT / f"{name}-{size[0]}x{size[1]}-{tag}", size=size,
        capture=data_synth.Capture(**capture),
    )


def problem(name: str, size: tuple[int, int] = SMALL, **capture):
    """`(neutral_scene, exact_float64_targets, file_targets, truth)` for a preset."""
    folder = dataset(name, size, **capture)
    truth_scene = dl.load_scene(folder / "scene.json")
    with jax.enable_x64(True):
        exact = [np.asarray(t) for t in truth_scene.render()]
    files = [dl.read_image(v.target) for v in truth_scene.views]
    truth = load_truth([v.target for v in truth_scene.views])
    return neutral_scene(folder / "scene.json"), exact, files, truth
