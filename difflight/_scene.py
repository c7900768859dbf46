"""Scene files (JSON): a whole fitting setup loaded into typed objects.

Every field is checked: unknown fields are errors (with a suggestion for a likely typo), values
are range-checked, and each error is one line naming the file and the field's path, e.g.
`scene.json: materials.red.shininess: must be >= 0, got -3`.
"""

import dataclasses
import difflib
import functools
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import Camera
from ._errors import InputError, InputNote
from ._light import AbstractLight, DirectionalLight, PointLight, SpotLight
from ._limits import RENDER_BYTES_PER_PIXEL, Budget, json_depth_error
from ._material import Material, stack_materials
from ._model import SHADING_MODES, SPECULAR_MODELS, LightingModel
from ._mtl import MtlMaterial, read_mtl
from ._texture import FILTERS, WRAP_MODES, MaterialTextures, Texture


# Rendering and float32 fits compute in float32: a larger number would become inf there.
_FLOAT32_MAX = 3.4028234663852886e38
_TOP_FIELDS = {
    "version", "camera", "objects", "materials", "lights", "global_ambient", "local_viewer",
    "two_sided", "specular_model", "shading", "background", "views", "separate_specular",
    "clamp_vertex_color", "gltf",
}
_CAMERA_FIELDS = {
    "eye", "look_at", "up", "fov_y_deg", "width", "height", "projection", "ortho_height",
}
_OBJECT_FIELDS = {
    "name", "mesh", "translate", "rotate_deg", "scale", "material", "back_material", "normals",
}
_MATERIAL_FIELDS = {"ambient", "diffuse", "specular", "emission", "shininess"}
_TEXTURE_FIELDS = {"texture", "wrap", "filter"}
_LIGHT_FIELDS = {
    "directional": {"type", "direction", "ambient", "diffuse", "specular"},
    "point": {"type", "position", "attenuation", "ambient", "diffuse", "specular"},
    "spot": {
        "type", "position", "direction", "cutoff_deg", "exponent", "attenuation", "ambient",
        "diffuse", "specular",
    },
}
_VIEW_FIELDS = {"camera", "lights", "global_ambient", "target"}
_GLTF_FIELDS = {"file", "camera", "light_scale"}
_NORMAL_MODES = ("file", "smooth", "flat")
_MATERIAL_DEFAULTS = {
    "ambient": (0.2, 0.2, 0.2), "diffuse": (0.8, 0.8, 0.8), "specular": (0.0, 0.0, 0.0),
    "emission": (0.0, 0.0, 0.0), "shininess": 0.0,
}


class _Reader:
    """Typed access to a JSON value with its path, so every error names the field."""

    def __init__(self, file: str, budget: Budget | None = None, folder: Path | None = None):
        self.file = file
        self.budget = budget  # what the scene's meshes and frames will take
        self.folder = Path(".") if folder is None else folder  # relative paths start here

    def fail(self, where: str, message: str):
        # Names come from the file and may hold newlines: keep the error on one line.
        text = f"{self.file}: {where}: {message}"
        raise InputError(text.replace("\r", "\\r").replace("\n", "\\n"))

    def fields(self, value: Any, where: str, allowed: set[str], required=()) -> dict:
        if not isinstance(value, dict):
            self.fail(where, f"must be an object, got {type(value).__name__}")
        for key in value:
            if key not in allowed:
                close = difflib.get_close_matches(str(key), sorted(allowed), n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                self.fail(where, f"unknown field {key!r}{hint}")
        for key in required:
            if key not in value:
                self.fail(where, f"missing required field '{key}'")
        return value

    def number(self, value: Any, where: str, *, low=None, high=None) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(where, f"must be a number, got {json.dumps(value)}")
        try:
            value = float(value)
        except OverflowError:
            self.fail(where, "must be finite, got a number too large for a float")
        if not math.isfinite(value):
            self.fail(where, f"must be finite, got {value}")
        if abs(value) > _FLOAT32_MAX:
            self.fail(where, f"must be within the float32 range (|x| <= 3.4e38), got {value}")
        if low is not None and value < low:
            self.fail(where, f"must be >= {low}, got {value}")
        if high is not None and value > high:
            self.fail(where, f"must be <= {high}, got {value}")
        return float(value)

    def integer(self, value: Any, where: str, *, low: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            self.fail(where, f"must be an integer >= {low}, got {json.dumps(value)}")
        return value

    def vector(self, value: Any, where: str, *, nonnegative=False, nonzero=False):
        if not isinstance(value, list) or len(value) != 3:
            self.fail(where, f"must be a list of 3 numbers, got {json.dumps(value)}")
        v = tuple(
            self.number(x, f"{where}[{i}]", low=0.0 if nonnegative else None)
            for i, x in enumerate(value)
        )
        if nonzero and not any(v):
            self.fail(where, "must be a non-zero vector")
        return v

    def color(self, value: Any, where: str):
        return self.vector(value, where, nonnegative=True)

    def boolean(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            self.fail(where, f"must be true or false, got {json.dumps(value)}")
        return value

    def choice(self, value: Any, where: str, options) -> str:
        if value not in options:
            close = difflib.get_close_matches(str(value), options, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            self.fail(where, f"must be one of {', '.join(options)}, got {json.dumps(value)}{hint}")
        return value

    def string(self, value: Any, where: str) -> str:
        if not isinstance(value, str) or not value:
            self.fail(where, f"must be a non-empty string, got {json.dumps(value)}")
        return value


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """One object: its world-space mesh, material names and normal mode. `material` is one
    name, or with `face_group` (an OBJ whose `usemtl` groups take their materials from its
    MTL) one name per group, face `k` showing `material[face_group[k]]`. `vertex_normals`:
    `(V, 3)` world-space normals the object is shaded with (`RasterObject.vertex_normals`),
    or `None` for the rasterizer's own."""

    name: str
    mesh: Any  # trimesh.Trimesh, in world space
    material: str | tuple[str, ...]
    back_material: str | None
    normals: str  # "file", "smooth" or "flat"
    face_group: np.ndarray | None = None
    vertex_normals: np.ndarray | None = None

    @property
    def material_names(self) -> tuple[str, ...]:
        """Every material the object shows (front and back)."""
        front = (self.material,) if self.face_group is None else tuple(
            self.material[g] for g in np.unique(self.face_group))
        return front + (() if self.back_material is None else (self.back_material,))


@dataclasses.dataclass(frozen=True)
class View:
    """One capture: a camera, its lights and ambient, and optionally the target image's path."""

    camera: Camera
    lights: tuple[AbstractLight, ...]
    model: LightingModel
    target: Path | None


@dataclasses.dataclass(frozen=True)
class Scene:
    """A loaded scene file. `materials` is a stack in the order of `material_names`;
    `textures` its textured colour fields (a textured field's colour in `materials` is the
    texture's mean, for reports: the texture replaces it in renders and fits)."""

    path: Path | None
    objects: tuple[SceneObject, ...]
    material_names: tuple[str, ...]
    materials: Material
    views: tuple[View, ...]
    background: tuple[float, float, float]
    textures: MaterialTextures = MaterialTextures()

    def material_index(self, name: str) -> int:
        return self.material_names.index(name)

    def raster_objects(self) -> list:
        """The objects as `RasterObject`s for `rasterize`."""
        from ._raster import RasterObject, mesh_uv

        out = []
        for obj in self.objects:
            back = obj.back_material
            if obj.face_group is None:
                material = self.material_index(obj.material)
            else:  # a group no face draws from (faces before any usemtl) has no material
                lookup = np.full(len(obj.material), -1, np.int64)
                for g in np.unique(obj.face_group):
                    lookup[g] = self.material_index(obj.material[g])
                material = lookup[obj.face_group]
            out.append(
                RasterObject(
                    mesh=obj.mesh,
                    material=material,
                    back_material=None if back is None else self.material_index(back),
                    flat=obj.normals == "flat",
                    vertex_normals=obj.vertex_normals,
                    uv=mesh_uv(obj.mesh),
                )
            )
        return out

    def gbuffers(self) -> list:
        """One G-buffer per view (geometry only; materials and lights are not needed).

        Rasterized on the first call and shared by later ones (a second fit of the scene,
        to another target, skips the geometry): treat the buffers as read-only."""
        return list(self._gbuffers)

    @functools.cached_property
    def _gbuffers(self) -> tuple:
        from ._raster import rasterize

        return tuple(
            rasterize(self.raster_objects(), view.camera)
            for view in self.views
        )

    def render(self, materials: Material | None = None,
               textures: MaterialTextures | None = None) -> list[np.ndarray]:
        """Render every view with `materials` and `textures` (default: the scene's):
        `(H, W, 3)` linear HDR."""
        from ._shade import shade_gbuffer

        materials = as_default_float(self.materials if materials is None else materials)
        textures = as_default_float(self.textures if textures is None else textures)
        return [
            np.asarray(
                shade_gbuffer(
                    g, view.camera, materials, as_default_float(view.lights),
                    as_default_float(view.model), background=self.background,
                    textures=textures,
                )
            )
            for g, view in zip(self.gbuffers(), self.views)
        ]


def _camera(r: _Reader, value, where: str) -> Camera:
    r.fields(value, where, _CAMERA_FIELDS, required=("eye", "look_at", "width", "height"))
    projection = r.choice(
        value.get("projection", "perspective"), f"{where}.projection",
        ("perspective", "orthographic"),
    )
    kwargs = dict(
        eye=r.vector(value["eye"], f"{where}.eye"),
        look_at=r.vector(value["look_at"], f"{where}.look_at"),
        up=r.vector(value.get("up", [0, 1, 0]), f"{where}.up", nonzero=True),
        width=r.integer(value["width"], f"{where}.width", low=1),
        height=r.integer(value["height"], f"{where}.height", low=1),
        projection=projection,
    )
    if "fov_y_deg" in value:
        fov = r.number(value["fov_y_deg"], f"{where}.fov_y_deg", low=0.0, high=180.0)
        if not 0.0 < fov < 180.0:
            r.fail(f"{where}.fov_y_deg", f"must be in (0, 180), got {fov}")
        kwargs["fov_y_deg"] = fov
    if "ortho_height" in value:
        kwargs["ortho_height"] = r.number(value["ortho_height"], f"{where}.ortho_height", low=0.0)
    try:
        return Camera(**kwargs)
    except InputError as e:
        r.fail(where, str(e))


def _texture(r: _Reader, value: dict, where: str) -> Texture:
    from ._io import read_image

    r.fields(value, where, _TEXTURE_FIELDS, required=("texture",))
    path = Path(r.string(value["texture"], f"{where}.texture"))
    path = path if path.is_absolute() else r.folder / path
    wrap = r.choice(value.get("wrap", "repeat"), f"{where}.wrap", WRAP_MODES)
    filter = r.choice(value.get("filter", "linear"), f"{where}.filter", FILTERS)
    try:
        # 8/16-bit files are sRGB-decoded, float ones (EXR, HDR, float TIFF) linear, as
        # targets are.
        image = read_image(path, max_memory=None if r.budget is None else r.budget.limit)
        if r.budget is not None:
            h, w = image.pixels.shape[:2]
            r.budget.add(f"a {w}x{h} texture", w * h * 3 * 8 * 4)
    except InputError as e:
        r.fail(f"{where}.texture", str(e))
    return Texture(np.asarray(image.pixels, np.float64), wrap=wrap, filter=filter)


def _stated_fields(r: _Reader, value, where: str) -> dict:
    """A `materials` entry's fields, checked: only those it states."""
    r.fields(value, where, _MATERIAL_FIELDS)
    fields = {}
    for name in _MATERIAL_DEFAULTS:
        if name not in value:
            continue
        if name == "shininess":
            fields[name] = r.number(value[name], f"{where}.shininess", low=0.0)
        elif isinstance(value[name], dict):
            fields[name] = _texture(r, value[name], f"{where}.{name}")
        else:
            fields[name] = r.color(value[name], f"{where}.{name}")
    return fields


def merge_material_fields(file_fields: dict, scene_fields: dict
                          ) -> tuple[Material, dict[str, Texture]]:
    """One material from what a mesh file and a scene file say of it, field by field.

    **Arguments:**

    - `file_fields`: the fields the mesh file's material of that name states (an MTL's `Kd`
      as `diffuse`, ...), only those it states: field -> RGB, `Texture`, or for `shininess`
      a number.
    - `scene_fields`: the fields the scene file's `materials` entry of that name states, in
      the same form; each replaces the file's.

    **Returns:** the `Material` (a textured field as its texture's mean) and its textures by
    field. A field neither states takes GL's default (ambient 0.2, diffuse 0.8, specular,
    emission and shininess 0).
    """
    return _with_textures({**_MATERIAL_DEFAULTS, **file_fields, **scene_fields})


def _with_textures(fields: dict) -> tuple[Material, dict[str, Texture]]:
    """A material from its checked fields (an RGB, or a `Texture` for a textured colour
    field), and its textures by field."""
    textures = {k: v for k, v in fields.items() if isinstance(v, Texture)}
    # The colour a report shows for a textured field: the texture's mean.
    colors = {k: np.asarray(v.texels).mean(axis=(0, 1)) if k in textures else v
              for k, v in fields.items()}
    return Material(**{k: jnp.asarray(v) for k, v in colors.items()}), textures


def _material_entries(r: _Reader, value, where: str) -> dict[str, dict]:
    """A `materials` block: name -> the fields its entry states (`_stated_fields`)."""
    if not isinstance(value, dict) or not value:
        r.fail(where, "must be an object naming at least one material")
    return {name: _stated_fields(r, v, f"{where}.{name}") for name, v in value.items()}


def _materials(stated: dict[str, dict], file_fields: dict[str, dict]
               ) -> tuple[dict[str, Material], MaterialTextures]:
    """The scene's materials (its own entries first, then those only mesh files give), each
    merged field by field with the mesh file's material of its name (`file_fields`)."""
    materials, textures, slots = {}, [], []
    for index, name in enumerate([*stated, *(n for n in file_fields if n not in stated)]):
        materials[name], own = merge_material_fields(file_fields.get(name, {}),
                                                     stated.get(name, {}))
        for field, texture in own.items():
            textures.append(texture)
            slots.append((index, field))
    return materials, MaterialTextures(tuple(textures), tuple(m for m, _ in slots),
                                       tuple(f for _, f in slots))


def parse_materials(block: Any, *, file: str = "<materials>",
                    folder: Path | None = None) -> dict[str, Material]:
    """A scene file's `materials` block (name -> fields) as `Material`s, GL defaults filled in
    (a textured field, read relative to `folder`, as its texture's mean colour)."""
    return parse_material_textures(block, file=file, folder=folder)[0]


def parse_material_textures(block: Any, *, file: str = "<materials>", folder: Path | None = None
                            ) -> tuple[dict[str, Material], dict[str, dict[str, Texture]]]:
    """`parse_materials`, and the textures of the textured fields: `{name: {field:
    Texture}}` (only the materials that have one)."""
    with jax.enable_x64(True):
        materials, slots = _materials(
            _material_entries(_Reader(file, folder=folder), block, "materials"), {})
    names = list(materials)
    textures: dict[str, dict[str, Texture]] = {}
    for texture, m, field in zip(slots.textures, slots.materials, slots.fields):
        textures.setdefault(names[m], {})[field] = texture
    return materials, textures


def as_default_float(tree):
    """Cast a pytree's floating arrays to the current default float (float32 unless x64)."""
    dtype = jnp.result_type(float)
    return jax.tree.map(
        lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x,
        tree,
    )


def _light(r: _Reader, value, where: str, index: int) -> AbstractLight:
    if not isinstance(value, dict):
        r.fail(where, "must be an object")
    kind = r.choice(value.get("type"), f"{where}.type", tuple(_LIGHT_FIELDS))
    r.fields(value, where, _LIGHT_FIELDS[kind])
    # GL's defaults: light 0 is white (diffuse and specular), every other light black.
    white_default = [1.0, 1.0, 1.0] if index == 0 else [0.0, 0.0, 0.0]
    colors = dict(
        ambient=r.color(value.get("ambient", [0, 0, 0]), f"{where}.ambient"),
        diffuse=r.color(value.get("diffuse", white_default), f"{where}.diffuse"),
        specular=r.color(value.get("specular", white_default), f"{where}.specular"),
    )
    if kind == "directional":
        if "direction" not in value:
            r.fail(where, "missing required field 'direction'")
        return DirectionalLight(
            direction=r.vector(value["direction"], f"{where}.direction", nonzero=True), **colors
        )
    if "position" not in value:
        r.fail(where, "missing required field 'position'")
    position = r.vector(value["position"], f"{where}.position")
    attenuation = r.vector(
        value.get("attenuation", [1, 0, 0]), f"{where}.attenuation", nonnegative=True
    )
    if not any(attenuation):
        r.fail(f"{where}.attenuation", "must not be all zero (the light would be infinite)")
    if kind == "point":
        return PointLight(position=position, attenuation=attenuation, **colors)
    if "direction" not in value:
        r.fail(where, "missing required field 'direction'")
    cutoff = r.number(value.get("cutoff_deg", 180.0), f"{where}.cutoff_deg", low=0.0)
    if not (cutoff <= 90.0 or cutoff == 180.0):
        r.fail(f"{where}.cutoff_deg", f"must be in [0, 90] or exactly 180, got {cutoff}")
    return SpotLight(
        position=position,
        direction=r.vector(value["direction"], f"{where}.direction", nonzero=True),
        cutoff_deg=cutoff,
        exponent=r.number(value.get("exponent", 0.0), f"{where}.exponent", low=0.0),
        attenuation=attenuation,
        **colors,
    )


def _lights(r: _Reader, value, where: str) -> tuple[AbstractLight, ...]:
    if not isinstance(value, list):
        r.fail(where, "must be a list of lights")
    return tuple(_light(r, v, f"{where}[{i}]", i) for i, v in enumerate(value))


def _mesh(r: _Reader, value, where: str, folder: Path):
    """The object's mesh as a `LoadedMesh` (a primitive has no groups and no normals)."""
    from ._raster import LoadedMesh, load_mesh_groups, primitive_mesh

    if not isinstance(value, dict):
        r.fail(where, "must be an object with 'primitive' or 'file'")
    if ("primitive" in value) == ("file" in value):
        r.fail(where, "needs exactly one of 'primitive' or 'file'")
    if "file" in value:
        r.fields(value, where, {"file", "part"})
        path = Path(r.string(value["file"], f"{where}.file"))
        path = path if path.is_absolute() else folder / path
        part = r.string(value["part"], f"{where}.part") if "part" in value else None
        try:
            return load_mesh_groups(path, part=part, budget=r.budget)
        except InputError as e:
            about_part = any(f": {m}" in str(e) for m in ("no part named", f"part {part!r}"))
            r.fail(f"{where}.part" if about_part else f"{where}.file", str(e))
    params = {k: v for k, v in value.items() if k != "primitive"}
    try:
        return LoadedMesh(primitive_mesh(r.string(value["primitive"], f"{where}.primitive"),
                                         params, budget=r.budget), None, None)
    except InputError as e:
        r.fail(where, str(e))


class _MtlMaterials:
    """The materials an OBJ's MTL libraries give its `usemtl` groups, gathered over a scene
    (each library read once; one name from two libraries must mean one material)."""

    def __init__(self, r: _Reader):
        self.r = r
        self.libraries: dict[Path, dict] = {}
        self.used: dict[str, tuple[dict, MtlMaterial]] = {}  # name -> (fields, as read)

    def get(self, name: str, libraries: tuple[Path, ...], where: str, *, required: bool):
        """Look `name` up in `libraries`; `required`: it must be there (the scene's
        `materials` do not name it)."""
        r = self.r
        for path in libraries:
            if path not in self.libraries:
                try:
                    self.libraries[path] = read_mtl(path)
                except InputError as e:
                    r.fail(where, str(e))
            found = self.libraries[path].get(name)
            if found is None:
                continue
            if name in self.used:
                first = self.used[name][1]
                if not isinstance(first, MtlMaterial) or (
                        first.colors, first.maps, first.shininess, first.illum) != (
                        found.colors, found.maps, found.shininess, found.illum):
                    r.fail(where, f"material '{name}' of {path} differs from the one of that "
                                  f"name in {getattr(first, 'file', first)}: rename one "
                                  "(usemtl and newmtl)")
            else:
                self.used[name] = (self._fields(found, where), found)
            return
        if required:
            named = ", ".join(str(p) for p in libraries) if libraries else "no MTL file (mtllib)"
            r.fail(where, f"usemtl '{name}' is in neither the scene's materials nor {named}")

    def add(self, name: str, fields: dict, source: Path, where: str):
        """A material a mesh file gives by its fields (a glTF's, `GltfScene.materials`)."""
        if name not in self.used:
            self.used[name] = (fields, source)
        elif self.used[name][1] != source:
            self.r.fail(where, f"material '{name}' of {source} has the name of one in "
                               f"{getattr(self.used[name][1], 'file', self.used[name][1])}: "
                               "rename one")

    def _fields(self, m: MtlMaterial, where: str) -> dict:
        """The material fields the MTL material states (after `illum`, see `difflight._mtl`)."""
        colors, maps = m.fields()
        where = f"{where}: {m.file} line {m.line} (newmtl {m.name})"
        fields = {}
        for name in _MATERIAL_DEFAULTS:
            if name in maps:
                texture = _texture(self.r, {"texture": str(maps[name].path),
                                            "wrap": maps[name].wrap}, f"{where}: map_{name}")
                if name in colors:  # a map is multiplied by its colour statement
                    texture = texture.with_texels(np.asarray(texture.texels)
                                                  * np.asarray(colors[name]))
                fields[name] = texture
            elif name in colors:
                fields[name] = colors[name]
        if m.shininess is not None:
            fields["shininess"] = m.shininess
        return fields

    def notes(self, stated: dict[str, dict]) -> list[str]:
        """One line per material that takes ambient 1 from `Ka 1 1 1`, as Blender writes for
        every material (it has no ambient colour): under GL's global ambient 0.2 it brightens
        by 0.2 times that."""
        return [f"{m.file} line {m.line} (newmtl {name}): ambient 1 1 1 comes from "
                "'Ka 1 1 1' (Blender writes it for every material), so the global ambient "
                f"adds in full; set materials.{name}.ambient in the scene to override"
                for name, (fields, m) in self.used.items()
                if isinstance(m, MtlMaterial) and "ambient" not in stated.get(name, {})
                and fields.get("ambient") == (1.0, 1.0, 1.0)]


def _object(r: _Reader, value, where: str, folder: Path, materials: dict,
            mtl: _MtlMaterials) -> SceneObject:
    from ._raster import transform_mesh, transform_normals, welded_vertex_normals

    r.fields(value, where, _OBJECT_FIELDS, required=("mesh",))
    mesh, groups, file_normals = _mesh(r, value["mesh"], f"{where}.mesh", folder)
    scale = value.get("scale", 1.0)
    if isinstance(scale, list):
        scale = r.vector(scale, f"{where}.scale")
        if not all(s != 0 for s in scale):
            r.fail(f"{where}.scale", "must not contain zero")
    else:
        scale = r.number(scale, f"{where}.scale")
        if scale == 0:
            r.fail(f"{where}.scale", "must not be zero")
    rotate_deg = r.vector(value.get("rotate_deg", [0, 0, 0]), f"{where}.rotate_deg")
    mesh = transform_mesh(mesh, scale=scale, rotate_deg=rotate_deg,
                          translate=r.vector(value.get("translate", [0, 0, 0]),
                                             f"{where}.translate"))
    normals = r.choice(value.get("normals", "file"), f"{where}.normals", _NORMAL_MODES)
    vertex_normals = None  # the rasterizer's: trimesh's smooth normals (or welded), or flat
    if file_normals is not None and normals == "file":
        vertex_normals = transform_normals(file_normals, scale=scale, rotate_deg=rotate_deg)
    elif file_normals is not None and normals == "smooth":
        # The loader split the vertices where the file's normals differ: weld them again.
        vertex_normals = welded_vertex_normals(np.asarray(mesh.vertices, np.float64),
                                               np.asarray(mesh.faces, np.int64))
    names = {}
    for key in ("material", "back_material"):
        if key in value:
            name = r.string(value[key], f"{where}.{key}")
            if name not in materials and name not in mtl.used:
                known = [*materials, *mtl.used]
                close = difflib.get_close_matches(name, known, n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                r.fail(f"{where}.{key}", f"unknown material '{name}'{hint}")
            names[key] = name
    face_group = None
    if "material" not in names:
        if groups is None:
            r.fail(where, "missing required field 'material' (only an OBJ mesh whose faces "
                          "name materials, with mtllib and usemtl, may leave it out)")
        before = int(np.count_nonzero(groups.face == 0))
        if before:
            r.fail(f"{where}.mesh.file", f"{before} face{'s come' if before > 1 else ' comes'} "
                                         "before any usemtl: give the object a 'material'")
        for g in np.unique(groups.face):
            name = groups.names[g]
            if name in groups.materials:
                mtl.add(name, groups.materials[name], groups.source, f"{where}.mesh.file")
            else:
                mtl.get(name, groups.libraries, f"{where}.mesh.file",
                        required=name not in materials)
        names["material"], face_group = groups.names, groups.face
    elif groups is not None:
        # One material over the groups, kept per group: per-face materials weld the computed
        # normals at equal positions, as with the groups' own materials.
        names["material"] = (names["material"],) * len(groups.names)
        face_group = groups.face
    return SceneObject(
        name=str(value.get("name", where)),
        mesh=mesh,
        material=names["material"],
        back_material=names.get("back_material"),
        normals=normals,
        face_group=face_group,
        vertex_normals=vertex_normals,
    )


def parse_scene(data: Any, *, file: str = "<scene>", folder: Path | None = None,
                max_memory=None) -> Scene:
    """Build a `Scene` from already-parsed JSON `data` (see `load_scene`).

    Materials and lights hold float64 values whatever the caller's x64 mode, so the file's
    numbers are kept exactly; rendering and fitting cast them to the dtype they compute in.
    """
    with jax.enable_x64(True):
        return _parse_scene(data, file=file, folder=folder, budget=Budget(max_memory))


def _parse_scene(data: Any, *, file: str, folder: Path | None, budget: Budget) -> Scene:
    r = _Reader(file, budget, folder)
    folder = r.folder
    # A glTF file gives the objects and the camera (and lights), so the scene need not.
    given = isinstance(data, dict) and "gltf" in data
    r.fields(data, "scene", _TOP_FIELDS, required=() if given else ("camera", "objects"))
    gltf = _gltf(r, data["gltf"], folder) if given else None
    if "version" in data and (type(data["version"]) is not int or data["version"] != 1):
        r.fail("version", f"unsupported scene version {json.dumps(data['version'])} (expected 1)")
    # Without a materials block every object takes its materials from its mesh files.
    stated = (_material_entries(r, data["materials"], "materials") if "materials" in data
              else {})
    if not isinstance(data.get("objects", []), list) or not (gltf or data["objects"]):
        r.fail("objects", "must be a non-empty list")
    mtl = _MtlMaterials(r)
    for name, fields in ({} if gltf is None else gltf.materials).items():
        mtl.add(name, fields, gltf.path, "gltf.file")
    file_objects = () if gltf is None else _gltf_objects(gltf)
    objects = file_objects + tuple(
        _object(r, v, f"objects[{i}]", folder, stated, mtl)
        for i, v in enumerate(data.get("objects", []))
    )
    if not objects:
        r.fail("gltf.file", "the file places no mesh and the scene has no objects")
    materials, textures = _materials(stated, {n: f for n, (f, _) in mtl.used.items()})
    for note in mtl.notes(stated):
        warnings.warn(note, InputNote, stacklevel=3)
    from ._raster import mesh_uv

    names = list(materials)
    textured = {names[m] for m in textures.materials}
    for i, obj in enumerate(objects):
        for name in obj.material_names:
            if name in textured and mesh_uv(obj.mesh) is None:
                key = "back_material" if name == obj.back_material else "material"
                fields = [f for m, f in zip(textures.materials, textures.fields)
                          if names[m] == name]
                k = i - len(file_objects)
                r.fail("gltf.file" if k < 0 else f"objects[{k}].{key}" if key in data[
                    "objects"][k] else f"objects[{k}].mesh.file",
                       f"material '{name}' has a texture ({', '.join(fields)}) but the mesh of "
                       f"'{obj.name}' has no texture coordinates (UVs: OBJ vt, glTF TEXCOORD, "
                       "PLY s t)")
    model = dict(
        local_viewer=r.boolean(data.get("local_viewer", False), "local_viewer"),
        two_sided=r.boolean(data.get("two_sided", False), "two_sided"),
        separate_specular=r.boolean(data.get("separate_specular", False), "separate_specular"),
        specular_model=r.choice(
            data.get("specular_model", "blinn"), "specular_model", SPECULAR_MODELS
        ),
        shading=r.choice(data.get("shading", "phong"), "shading", SHADING_MODES),
        clamp_vertex_color=r.boolean(data.get("clamp_vertex_color", True), "clamp_vertex_color"),
    )
    camera = (_camera(r, data["camera"], "camera") if gltf is None
              else _gltf_camera(r, gltf, data.get("camera", {})))
    lights = (_lights(r, data["lights"], "lights") if "lights" in data
              else () if gltf is None else gltf.lights)
    if gltf is not None:
        notes = gltf.notes + ((f"{gltf.path}: no KHR_lights_punctual lights: only the global "
                               "ambient lights the scene (give the scene lights)",)
                              if not lights and "lights" not in data else ())
        for note in notes:
            warnings.warn(note, InputNote, stacklevel=3)
    ambient = r.color(data.get("global_ambient", [0.2, 0.2, 0.2]), "global_ambient")
    background = r.color(data.get("background", [0, 0, 0]), "background")

    def view(value, where):
        value = r.fields(value, where, _VIEW_FIELDS)
        target = None
        if "target" in value:
            target = Path(r.string(value["target"], f"{where}.target"))
            target = target if target.is_absolute() else folder / target
        return View(
            camera=_camera(r, value["camera"], f"{where}.camera") if "camera" in value else camera,
            lights=_lights(r, value["lights"], f"{where}.lights") if "lights" in value else lights,
            model=LightingModel(
                global_ambient=r.color(value["global_ambient"], f"{where}.global_ambient")
                if "global_ambient" in value
                else ambient,
                **model,
            ),
            target=target,
        )

    if "views" in data:
        if not isinstance(data["views"], list) or not data["views"]:
            r.fail("views", "must be a non-empty list")
        views = tuple(view(v, f"views[{i}]") for i, v in enumerate(data["views"]))
    else:
        views = (view({}, "scene"),)
    for i, v in enumerate(views):  # before any frame-sized buffer is allocated
        where = f"views[{i}].camera" if "views" in data and "camera" in data["views"][i] \
            else "camera"
        try:
            budget.add(f"a {v.camera.width}x{v.camera.height} frame",
                       v.camera.width * v.camera.height * RENDER_BYTES_PER_PIXEL)
        except InputError as e:
            r.fail(where, str(e))
    return Scene(
        path=None,
        objects=objects,
        material_names=tuple(materials),
        materials=stack_materials(materials.values()),
        views=views,
        background=background,
        textures=textures,
    )


def load_scene(path: str | os.PathLike, *, max_memory=None) -> Scene:
    """Load a JSON scene file (format in README). Relative paths resolve against its folder.

    `max_memory` (keyword only): the memory limit its meshes and frames are checked against
    before they are built (bytes or a size like `"8G"`; default: `DIFFLIGHT_MAX_MEMORY`, else
    a share of the memory available; see `difflight._limits`).

    **Raises:** `InputError` with one line naming the file and the field for any problem.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such scene file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read scene file ({e})") from None
    # Python's JSON parser recurses: a file nested 100,000 deep would end in RecursionError.
    too_deep = json_depth_error(text)
    if too_deep:
        raise InputError(f"{path}: invalid scene file: {too_deep}")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        where = f"line {e.lineno} column {e.colno}"
        raise InputError(f"{path}: invalid JSON at {where}: {e.msg}") from None
    scene = parse_scene(data, file=str(path), folder=path.parent, max_memory=max_memory)
    return dataclasses.replace(scene, path=path)


def material_to_dict(material: Material) -> dict:
    """A single material as the scene file's JSON object (plain floats)."""
    as_list = lambda x: [float(v) for v in np.asarray(x)]
    return {
        "ambient": as_list(material.ambient),
        "diffuse": as_list(material.diffuse),
        "specular": as_list(material.specular),
        "emission": as_list(material.emission),
        "shininess": float(np.asarray(material.shininess)),
    }


def _gltf(r: _Reader, value, folder: Path):
    """The scene's `gltf` field (a path, or `{"file", "camera", "light_scale"}`) read as a
    `GltfScene`, with the camera it names."""
    from ._gltf import read_gltf

    if isinstance(value, str):
        value = {"file": value}
    r.fields(value, "gltf", _GLTF_FIELDS, required=("file",))
    path = Path(r.string(value["file"], "gltf.file"))
    path = path if path.is_absolute() else folder / path
    scale = r.number(value.get("light_scale", 1.0), "gltf.light_scale", low=0.0)
    try:
        gltf = read_gltf(path, budget=r.budget, light_scale=scale)
    except InputError as e:
        r.fail("gltf.file", str(e))
    if "camera" in value:
        name = r.string(value["camera"], "gltf.camera")
        try:
            gltf = dataclasses.replace(gltf, cameras=(gltf.camera(name),))
        except InputError as e:
            r.fail("gltf.camera", str(e))
    return gltf


def _gltf_objects(gltf) -> tuple[SceneObject, ...]:
    """A glTF file's primitives as scene objects, each with its material and normals."""
    from ._raster import gltf_mesh

    return tuple(
        SceneObject(name=p.name, mesh=gltf_mesh(p), material=p.material, back_material=None,
                    normals="file", vertex_normals=p.normals)
        for p in gltf.primitives
    )


def _gltf_camera(r: _Reader, gltf, block) -> Camera:
    """The file's camera (`gltf.camera`, else the first in node order) with the scene's
    `camera` block over it field by field; `width` and `height` default to 640 wide at the
    file's aspect ratio (4:3 when it gives none)."""
    r.fields(block, "camera", _CAMERA_FIELDS)
    if not gltf.cameras:
        if "eye" not in block or "look_at" not in block:
            r.fail("camera", f"{gltf.path} has no camera: give the scene's camera an eye and "
                             "a look_at")
        fields = {}
    else:
        file = gltf.cameras[0]
        fields = dict(eye=list(file.eye), look_at=list(file.look_at), up=list(file.up),
                      projection=file.projection)
        fields.update({"fov_y_deg": file.fov_y_deg} if file.projection == "perspective"
                      else {"ortho_height": file.ortho_height})
    aspect = gltf.cameras[0].aspect if gltf.cameras and gltf.cameras[0].aspect else 4 / 3
    width, height = block.get("width"), block.get("height")
    if isinstance(width, int) and height is None:
        block = {**block, "height": max(round(width / aspect), 1)}
    elif isinstance(height, int) and width is None:
        block = {**block, "width": max(round(height * aspect), 1)}
    fields.update(width=640, height=max(round(640 / aspect), 1))
    return _camera(r, {**fields, **block}, "camera")
