"""Fit several lighting setups jointly, and see why one image cannot separate emission.

In GL's lighting equation a material's emission `e` adds the same colour to every pixel, and
its ambient `a` adds `a * A`, where `A` is the global ambient plus each light's ambient (times
its attenuation and spot factor). When `A` is the same on every pixel of a material, one image
only shows `e + A * a`: the two are confounded. The `multi_light` preset photographs one scene
under four setups (views) with different global ambients (0.2, 0, 0.5 and (0.4, 0.2, 0.1));
fitted jointly, emission and ambient are both determined.

This script

1. synthesizes `multi_light`, fits all five material fields to all four views jointly and
   prints the table: no undetermined combination, emission and ambient recovered;
2. fits the first view alone (a directional and a point light, neither with ambient, under a
   global ambient of 0.2) and prints what the identifiability report says about it.

Run: `python examples/fit_multi_light.py` (30-40 s on a laptop CPU at 64x64, mostly compiling).
"""

import dataclasses
import tempfile
from pathlib import Path

import numpy as np

import data_synth
import fitting
from data_synth import load_truth, neutral_scene
from fitting import parameter_table


ALL_FIELDS = ("ambient", "diffuse", "specular", "emission", "shininess")


def _worst(errors: dict[str, float], field: str) -> float:
    values = [e for k, e in errors.items() if f".{field}" in k]
    return max(values) if values else float("nan")


def main(*, size=64, out=None, seed=0) -> dict:
    out = Path(tempfile.mkdtemp(prefix="fit_multi_light-") if out is None else out)
    folder = data_synth.write_preset("multi_light", out / "multi_light", seed=seed,
                                     size=(size, size))
    scene = neutral_scene(folder / "scene.json")
    truth = load_truth([view.target for view in scene.views])
    for i, view in enumerate(scene.views):
        kinds = ", ".join(type(light).__name__ for light in view.lights)
        ambient = np.asarray(view.model.global_ambient).tolist()
        per_light = max(float(np.max(light.ambient)) for light in view.lights)
        print(f"view {i}: {kinds}; global ambient {ambient}, largest light ambient {per_light}")

    print(f"\n== all {len(scene.views)} views jointly, free: {', '.join(ALL_FIELDS)}")
    joint = fitting.fit(scene, free=ALL_FIELDS)
    print(parameter_table(joint, truth))
    joint_errors = fitting.relative_errors(joint, truth)
    print(f"converged={joint.converged}, {joint.iterations} steps in {joint.seconds:.1f} s, "
          f"{len(joint.undetermined)} undetermined combination(s)")
    print(f"worst relative error: emission {_worst(joint_errors, 'emission'):.1e}, "
          f"ambient {_worst(joint_errors, 'ambient'):.1e}, "
          f"all {max(joint_errors.values()):.1e}")

    print("\n== view 0 alone, same free set")
    first = fitting.fit(dataclasses.replace(scene, views=scene.views[:1]), free=ALL_FIELDS)
    print(parameter_table(first, truth))
    if first.undetermined:
        print(f"view 0 alone: the report (last lines above) names {len(first.undetermined)} "
              "undetermined combination(s): its lights carry no ambient, so the ambient light "
              "is the global one on every pixel and only emission + ambient * global ambient "
              "is seen; the fitted split between them is arbitrary")
    else:
        print("view 0 alone: the report finds every parameter determined")
    first_errors = fitting.relative_errors(first, truth)
    print(f"converged={first.converged}; the determined parameters' worst relative error: "
          f"{max(first_errors.values()):.1e}")
    return {
        "joint": joint,
        "joint_errors": joint_errors,
        "first_view": first,
        "first_view_errors": first_errors,
        "first_view_undetermined": sorted(
            {p for u in first.undetermined for p in u["parameters"]}
        ),
        "truth": truth,
    }


if __name__ == "__main__":
    main()
