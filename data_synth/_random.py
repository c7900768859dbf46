"""Random scenes: primitives, materials, lights and a camera drawn from stated ranges."""

import copy
import math
from collections.abc import Sequence

import numpy as np

import difflight as dl

from ._meshes import obj_text, random_texture, uv_sphere
from ._presets import DEFAULT_SIZE, with_size


LIGHT_TYPES = ("directional", "point", "spot")


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene `index` of `write_random(..., seed=seed)`: independent streams per scene.

    **Returns:** an integer in `[0, 2**32)`.
    """
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _r(x, digits: int = 4):
    """Plain rounded floats, so the scene file reads well and parses to the same numbers."""
    if np.ndim(x) == 0:
        return round(float(x), digits)
    return [round(float(v), digits) for v in np.asarray(x).ravel()]


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _primitive(rng: np.random.Generator) -> tuple[dict, float]:
    """A random primitive's mesh entry and its bounding radius (before scaling)."""
    kind = str(rng.choice(["icosphere", "uv_sphere", "torus", "box", "cylinder", "capsule"]))
    if kind == "icosphere":
        return {"primitive": kind, "subdivisions": int(rng.integers(3, 5))}, 1.0
    if kind == "uv_sphere":
        return {"primitive": kind, "count": [48, 48]}, 1.0
    if kind == "torus":
        minor = _r(rng.uniform(0.15, 0.35), 3)
        mesh = {
            "primitive": kind, "major_radius": 0.7, "minor_radius": minor,
            "major_sections": 64, "minor_sections": 32,
        }
        return mesh, 0.7 + minor
    if kind == "box":
        extents = _r(rng.uniform(0.6, 1.4, 3), 3)
        return {"primitive": kind, "extents": extents}, 0.5 * math.hypot(*extents)
    radius = _r(rng.uniform(0.3, 0.6), 3)
    height = _r(rng.uniform(0.5, 1.4), 3)
    if kind == "cylinder":
        mesh = {"primitive": kind, "radius": radius, "height": height, "sections": 64}
        return mesh, math.hypot(radius, height / 2)
    # trimesh's capsule height is the distance between the two hemispheres' centres.
    mesh = {"primitive": kind, "radius": radius, "height": height, "count": [32, 32]}
    return mesh, height / 2 + radius


def _material(rng: np.random.Generator) -> dict:
    tint = 1.0 - 0.3 * rng.uniform(size=3)  # near-grey specular, as for most dielectrics
    return {
        "ambient": _r(rng.uniform(0.0, 0.3, 3)),
        "diffuse": _r(rng.uniform(0.05, 0.9, 3)),
        "specular": _r(rng.uniform(0.0, 1.0) * tint),
        "emission": [0.0, 0.0, 0.0],
        "shininess": _r(math.exp(rng.uniform(math.log(5.0), math.log(2000.0))), 2),
    }


def _light_color(rng: np.random.Generator) -> list[float]:
    return _r(rng.uniform(0.4, 1.0) * (1.0 - 0.3 * rng.uniform(size=3)))


def random_scene(*, seed: int, size: Sequence[int] | None = None) -> dict:
    """A random scene file (JSON dict) with known true materials.

    Drawn with `np.random.default_rng(seed)` alone (no global state); ranges are uniform unless
    said otherwise:

    - **objects**: 1 to 3, each an `icosphere`, `uv_sphere`, `torus`, `box`, `cylinder` or
        `capsule` with random proportions, scale 0.45 to 0.9 and rotation, centred in the box
        `|x|, |z| <= 1.2`, `|y| <= 0.3` without overlapping bounding spheres; one material
        per object.
    - **materials**: ambient 0 to 0.3 and diffuse 0.05 to 0.9 per channel; specular a level in
        [0, 1] times a near-grey tint (each channel 0.7 to 1 of the level); shininess
        log-uniform in [5, 2000]; emission 0.
    - **lights**: 1 to 3 (probabilities 0.2, 0.35, 0.45), of distinct types in random order
        (so a 3-light scene has one directional, one point and one spot light). All come from
        the camera's side. Colours: intensity 0.4 to 1 times a tint (0.7 to 1 per channel),
        specular = diffuse. Point and spot lights: 1.5 to 4 beyond the objects' bounding sphere,
        attenuation `[1, k1, k2]` with `k1` in [0, 0.1], `k2` in [0, 0.03], ambient up to 0.1 of
        the colour. Spot lights aim at one object's centre, cutoff 15 to 60 degrees, exponent 0
        to 30.
    - **model**: global ambient 0 to 0.3 (near grey); local viewer with probability 1/2;
        Phong shading, one-sided, black background.
    - **camera**: looking at the objects' bounding-sphere centre from azimuth -180 to 180 and
        elevation -15 to 50 degrees, field of view 30 to 50 degrees, at 1 to 1.3 times the
        distance at which the bounding sphere fills the view: every object is inside the
        view (one may hide another).

    **Arguments:**

    - `seed`: integer `>= 0`. Keyword only argument.
    - `size`: `(width, height)`, default 256x256. Keyword only argument.

    **Returns:**

    A scene dict that `difflight.parse_scene` accepts and whose rendering covers some pixels.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"`random_scene(seed=...)` must be an integer >= 0, got {seed!r}.")
    rng = np.random.default_rng(seed)

    placed: list[tuple[np.ndarray, float]] = []
    objects, materials = [], {}
    for k in range(int(rng.integers(1, 4))):
        mesh, bound = _primitive(rng)
        scale = float(rng.uniform(0.45, 0.9))
        radius = bound * scale
        for _ in range(100):
            centre = rng.uniform([-1.2, -0.3, -1.2], [1.2, 0.3, 1.2])
            if all(np.linalg.norm(centre - c) > radius + r for c, r in placed):
                break
        else:
            # Crowded: put it beside the others rather than inside them.
            centre = np.array([sum(r for _, r in placed) + radius + 1.0, 0.0, 0.0])
        centre = np.asarray(_r(centre))
        placed.append((centre, radius))
        name = f"m{k}"
        materials[name] = _material(rng)
        objects.append(
            {
                "name": f"{mesh['primitive']}{k}", "mesh": mesh, "scale": _r(scale),
                "rotate_deg": _r(rng.uniform(-180.0, 180.0, 3), 2), "translate": list(centre),
                "material": name,
            }
        )

    # The objects' bounding sphere (centred between the extremes, then grown to fit all).
    centres = np.array([c for c, _ in placed])
    middle = 0.5 * (centres.min(axis=0) + centres.max(axis=0))
    bound = max(np.linalg.norm(c - middle) + r for c, r in placed)
    fov = float(rng.uniform(30.0, 50.0))
    fit = bound / math.sin(math.radians(fov / 2))
    azimuth = math.radians(rng.uniform(-180.0, 180.0))
    elevation = math.radians(rng.uniform(-15.0, 50.0))
    to_eye = np.array(
        [
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
            math.cos(elevation) * math.cos(azimuth),
        ]
    )
    eye = middle + rng.uniform(1.0, 1.3) * fit * to_eye
    width, height = DEFAULT_SIZE
    camera = {
        "eye": _r(eye), "look_at": _r(middle), "up": [0.0, 1.0, 0.0], "fov_y_deg": _r(fov, 2),
        "width": width, "height": height,
    }

    lights = []
    count = int(rng.choice([1, 2, 3], p=[0.2, 0.35, 0.45]))
    for kind in rng.permutation(LIGHT_TYPES)[:count]:
        while True:
            # From the camera's side, so that the lit parts are the visible ones.
            toward = to_eye + 0.9 * _unit(rng)
            toward /= np.linalg.norm(toward)
            if toward @ to_eye > 0.2:
                break
        color = _light_color(rng)
        light = {"type": str(kind)}
        if kind == "directional":
            light["direction"] = _r(-toward)
        else:
            position = middle + (bound + rng.uniform(1.5, 4.0)) * toward
            light["position"] = _r(position)
            if kind == "spot":
                aim = placed[int(rng.integers(len(placed)))][0]
                light["direction"] = _r(aim - position)
                light["cutoff_deg"] = _r(rng.uniform(15.0, 60.0), 2)
                light["exponent"] = _r(rng.uniform(0.0, 30.0), 2)
            light["attenuation"] = [1.0, _r(rng.uniform(0.0, 0.1)), _r(rng.uniform(0.0, 0.03))]
        ambient = rng.uniform(0.0, 0.1) if kind != "directional" else 0.0
        light.update(ambient=_r(ambient * np.asarray(color)), diffuse=color, specular=color)
        lights.append(light)

    scene = {
        "version": 1,
        "camera": camera,
        "objects": objects,
        "materials": materials,
        "lights": lights,
        "global_ambient": _r(rng.uniform(0.0, 0.3) * (1.0 - 0.2 * rng.uniform(size=3))),
        "local_viewer": bool(rng.random() < 0.5),
        "background": [0.0, 0.0, 0.0],
    }
    return with_size(scene, size)


# A textured random object's sphere mesh.
_SPHERE = {"rings": 48, "segments": 96}


def add_textures(scene: dict, *, seed: int) -> tuple[dict, dict]:
    """A random scene (`random_scene`) with textured materials, and the files they need.

    Each object becomes textured with probability 1/2 (the first one always): its mesh
    turns into a UV-mapped sphere (an OBJ file, `uv_sphere`) as large as the object's
    bounding sphere, in the same place, and its material's diffuse colour into a `2n x n`
    texture (`random_texture`, colours 0.05 to 0.9; `n` an eighth of the camera's smaller
    side, 4 to 32: 32 x 16 texels at 256 x 256, so that a visible texel covers a few
    pixels), with probability 1/2 its specular too (4x coarser, at least 2 x 1; a level 0
    to 1 times the material's tint). Drawn from
    `np.random.default_rng([seed, 1])`, a stream of its own: the scene's other draws are
    those of `random_scene(seed=seed)`.

    **Returns:** `(scene, files)`: a new scene dict and `{file name: OBJ text or linear
    (H, W, 3) texture}` for `data_synth.write_dataset(..., extra_files=files)`.
    """
    rng = np.random.default_rng([seed, 1])
    scene = copy.deepcopy(scene)
    vertices, faces, uv = uv_sphere(**_SPHERE)
    sphere = obj_text(vertices, faces, uv=uv, comment="UV sphere, radius 1")
    files = {}
    height = int(np.clip(min(scene["camera"]["width"], scene["camera"]["height"]) // 8, 4, 32))
    width = 2 * height
    for k, obj in enumerate(scene["objects"]):
        if k and rng.random() < 0.5:
            continue
        mesh = obj["mesh"]
        bound = float(np.max(np.linalg.norm(dl.primitive_mesh(
            mesh["primitive"], {n: v for n, v in mesh.items() if n != "primitive"}).vertices,
            axis=1)))
        files["sphere.obj"] = sphere
        obj["mesh"] = {"file": "sphere.obj"}
        obj["scale"] = round(float(obj["scale"]) * bound, 4)
        material = scene["materials"][obj["material"]]
        name = obj["material"]
        files[f"{name}_diffuse.exr"] = random_texture(rng, (height, width))
        material["diffuse"] = {"texture": f"{name}_diffuse.exr"}
        if rng.random() < 0.5:
            level = rng.uniform(0.0, 1.0, (max(height // 4, 1), max(width // 4, 2), 1))
            files[f"{name}_specular.exr"] = level * np.asarray(material["specular"])
            material["specular"] = {"texture": f"{name}_specular.exr"}
        obj["name"] = f"textured_sphere{k}"
    return scene, files
