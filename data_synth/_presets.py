"""Named synthetic fitting problems, each exercising a different part of the lighting model.

Every preset is a scene file (a JSON dict, with its true materials), the mesh files it references
(OBJ text, written next to `scene.json`), and the capture it forces, if any.
"""

import copy
import dataclasses
import difflib
import math
from collections.abc import Callable, Sequence
from types import MappingProxyType

import difflight as dl

from ._capture import Capture
from ._meshes import (
    albedo_texture,
    blob,
    curved_sheet,
    obj_text,
    open_cylinder,
    specular_texture,
    torus_knot,
)


DEFAULT_SIZE = (256, 256)


def _camera(eye, look_at, *, fov_y_deg=40.0) -> dict:
    width, height = DEFAULT_SIZE
    return {
        "eye": list(eye), "look_at": list(look_at), "up": [0.0, 1.0, 0.0],
        "fov_y_deg": fov_y_deg, "width": width, "height": height,
    }


def _material(ambient, diffuse, specular, shininess, emission=(0.0, 0.0, 0.0)) -> dict:
    return {
        "ambient": list(ambient), "diffuse": list(diffuse), "specular": list(specular),
        "emission": list(emission), "shininess": shininess,
    }


def _directional(direction, color, *, specular=None) -> dict:
    return {
        "type": "directional", "direction": list(direction), "ambient": [0.0, 0.0, 0.0],
        "diffuse": list(color), "specular": list(color if specular is None else specular),
    }


def _point(position, color, attenuation, *, ambient=(0.0, 0.0, 0.0), specular=None) -> dict:
    return {
        "type": "point", "position": list(position), "attenuation": list(attenuation),
        "ambient": list(ambient), "diffuse": list(color),
        "specular": list(color if specular is None else specular),
    }


def _spot(position, direction, color, *, cutoff_deg, exponent, attenuation, ambient=(0, 0, 0)):
    return {
        "type": "spot", "position": list(position), "direction": list(direction),
        "cutoff_deg": cutoff_deg, "exponent": exponent, "attenuation": list(attenuation),
        "ambient": [float(a) for a in ambient], "diffuse": list(color), "specular": list(color),
    }


def _scene(camera, objects, materials, lights, **model) -> dict:
    return {
        "version": 1, "camera": camera, "objects": objects, "materials": materials,
        "lights": lights, "global_ambient": [0.1, 0.1, 0.1], "local_viewer": True,
        "background": [0.0, 0.0, 0.0], **model,
    }


def _sphere_and_torus_objects(materials: tuple[str, str], subdivisions: int,
                              sections: tuple[int, int]) -> list[dict]:
    """An icosphere beside a tilted torus, at the given tessellation."""
    return [
        {
            "name": "sphere", "mesh": {"primitive": "icosphere", "subdivisions": subdivisions},
            "translate": [-1.15, 0.0, 0.0], "material": materials[0],
        },
        {
            "name": "torus",
            "mesh": {
                "primitive": "torus", "major_radius": 0.75, "minor_radius": 0.3,
                "major_sections": sections[0], "minor_sections": sections[1],
            },
            "rotate_deg": [60.0, 0.0, 0.0], "translate": [1.2, 0.0, 0.0],
            "material": materials[1],
        },
    ]


def _sphere_and_torus(clay: dict, glaze: dict, lights: list, **model) -> dict:
    return _scene(
        _camera([0.0, 1.2, 6.5], [0.0, 0.0, 0.0]),
        _sphere_and_torus_objects(("clay", "glaze"), 4, (96, 48)),
        {"clay": clay, "glaze": glaze},
        lights,
        **model,
    )


def _default() -> dict:
    return _sphere_and_torus(
        _material([0.12, 0.05, 0.04], [0.65, 0.22, 0.15], [0.5, 0.45, 0.4], 40.0),
        _material([0.04, 0.07, 0.14], [0.12, 0.3, 0.65], [0.8, 0.8, 0.8], 150.0),
        [
            _directional([-0.4, -0.5, -1.0], [0.7, 0.7, 0.65]),
            # Attenuated per-light ambient varies over the image, unlike emission: the two are
            # then separable even from one view (emission is zero in the truth anyway).
            _point([-3.0, 2.5, 3.0], [0.9, 0.85, 0.8], [1.0, 0.05, 0.01], ambient=[0.1, 0.1, 0.1]),
            _point(
                [2.5, -1.5, 3.5], [0.35, 0.45, 0.7], [1.0, 0.1, 0.02], ambient=[0.05, 0.05, 0.08]
            ),
        ],
        global_ambient=[0.15, 0.15, 0.15],
    )


def _saturated() -> dict:
    return _sphere_and_torus(
        _material([0.1, 0.1, 0.1], [0.55, 0.35, 0.2], [0.9, 0.9, 0.9], 30.0),
        _material([0.05, 0.08, 0.1], [0.2, 0.45, 0.5], [1.0, 1.0, 1.0], 80.0),
        [
            # Bright enough that every highlight, and the brightest diffuse parts, exceed 1.
            _directional([-0.4, -0.5, -1.0], [1.0, 1.0, 0.95]),
            _point([-3.0, 2.5, 3.0], [1.2, 1.15, 1.1], [1.0, 0.05, 0.01], ambient=[0.1, 0.1, 0.1]),
        ],
        global_ambient=[0.2, 0.2, 0.2],
    )


def _spot_preset() -> dict:
    return _scene(
        _camera([0.0, 2.8, 6.0], [0.0, -0.4, 0.0]),
        [
            {
                "name": "floor", "mesh": {"primitive": "box", "extents": [8.0, 0.2, 8.0]},
                "translate": [0.0, -1.1, 0.0], "material": "floor",
            },
            {
                "name": "ball",
                "mesh": {"primitive": "uv_sphere", "radius": 0.8, "count": [64, 64]},
                "translate": [-0.9, -0.2, 0.0], "material": "plastic",
            },
            {
                "name": "can",
                "mesh": {"primitive": "cylinder", "radius": 0.5, "height": 1.6, "sections": 96},
                "rotate_deg": [90.0, 0.0, 0.0], "translate": [1.0, -0.2, -0.3], "material": "metal",
            },
        ],
        {
            "floor": _material([0.1, 0.1, 0.1], [0.6, 0.6, 0.55], [0.1, 0.1, 0.1], 10.0),
            "plastic": _material([0.08, 0.1, 0.04], [0.3, 0.55, 0.15], [0.6, 0.6, 0.6], 60.0),
            "metal": _material([0.06, 0.05, 0.04], [0.35, 0.3, 0.25], [0.9, 0.8, 0.6], 120.0),
        },
        [
            # Cones narrow enough that their edges (cutoff) and falloff (exponent) are in view.
            _spot(
                [-0.9, 3.5, 1.0], [0.0, -4.5, -1.0], [1.4, 1.2, 0.9], cutoff_deg=25.0,
                exponent=8.0, attenuation=[1.0, 0.02, 0.01],
            ),
            _spot(
                [2.0, 3.0, 2.0], [-1.0, -4.0, -2.3], [0.7, 0.8, 1.1], cutoff_deg=35.0,
                exponent=2.0, attenuation=[1.0, 0.05, 0.0], ambient=[0.05, 0.05, 0.05],
            ),
            _point([-2.5, 1.5, 3.0], [0.35, 0.35, 0.35], [0.5, 0.2, 0.05]),
        ],
        global_ambient=[0.05, 0.05, 0.05],
    )


def _glossy() -> dict:
    sphere = {"primitive": "icosphere", "subdivisions": 5}
    return _scene(
        _camera([0.0, 0.6, 5.3], [0.0, 0.0, 0.0]),
        [
            # The sharpest lobe sits on the largest sphere: a highlight's size in pixels is the
            # lobe's angular width times the sphere's radius in pixels.
            {
                "name": "big", "mesh": sphere, "scale": 1.35, "translate": [0.0, 0.4, -0.9],
                "material": "mirror",
            },
            {
                "name": "left", "mesh": sphere, "scale": 0.55, "translate": [-0.95, -0.8, 0.8],
                "material": "lacquer",
            },
            {
                "name": "right", "mesh": sphere, "scale": 0.55, "translate": [0.95, -0.8, 0.8],
                "material": "porcelain",
            },
        ],
        {
            "lacquer": _material([0.06, 0.01, 0.01], [0.5, 0.06, 0.05], [0.6, 0.6, 0.6], 500.0),
            "porcelain": _material([0.1, 0.1, 0.09], [0.8, 0.78, 0.7], [0.7, 0.7, 0.7], 1500.0),
            "mirror": _material([0.02, 0.02, 0.03], [0.05, 0.06, 0.08], [0.95, 0.95, 0.95], 5000.0),
        },
        [
            _directional([-0.5, -0.6, -1.0], [0.8, 0.8, 0.8]),
            _point([3.0, 2.0, 4.0], [0.9, 0.85, 0.8], [1.0, 0.02, 0.005]),
            _point([-3.5, -0.5, 3.5], [0.6, 0.7, 0.9], [1.0, 0.02, 0.005]),
        ],
    )


def _two_sided() -> dict:
    tube = {"mesh": {"file": "tube.obj"}, "material": "outside", "back_material": "inside"}
    scene = _scene(
        _camera([0.0, 3.0, 4.5], [0.0, 0.0, 0.0]),
        [{"name": "tube", **tube}],
        {
            "outside": _material([0.1, 0.06, 0.03], [0.6, 0.35, 0.15], [0.5, 0.5, 0.5], 50.0),
            "inside": _material([0.03, 0.06, 0.1], [0.15, 0.4, 0.6], [0.3, 0.3, 0.3], 20.0),
        },
        [
            # From above, into the tube; low in front and high behind, for highlights on the
            # outside in each view; from below, into the tube's lower end.
            _directional([-0.3, -0.8, -0.6], [0.6, 0.6, 0.6]),
            _point([1.5, -1.2, 3.5], [0.8, 0.8, 0.75], [1.0, 0.05, 0.02]),
            _point([-1.2, 1.5, -3.5], [0.7, 0.75, 0.8], [1.0, 0.05, 0.02]),
            _point([-0.5, -3.0, -1.5], [0.6, 0.6, 0.7], [1.0, 0.05, 0.02]),
        ],
        two_sided=True,
    )
    # Seen from above-front and from below-behind: each view sees the outside and, through an
    # open end, the inside (the back faces).
    scene["views"] = [
        {"camera": _camera([0.0, 3.0, 4.5], [0.0, 0.0, 0.0])},
        {"camera": _camera([0.8, -2.8, -4.4], [0.0, 0.0, 0.0])},
    ]
    return scene


def _two_sided_files(size: Sequence[int]) -> dict[str, str]:
    v, f = open_cylinder(radius=0.8, height=1.8)
    return {"tube.obj": obj_text(v, f, comment="open cylinder (no caps), radius 0.8, height 1.8")}


def _low_poly(shading: str) -> dict:
    if shading == "gouraud":
        # Coarse meshes, so that per-vertex lighting visibly differs from per-pixel lighting.
        objects = _sphere_and_torus_objects(("a", "b"), 2, (24, 12))
    else:
        objects = [
            {
                "name": "gem", "mesh": {"primitive": "icosphere", "subdivisions": 1},
                "translate": [-1.2, 0.1, 0.0], "material": "a",
            },
            {
                "name": "box", "mesh": {"primitive": "box", "extents": [1.1, 1.1, 1.1]},
                "rotate_deg": [15.0, 20.0, 0.0], "translate": [1.2, 0.1, 0.0],
                "material": "b",
            },
        ]
    return _scene(
        _camera([0.0, 1.2, 6.5], [0.0, 0.0, 0.0]),
        objects,
        {
            "a": _material([0.1, 0.08, 0.02], [0.6, 0.5, 0.12], [0.5, 0.5, 0.5], 20.0),
            "b": _material([0.03, 0.08, 0.06], [0.15, 0.55, 0.4], [0.7, 0.7, 0.7], 60.0),
        },
        [
            _directional([-0.4, -0.5, -1.0], [0.7, 0.7, 0.7]),
            _point([-3.0, 2.5, 3.0], [0.7, 0.65, 0.6], [1.0, 0.05, 0.01]),
            _point([3.0, -1.0, 3.0], [0.4, 0.45, 0.6], [1.0, 0.05, 0.01]),
        ],
        shading=shading,
    )


def _multi_light() -> dict:
    scene = _scene(
        _camera([0.0, 1.2, 6.5], [0.0, 0.0, 0.0]),
        [
            {
                "name": "sphere", "mesh": {"primitive": "icosphere", "subdivisions": 4},
                "translate": [-1.15, 0.0, 0.0], "material": "glow",
            },
            {
                "name": "box", "mesh": {"primitive": "box", "extents": [1.3, 1.3, 1.3]},
                "rotate_deg": [20.0, 35.0, 0.0], "translate": [1.2, 0.0, 0.0], "material": "tile",
            },
        ],
        {
            # Nonzero emission: with several global ambients and light setups, the constant
            # e_m and the ambient-scaled a_m * a_global can be told apart.
            "glow": _material(
                [0.15, 0.1, 0.05], [0.6, 0.4, 0.2], [0.5, 0.5, 0.5], 40.0, [0.05, 0.02, 0.0]
            ),
            "tile": _material(
                [0.05, 0.1, 0.15], [0.2, 0.4, 0.6], [0.7, 0.7, 0.7], 90.0, [0.0, 0.02, 0.06]
            ),
        },
        [],
    )
    del scene["lights"], scene["global_ambient"]
    scene["views"] = [
        {
            "lights": [
                _directional([-0.4, -0.5, -1.0], [0.8, 0.8, 0.8]),
                _point([-3.0, 2.5, 3.0], [0.6, 0.6, 0.6], [1.0, 0.05, 0.01]),
            ],
            "global_ambient": [0.2, 0.2, 0.2],
        },
        {
            "lights": [
                _point([3.0, 2.0, 3.0], [0.9, 0.8, 0.7], [1.0, 0.1, 0.02]),
                _point([-2.0, -2.0, 3.0], [0.4, 0.5, 0.8], [1.0, 0.1, 0.02]),
            ],
            "global_ambient": [0.0, 0.0, 0.0],
        },
        {
            "lights": [
                _spot(
                    [0.0, 4.0, 3.0], [0.0, -4.0, -3.0], [1.0, 0.9, 0.8], cutoff_deg=30.0,
                    exponent=4.0, attenuation=[1.0, 0.02, 0.0],
                ),
                _directional([0.6, -0.2, -1.0], [0.3, 0.3, 0.4]),
            ],
            "global_ambient": [0.5, 0.5, 0.5],
        },
        {
            "lights": [_directional([0.2, -0.8, -0.6], [0.5, 0.45, 0.4])],
            "global_ambient": [0.4, 0.2, 0.1],
        },
    ]
    return scene


def _mesh_file() -> dict:
    return _scene(
        _camera([0.0, 0.8, 7.8], [0.0, -0.2, 0.0]),
        [
            {"name": "knot", "mesh": {"file": "knot.obj"}, "translate": [0.0, 0.35, 0.0],
             "material": "gold"},
            {"name": "blob", "mesh": {"file": "blob.obj"}, "scale": 0.7,
             "rotate_deg": [0.0, 30.0, 0.0], "translate": [-1.9, -1.0, 0.3], "material": "jade"},
            {"name": "pebble", "mesh": {"file": "blob.obj"}, "scale": 0.55,
             "rotate_deg": [20.0, -60.0, 0.0], "translate": [1.9, -1.05, 0.3],
             "material": "slate"},
        ],
        {
            "gold": _material([0.1, 0.08, 0.02], [0.5, 0.38, 0.1], [0.9, 0.75, 0.4], 80.0),
            "jade": _material([0.03, 0.1, 0.06], [0.15, 0.5, 0.3], [0.4, 0.5, 0.45], 25.0),
            "slate": _material([0.06, 0.06, 0.07], [0.3, 0.3, 0.35], [0.2, 0.2, 0.2], 8.0),
        },
        [
            _directional([-0.4, -0.5, -1.0], [0.7, 0.7, 0.65]),
            _point([3.0, 3.0, 4.0], [0.8, 0.8, 0.8], [1.0, 0.03, 0.01]),
            _spot(
                [-3.0, 1.0, 4.0], [3.0, -1.5, -4.0], [0.6, 0.6, 0.7], cutoff_deg=40.0,
                exponent=3.0, attenuation=[1.0, 0.02, 0.0],
            ),
        ],
    )


def _mesh_file_files(size: Sequence[int]) -> dict[str, str]:
    knot_v, knot_f = torus_knot()
    blob_v, blob_f = blob()
    return {
        "knot.obj": obj_text(knot_v, knot_f, comment="(2, 3) torus knot tube"),
        "blob.obj": obj_text(blob_v, blob_f, comment="bumpy sphere, radius 1"),
    }




def _textured() -> dict:
    # A bent sheet filling each view, so every texel of the 256x256 colour texture is seen
    # by about one pixel per view: four views from around its front, each under its own
    # lights (so the ambient colour is told apart from the colour texture).
    eye = lambda az, el: [3.6 * math.sin(math.radians(az)) * math.cos(math.radians(el)),
                          3.6 * math.sin(math.radians(el)),
                          3.6 * math.cos(math.radians(az)) * math.cos(math.radians(el)) - 0.4]
    look = [0.0, 0.0, -0.4]
    setups = [
        [_directional([-0.3, -0.4, -1.0], [0.8, 0.8, 0.8]),
         _point([1.2, 1.0, 1.6], [0.5, 0.5, 0.5], [1.0, 0.0, 0.05])],
        [_directional([0.4, -0.2, -1.0], [0.6, 0.6, 0.6]),
         _point([-1.0, -0.8, 1.8], [0.7, 0.7, 0.7], [1.0, 0.0, 0.05])],
        [_directional([0.0, 0.5, -1.0], [0.9, 0.9, 0.9])],
        [_point([0.3, 1.4, 1.4], [0.9, 0.9, 0.9], [1.0, 0.0, 0.03]),
         _directional([-0.6, 0.3, -1.0], [0.3, 0.3, 0.3])],
    ]
    scene = _scene(
        _camera(eye(0.0, 0.0), look, fov_y_deg=34.0),
        [{"name": "sheet", "mesh": {"file": "sheet.obj"}, "material": "print"}],
        {"print": {"ambient": [0.05, 0.05, 0.05], "diffuse": {"texture": "albedo.exr"},
                   "specular": {"texture": "gloss.exr"}, "emission": [0.0, 0.0, 0.0],
                   "shininess": 40.0}},
        [],
    )
    del scene["lights"]
    scene["views"] = [
        {"camera": _camera(eye(az, el), look, fov_y_deg=34.0), "lights": lights}
        for (az, el), lights in zip([(-14.0, 8.0), (14.0, 8.0), (-10.0, -9.0), (12.0, -7.0)],
                                    setups)
    ]
    return scene


def _textured_files(size: Sequence[int]) -> dict:
    """The sheet, and textures sized to the views (`size`): the colour texture as large as a
    view (each texel seen by about one pixel per view: 256x256 at the default size), the
    specular one 8x coarser."""
    side = max(min(size), 8)
    vertices, faces, uv = curved_sheet()
    return {
        "sheet.obj": obj_text(vertices, faces, uv=uv, comment="bent sheet, 2 x 2, UV mapped"),
        "albedo.exr": albedo_texture((side, side)),
        "gloss.exr": specular_texture((side // 8, side // 8)),
    }


@dataclasses.dataclass(frozen=True)
class _Preset:
    description: str
    scene: Callable[[], dict]
    # The files the scene references, for the views' (width, height).
    files: Callable[[Sequence[int]], dict] = lambda size: {}
    clipped: bool = False


_PRESETS = {
    "default": _Preset(
        "sphere and torus, two materials, one directional and two attenuated point lights",
        _default,
    ),
    "spot": _Preset(
        "three materials on a floor, ball and can, lit by two spot lights and a point light",
        _spot_preset,
    ),
    "glossy": _Preset(
        "three finely tessellated spheres with shininess 500, 1500 and 5000 (narrow highlights)",
        _glossy,
    ),
    "saturated": _Preset(
        "LDR 8-bit target whose highlights clip at 1 (sphere and torus under bright lights)",
        _saturated,
        clipped=True,
    ),
    "two_sided": _Preset(
        "open tube (OBJ) with outside and inside materials, two views, two-sided lighting",
        _two_sided,
        _two_sided_files,
    ),
    "gouraud": _Preset(
        "coarse sphere and torus with Gouraud (per-vertex) shading", lambda: _low_poly("gouraud")
    ),
    "flat": _Preset("faceted icosahedron and box with flat shading", lambda: _low_poly("flat")),
    "multi_light": _Preset(
        "sphere and box under four lighting setups (views); materials with nonzero emission",
        _multi_light,
    ),
    "mesh_file": _Preset(
        "knot and two bumpy blobs loaded from OBJ files, three materials", _mesh_file,
        _mesh_file_files,
    ),
    "textured": _Preset(
        "UV-mapped bent sheet (OBJ) with a 256x256 colour texture and a 32x32 specular "
        "texture, four views under their own lights", _textured, _textured_files,
    ),
}

PRESETS = MappingProxyType({name: p.description for name, p in _PRESETS.items()})


def _get(name: str) -> _Preset:
    if name not in _PRESETS:
        close = difflib.get_close_matches(str(name), list(_PRESETS), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise dl.InputError(
            f"unknown preset {name!r}{hint}; expected one of {', '.join(_PRESETS)}"
        )
    return _PRESETS[name]


def with_size(scene: dict, size: Sequence[int] | None) -> dict:
    """A copy of a scene dict with every camera (top level and per view) set to `size`.

    **Arguments:**

    - `scene`: a scene file's JSON dict.
    - `size`: `(width, height)` in pixels, or `None` to leave the cameras as they are.

    **Returns:**

    A new dict; `scene` is not modified.
    """
    scene = copy.deepcopy(scene)
    if size is None:
        return scene
    width, height = (int(n) for n in size)
    if width < 1 or height < 1:
        raise dl.InputError(f"size must be two positive integers (width, height), got {size}")
    cameras = [scene["camera"]] + [v["camera"] for v in scene.get("views", []) if "camera" in v]
    for camera in cameras:
        camera["width"], camera["height"] = width, height
    return scene


def preset_scene(name: str, *, size: Sequence[int] | None = None) -> dict:
    """The scene file (JSON dict, true materials included) of a preset.

    Presets that load meshes reference them by relative path (`"file": "tube.obj"`); their text
    is `preset_files(name)`, and `write_preset` writes both.

    **Arguments:**

    - `name`: a key of `PRESETS`.
    - `size`: `(width, height)` overriding every view's camera (default 256x256). Keyword only
        argument.

    **Returns:**

    A fresh dict (safe to modify).

    **Raises:**

    `difflight.InputError` for an unknown name.
    """
    return with_size(_get(name).scene(), size)


def preset_files(name: str, *, size: Sequence[int] | None = None) -> dict:
    """The files a preset's scene references, for views of `size` (default 256x256):
    relative file name -> OBJ text, or a linear `(H, W, 3)` array for a texture image (maybe
    none)."""
    return _get(name).files(DEFAULT_SIZE if size is None else tuple(size))


def preset_capture(name: str, *, capture: Capture = Capture()) -> Capture:
    """The capture a preset actually uses: `capture`, except that `saturated` always clips.

    `saturated` forces `clip=True` and, unless `capture.bits` is set, `bits=8`.
    """
    if _get(name).clipped:
        return dataclasses.replace(capture, clip=True, bits=capture.bits or 8)
    return capture


def more_views(scene: dict, count: int) -> dict:
    """A copy of a scene dict with `count` views: its own views first, then copies of them in
    turn seen from other places (turned about the vertical axis by 7°, 14°, ... alternately
    left and right, and raised or lowered), each keeping its lights.

    **Arguments:**

    - `scene`: a scene file's JSON dict with `views` (each with a `camera`).
    - `count`: the views wanted, at least as many as `scene` has.

    **Returns:**

    A new dict; `scene` is not modified.
    """
    scene = copy.deepcopy(scene)
    views = scene.get("views", [])
    if not views or count < len(views):
        raise dl.InputError(f"more_views: wants at least the scene's {len(views)} views "
                            f"(and one), got {count}")
    own = len(views)
    for k in range(count - own):
        moved = copy.deepcopy(views[k % own])
        x, y, z = moved["camera"]["eye"]
        turn = math.radians(7.0 * (1 + k // own) * (-1) ** k)
        moved["camera"]["eye"] = [x * math.cos(turn) - z * math.sin(turn), y * (0.6 + 0.1 * k),
                                  x * math.sin(turn) + z * math.cos(turn)]
        views.append(moved)
    return scene
