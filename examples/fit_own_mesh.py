"""Fit the material of your own mesh to your own image (a 16-bit PNG, as from a camera).

With no arguments the script makes every input itself, as a stand-in for yours:

1. a mesh file: a trimesh capsule exported to `shape.obj`;
2. `scene.json`: that mesh, a camera, a directional and a point light, and a material `paint`
   holding a starting guess (what you would write for your own object);
3. `target.png`: the scene rendered with a "true" material and saved as a 16-bit sRGB PNG, as
   a photograph would be. The light is bright enough that the highlight saturates: those
   pixels read back as 1.0 and the fit leaves them out (any LDR file's top code is "clipped").

It then loads the scene, reads the target with `difflight.read_image` (sRGB decoded to linear),
fits ambient, diffuse, specular and shininess, prints the table (against the truth, when the
target is the synthetic one), and writes `result.json` and `fit.png` (target | fit | residual).

Run: `python examples/fit_own_mesh.py` (about 10 s on a laptop CPU at 64x64). With your files:

- `--scene my_scene.json --target photo.png`: a scene file describing your camera, lights and
  mesh (its materials are the starting guess) and the image taken with that camera;
- `--mesh my_mesh.obj` (OBJ, PLY, STL, OFF or GLB): your mesh, scaled to fit the example's
  camera and lights; the target is rendered from it unless `--target` is given too (then the
  camera takes the image's size, and the photo must match the example's camera and lights).
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

import difflight as dl
import fitting
from fitting import comparison_plot, parameter_table


TRUE_PAINT = {"ambient": [0.08, 0.05, 0.03], "diffuse": [0.55, 0.3, 0.12],
              "specular": [0.6, 0.55, 0.5], "shininess": 60.0}
GUESS = {"ambient": [0.1, 0.1, 0.1], "diffuse": [0.5, 0.5, 0.5],
         "specular": [0.5, 0.5, 0.5], "shininess": 10.0}


def write_mesh(path: Path) -> Path:
    """A stand-in for your scan or model: a capsule, written as OBJ."""
    mesh = trimesh.creation.capsule(height=1.2, radius=0.7, count=[48, 48])
    mesh.export(path)
    return path


def scene_dict(mesh_path: Path, *, width: int, height: int) -> dict:
    """A scene file around one mesh, scaled and centred to fill the view (materials: a guess)."""
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    center = mesh.bounds.mean(axis=0)
    scale = 2.4 / float(np.max(mesh.extents))  # the longest side 2.4 units, at the origin
    return {
        "version": 1,
        "camera": {"eye": [0.0, 1.0, 5.0], "look_at": [0.0, 0.0, 0.0], "fov_y_deg": 40.0,
                   "width": width, "height": height},
        "objects": [{
            "name": "object", "mesh": {"file": str(mesh_path)}, "scale": scale,
            "rotate_deg": [0.0, 0.0, 30.0], "translate": (-scale * center).tolist(),
            "material": "paint",
        }],
        "materials": {"paint": dict(GUESS)},
        "lights": [
            {"type": "directional", "direction": [-0.4, -0.5, -1.0], "diffuse": [0.8, 0.8, 0.75],
             "specular": [1.4, 1.4, 1.4]},
            {"type": "point", "position": [3.0, 2.0, 3.0], "attenuation": [1.0, 0.05, 0.01],
             "ambient": [0.1, 0.1, 0.1], "diffuse": [0.4, 0.45, 0.6], "specular": [0.4, 0.45, 0.6]},
        ],
        "global_ambient": [0.15, 0.15, 0.15],
        "local_viewer": True,
    }


def main(*, size=64, out=None, mesh=None, target=None, scene=None) -> dict:
    out = Path(tempfile.mkdtemp(prefix="fit_own_mesh-") if out is None else out)
    out.mkdir(parents=True, exist_ok=True)
    truth = None
    if scene is not None:
        if mesh is not None:
            raise ValueError("give --mesh or --scene, not both: the scene file names its meshes")
        scene_path = Path(scene)
    else:
        if target is not None:
            width, height = dl.read_image(target).pixels.shape[1::-1]
        else:
            width = height = size
        mesh_path = write_mesh(out / "shape.obj") if mesh is None else Path(mesh).resolve()
        data = scene_dict(mesh_path, width=width, height=height)
        scene_path = out / "scene.json"
        scene_path.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {scene_path} around {mesh_path}")
        if target is None:
            # "Photograph" the object: render with the true material, store as 16-bit sRGB.
            data["materials"]["paint"] = TRUE_PAINT
            image = dl.parse_scene(data, folder=out).render()[0]
            target = out / "target.png"
            dl.write_image(target, image, bits=16)
            truth = dl.parse_materials({"paint": TRUE_PAINT})
            print(f"wrote {target} (16-bit sRGB; peak linear value {float(image.max()):.2f})")

    loaded = dl.load_scene(scene_path)  # its materials are the starting guess
    if target is None:
        targets = None  # each view's "target" in the scene file
    elif len(loaded.views) != 1:
        raise ValueError(f"{scene_path} has {len(loaded.views)} views: name their targets in it")
    else:
        camera = loaded.views[0].camera
        targets = [dl.read_image(target, size=(camera.width, camera.height))]
        clipped = int(np.sum(targets[0].pixels >= 1.0))
        print(f"read {target}: {camera.width}x{camera.height}, {targets[0].bits}-bit "
              f"{targets[0].encoding}; {clipped} clipped channel values left out of the fit")

    result = fitting.fit(loaded, targets)
    print(parameter_table(result, truth))
    print(f"converged={result.converged} {result.reason}".rstrip()
          + f"; {result.iterations} steps, RMSE {result.rmse:.2e}")
    errors = fitting.relative_errors(result, truth) if truth else {}
    if errors:
        print(f"worst relative error against the truth: {max(errors.values()):.1e}")
    result.save(out / "result.json")
    fitted = loaded.render(dl.stack_materials(result.materials.values()))
    shown = targets[0] if targets else dl.read_image(loaded.views[0].target)
    comparison_plot(shown.pixels, fitted[0], out / "fit.png", pixel_use=result.pixel_use[0])
    print(f"wrote {out / 'result.json'} and {out / 'fit.png'} (target | fit | residual)")
    return {"result": result, "errors": errors, "scene": scene_path, "target": target,
            "out": out}


def _parse_args(argv=None) -> dict:
    parser = argparse.ArgumentParser(description="Fit a material to your own mesh and image.")
    parser.add_argument("--scene", help="scene JSON (camera, lights, meshes; materials: guess)")
    parser.add_argument("--mesh", help="a mesh file, placed in the example's scene")
    parser.add_argument("--target", help="the target image (16-bit PNG, EXR, TIFF, ...)")
    parser.add_argument("--size", type=int, default=64, help="synthetic image size (pixels)")
    parser.add_argument("--out", help="output folder (default: a new temporary folder)")
    return vars(parser.parse_args(argv))


if __name__ == "__main__":
    try:
        main(**_parse_args())
    except (dl.InputError, ValueError) as e:  # a bad file or option: one line, no traceback
        sys.exit(f"fit_own_mesh: error: {e}")
