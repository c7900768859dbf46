"""Fit a data_synth preset from Python: synthesize, guess, fit, compare with the truth.

The whole job of `difflight demo` in a dozen lines: write the `default` preset (scene.json,
float EXR targets and truth.json) into a folder, load its scene with every material replaced by
a neutral guess, fit the materials to the targets the scene file names, and print the fitted
values with their standard errors next to the true ones.

Run: `python examples/fit_preset.py` (10-15 s on a laptop CPU at 64x64, mostly compiling).
`main(preset=...)` takes any name in `data_synth.PRESETS`; `multi_light` has emission in its
truth, which the default free set keeps fixed: see `fit_multi_light.py` for that one.
"""

import tempfile
from pathlib import Path

import data_synth
import fitting
from data_synth import load_truth, neutral_scene
from fitting import parameter_table


def main(*, size=64, out=None, preset="default", seed=0) -> fitting.FitResult:
    out = Path(tempfile.mkdtemp(prefix="fit_preset-") if out is None else out)
    folder = data_synth.write_preset(preset, out / preset, seed=seed, size=(size, size))
    scene = neutral_scene(folder / "scene.json")  # the preset's scene, materials guessed
    result = fitting.fit(scene)  # targets: the view<i>.exr files scene.json names
    truth = load_truth([view.target for view in scene.views])  # folder/truth.json
    print(parameter_table(result, truth))

    errors = fitting.relative_errors(result, truth)
    worst = max(errors, key=errors.get)
    print(f"{preset} at {size}x{size}: converged={result.converged} {result.reason}".rstrip())
    print(f"{result.iterations} LM steps in {result.seconds:.2f} s "
          f"(+{result.compile_seconds:.2f} s compile); RMSE {result.rmse:.2e}; "
          f"worst relative error {errors[worst]:.1e} ({worst})")
    result.save(out / "result.json")
    print(f"wrote {out / 'result.json'}")
    return result


if __name__ == "__main__":
    main()
