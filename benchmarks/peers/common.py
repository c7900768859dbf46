"""What both peer scripts share: the scene's covered pixels as difflight stages them for its
own unstaged renderer, the target there, and the error against the truth. Peers fit every
material's ambient, diffuse and specular colour and its shininess (log), float64."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import difflight as dl


jax.config.update("jax_enable_x64", True)
FIELDS = ("ambient", "diffuse", "specular")


def load(scene_file: str):
    """`(residual(theta), theta0, error(theta))` of the scene's first view: `theta` is the
    flat `(M * 10,)` vector of colours and log-shininess per material."""
    scene = dl.load_scene(scene_file)
    view = scene.views[0]
    target = dl.read_image(view.target).pixels.astype(np.float64)
    frags = dl.staging.fragments(scene.gbuffers()[0], view.camera, view.model)
    covered = jnp.asarray(target.reshape(-1, 3)[np.asarray(frags.pixel_index)])
    count = scene.materials.shininess.shape[0]
    fixed = scene.materials

    def materials(theta):
        t = theta.reshape(count, 10)
        return dl.Material(ambient=t[:, 0:3], diffuse=t[:, 3:6], specular=t[:, 6:9],
                           emission=fixed.emission, shininess=jnp.exp(t[:, 9]))

    def residual(theta):
        image = dl.staging.shade_fragments(frags, materials(theta), view.lights, view.model)
        return (image - covered).reshape(-1)

    theta0 = np.concatenate([np.asarray(fixed.ambient), np.asarray(fixed.diffuse),
                             np.asarray(fixed.specular),
                             np.log(np.asarray(fixed.shininess))[:, None]], axis=1).ravel()
    truth_block = json.loads((Path(view.target).parent / "truth.json").read_text())["materials"]
    truth = dl.parse_materials(truth_block)
    true = np.concatenate([np.concatenate([np.asarray(getattr(truth[n], f)) for f in FIELDS]
                                          + [[float(truth[n].shininess)]])
                           for n in scene.material_names])

    def error(theta):
        t = np.asarray(theta, np.float64).reshape(count, 10).copy()
        t[:, 9] = np.exp(t[:, 9])
        return float(np.max(np.abs(t.ravel() - true) / np.maximum(np.abs(true), 1e-3)))

    return jax.jit(residual), theta0, error


def report(error: float, steps: int) -> None:
    print(json.dumps({"error": error, "steps": steps}))
    sys.stdout.flush()
