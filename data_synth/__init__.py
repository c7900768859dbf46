"""data_synth: synthetic scenes and targets with known ground truth."""

from ._capture import Capture as Capture, quantize_srgb as quantize_srgb
from ._dataset import (
    NEUTRAL as NEUTRAL,
    load_truth as load_truth,
    load_truth_textures as load_truth_textures,
    neutral_scene as neutral_scene,
    write_dataset as write_dataset,
    write_preset as write_preset,
    write_random as write_random,
)
from ._presets import (
    PRESETS as PRESETS,
    more_views as more_views,
    preset_capture as preset_capture,
    preset_files as preset_files,
    preset_scene as preset_scene,
    with_size as with_size,
)
from ._random import (
    add_textures as add_textures,
    random_scene as random_scene,
    scene_seed as scene_seed,
)
