"""`make demo` / `difflight demo`: the whole job on the built-in default scene.

Synthesize the `default` preset, fit its materials from a neutral starting guess, print truth
against fit, and write the pictures.
"""

import json
from pathlib import Path

import difflight as dl

from ._fit import fit, relative_errors
from ._report import comparison_image, convergence_plot, load_truth, parameter_table


NEUTRAL = {"ambient": [0.1, 0.1, 0.1], "diffuse": [0.5, 0.5, 0.5],
           "specular": [0.5, 0.5, 0.5], "shininess": 10.0}


def neutral_scene(scene_file: Path) -> dl.Scene:
    """The scene of `scene_file` with every material replaced by the neutral guess."""
    data = json.loads(scene_file.read_text())
    data["materials"] = {name: dict(NEUTRAL) for name in data["materials"]}
    return dl.parse_scene(data, file=str(scene_file), folder=scene_file.parent)


def run_demo(out: Path, *, size: tuple[int, int] | None = None) -> int:
    from data_synth import write_preset

    out.mkdir(parents=True, exist_ok=True)
    folder = write_preset("default", out / "data", seed=0, size=size)
    print(f"synthesized the default preset into {folder}")
    scene = neutral_scene(folder / "scene.json")
    targets = [dl.read_image(view.target) for view in scene.views]
    result = fit(scene, targets, history=True, progress=True)
    truth = load_truth([view.target for view in scene.views])
    print(parameter_table(result, truth))
    errors = relative_errors(result, truth)
    worst = max(errors, key=errors.get)
    print(
        f"levenberg-marquardt: {result.iterations} steps in {result.seconds * 1e3:.1f} ms "
        f"(+{result.compile_seconds:.2f} s compile); worst relative error "
        f"{errors[worst]:.2e} ({worst})"
    )
    result.save(out / "result.json")
    fitted = scene.render(dl.stack_materials(result.materials.values()))
    dl.write_image(out / "fit.png", comparison_image(targets[0].pixels, fitted[0]))
    dl.write_image(out / "fit.exr", fitted[0])
    convergence_plot(result, out / "convergence.png")
    print(f"wrote {out / 'result.json'}, {out / 'fit.png'} (target | fit | residual), "
          f"{out / 'fit.exr'}, {out / 'convergence.png'}")
    if not result.converged:
        print(f"difflight: fit did not converge: {result.reason}")
        return 1
    return 0
