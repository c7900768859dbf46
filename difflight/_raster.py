"""Meshes in, G-buffer out: loading, primitives, placement and ray-cast rasterization.

This is the only `difflight` module that imports trimesh (and, through it, embree). Everything
here is NumPy float64; the shading core only ever sees the resulting `GBuffer`.
"""

import dataclasses
import difflib
import inspect
import io
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh

from ._camera import Camera
from ._errors import InputError, InputNote
from ._gbuffer import GBuffer
from ._limits import BYTES_PER_FACE, BYTES_PER_VERTEX, Budget, mesh_file_estimate, primitive_faces


_MESH_FORMATS = ("obj", "ply", "stl", "off", "glb", "gltf")
_PRIMITIVES = ("icosphere", "uv_sphere", "torus", "box", "cylinder", "capsule")
# A number or three numbers, as they come from a scene file (ints included: the runtime type
# checker does not apply PEP 484's int-is-a-float rule).
_Numbers = int | float | Sequence[int | float] | np.ndarray


@dataclasses.dataclass(frozen=True)
class RasterObject:
    """One object placed in the world: its world-space mesh and how to shade it.

    **Arguments:**

    - `mesh`: the triangle mesh, already in world space (see `transform_mesh`). Faces wind
        counter-clockwise seen from outside, so face normals point outward.
    - `material`: index of the material used on the front side: one for the whole mesh, or
        `(F,)` per face (an OBJ's `usemtl` groups, `load_mesh_groups`).
    - `back_material`: index of the material used on the back side (one, or per face);
        `None` means `material`.
    - `flat`: shade with the face normal instead of interpolated vertex normals.
    - `vertex_normals`: `(V, 3)` vertex normals overriding trimesh's angle-weighted ones; they
        are normalised before use. Ignored when `flat`.
    - `uv`: `(V, 2)` texture coordinates per vertex, or `None`. A mesh with UVs has its
        vertices split where UVs differ (a seam), and one with materials per face where the
        material changes (OBJ's loader splits its groups): their default normals are computed
        on the surface welded at equal positions (`welded_vertex_normals`), smooth across.
    """

    mesh: trimesh.Trimesh
    material: int | np.ndarray
    back_material: int | np.ndarray | None = None
    flat: bool = False
    vertex_normals: np.ndarray | None = None
    uv: np.ndarray | None = None


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def mesh_uv(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """The mesh's per-vertex texture coordinates `(V, 2)` as trimesh read them (OBJ `vt`,
    GLB `TEXCOORD_0`, PLY `s t` / `u v`), or `None`."""
    uv = getattr(mesh.visual, "uv", None)
    if uv is None or len(uv) != len(mesh.vertices):
        return None
    uv = np.asarray(uv, np.float64)
    return uv if uv.ndim == 2 and uv.shape[1] == 2 and np.isfinite(uv).all() else None


def welded_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals of the surface with vertices at equal positions merged
    (as trimesh computes them), given back per original vertex: a UV seam, where a loader
    splits vertices, stays smooth."""
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    welded = trimesh.Trimesh(vertices=unique, faces=inverse.reshape(-1)[faces], process=False)
    return np.asarray(welded.vertex_normals, np.float64)[inverse.reshape(-1)]


class MeshGroups(NamedTuple):
    """An OBJ file's material groups: face `k` was drawn under `usemtl names[face[k]]`
    (`""` for faces before the first `usemtl`), and `libraries` are the MTL files its
    `mtllib` lines name, resolved against the OBJ's folder. A glTF file's primitives are
    groups too, named by their materials, whose fields its `materials` gives by name
    (`difflight._gltf.GltfScene.materials`); `source` is that file."""

    names: tuple[str, ...]
    face: np.ndarray  # (F,) into `names`
    libraries: tuple[Path, ...]
    materials: Mapping[str, dict] = {}
    source: Path | None = None


def load_mesh(path: str | os.PathLike, *, budget: Budget | None = None) -> trimesh.Trimesh:
    """Load a triangle mesh from an OBJ, PLY, STL, OFF, GLB or glTF file.

    The mesh is used as stored: no vertices are merged, dropped or reordered
    (`process=False`), so vertex indices match the file (an OBJ with `usemtl` groups has its
    vertices split per group, see `load_mesh_groups`). The primitives of a GLB or glTF scene
    are joined into one mesh in node order with their node transforms applied, each with its
    own UVs (`difflight._gltf`). STL stores unindexed triangles, so an STL mesh has three
    vertices per face.

    **Arguments:**

    - `path`: the mesh file; the format is chosen by its extension.
    - `budget`: keyword only; counts the memory the file will take (from its size and
      header) before trimesh reads it, and refuses it over the limit.

    **Returns:**

    A `trimesh.Trimesh` with at least one face and finite vertices.

    **Raises:**

    `InputError` naming the path if the file is missing, a directory, of an unsupported format,
    unreadable, has no faces, has NaN/inf vertices, or has face indices out of range.
    """
    return load_mesh_groups(path, budget=budget)[0]


def load_mesh_groups(path: str | os.PathLike, *, budget: Budget | None = None
                     ) -> tuple[trimesh.Trimesh, MeshGroups | None]:
    """`load_mesh`, and for an OBJ file with `usemtl` lines, or a GLB or glTF file, its
    faces' material groups (`None` for other files). Faces keep the file's order; UVs are the
    file's `vt` (a glTF's `TEXCOORD` with `v` flipped to GL's bottom-left origin)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such mesh file")
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory, not a mesh file")
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in _MESH_FORMATS:
        expected = ", ".join("." + f for f in _MESH_FORMATS)
        raise InputError(
            f"{path}: unsupported mesh format {'.' + ext!r}; expected one of {expected}"
        )
    if budget is not None and ext not in ("glb", "gltf"):  # glTF counts its accessors
        estimate, what = mesh_file_estimate(Path(path))
        try:
            budget.add(what, estimate)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
    groups = None
    try:
        if ext == "obj":
            mesh, groups = _load_obj(Path(path))
        elif ext in ("glb", "gltf"):
            mesh, groups = _load_gltf(Path(path), budget)
        else:
            mesh = trimesh.load_mesh(path, file_type=ext, process=False)
    except InputError:
        raise
    # trimesh's loaders raise whatever their parser hits (ValueError, IndexError, KeyError,
    # struct.error, ...), so anything from here is reported as an unreadable file.
    except Exception as e:
        raise InputError(f"{path}: cannot read as {ext.upper()} ({_one_line(e)})") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: the file holds no triangle faces")
    vertices = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.faces)
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise InputError(
            f"{path}: {int(bad.sum())} of {len(vertices)} vertices are NaN or inf "
            f"(first is vertex {int(np.flatnonzero(bad)[0])})"
        )
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(
            f"{path}: face indices must lie in [0, {len(vertices) - 1}], "
            f"got [{int(faces.min())}, {int(faces.max())}]"
        )
    return mesh, groups


def _libraries(folder: Path, names: str) -> list[Path]:
    """The MTL files an `mtllib` line names: several, space-separated, or one whose name
    holds spaces (as Blender writes it, unquoted) where the whole line names a file."""
    whole = folder / names.strip().replace("\\", "/")
    if " " in names.strip() and whole.is_file():
        return [whole]
    return [folder / n.replace("\\", "/") for n in names.split()]


def _load_obj(path: Path) -> tuple[trimesh.Trimesh, MeshGroups | None]:
    """An OBJ file as one mesh, with its `usemtl` groups.

    trimesh's own grouping would not do: it loses the `usemtl` names when the MTL file is
    missing, and merging groups packs their textures into one atlas, rewriting the UVs. So
    every `usemtl` stretch becomes an object of its own (`o`, with `split_objects`; the
    file's own `o`/`g` lines, which only name parts, are dropped) loaded without materials,
    and the stretches are joined here in file order."""
    data = path.read_bytes()
    if not re.search(rb"^[ \t]*usemtl[ \t]", data, re.MULTILINE):
        return trimesh.load_mesh(str(path), file_type="obj", process=False), None
    statement = lambda line, word: line.startswith(word) and line[len(word):len(word) + 1] in (
        b" ", b"\t")
    lines = data.replace(b"\r\n", b"\n").split(b"\n")
    names, stretch, libraries = [""], [0], []
    out = [b"o __stretch0"]
    for line in lines:
        text = line.lstrip()
        if statement(text, b"usemtl"):
            name = text[6:].strip().decode("utf-8", "replace")
            if name not in names:
                names.append(name)
            stretch.append(names.index(name))
            out.append(b"o __stretch%d" % (len(stretch) - 1))
        elif statement(text, b"mtllib"):
            libraries.extend(_libraries(path.parent, text[6:].decode("utf-8", "replace")))
            out.append(b"#")
        elif statement(text, b"o") or statement(text, b"g"):
            out.append(b"#")
        else:
            out.append(line)
    loaded = trimesh.load(io.BytesIO(b"\n".join(out)), file_type="obj", force="scene",
                          process=False, split_objects=True, group_material=False,
                          skip_materials=True)
    parts = sorted(loaded.geometry.items(), key=lambda item: int(item[0].split("__stretch")[1]))
    vertices, faces, uvs, group, offset = [], [], [], [], 0
    for key, part in parts:
        vertices.append(np.asarray(part.vertices, np.float64))
        faces.append(np.asarray(part.faces, np.int64) + offset)
        uvs.append(mesh_uv(part))
        group.append(np.full(len(part.faces), stretch[int(key.split("__stretch")[1])]))
        offset += len(part.vertices)
    has_uv = all(uv is not None for uv in uvs)
    mesh = trimesh.Trimesh(
        vertices=np.concatenate(vertices), faces=np.concatenate(faces), process=False,
        visual=trimesh.visual.TextureVisuals(uv=np.concatenate(uvs)) if has_uv else None)
    return mesh, MeshGroups(tuple(names), np.concatenate(group), tuple(libraries))


def _load_gltf(path: Path, budget: Budget | None) -> tuple[trimesh.Trimesh, MeshGroups]:
    """A glTF file's primitives in world space joined in node order, each keeping its own
    UVs (no atlas), grouped by material. Its `NORMAL`s are not kept: a mesh file's normals
    are computed smooth."""
    from ._gltf import GltfPrimitive, read_gltf

    scene = read_gltf(path, budget=budget)
    for note in scene.notes:
        warnings.warn(note, InputNote, stacklevel=4)
    parts = scene.primitives
    if not parts:
        raise InputError(f"{path}: the file holds no triangle faces")
    names = ("", *dict.fromkeys(p.material for p in parts))
    group = np.concatenate([np.full(len(p.faces), names.index(p.material)) for p in parts])
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    joined = GltfPrimitive(
        name=str(path), vertices=np.concatenate([p.vertices for p in parts]),
        faces=np.concatenate([p.faces + o for p, o in zip(parts, offsets)]), normals=None,
        uv=None if any(p.uv is None for p in parts) else np.concatenate([p.uv for p in parts]),
        material="")
    return gltf_mesh(joined), MeshGroups(names, group, (), scene.materials, path)


def gltf_mesh(primitive) -> trimesh.Trimesh:
    """A `difflight._gltf.GltfPrimitive` as a trimesh mesh, with its UVs (`mesh_uv`)."""
    uv = primitive.uv
    return trimesh.Trimesh(vertices=primitive.vertices, faces=primitive.faces, process=False,
                           visual=None if uv is None else trimesh.visual.TextureVisuals(uv=uv))


def primitive_mesh(name: str, params: Mapping, *, budget: Budget | None = None
                   ) -> trimesh.Trimesh:
    """Build one of trimesh's primitive meshes, centred on the origin.

    **Arguments:**

    - `name`: one of `"icosphere"`, `"uv_sphere"`, `"torus"`, `"box"`, `"cylinder"`,
        `"capsule"`.
    - `params`: keyword arguments of `trimesh.creation.<name>`, e.g. `{"subdivisions": 4}`.
    - `budget`: keyword only; counts the mesh's memory (its face count from the keywords)
      before trimesh builds it, and refuses it over the limit.

    **Returns:**

    The `trimesh.Trimesh`, outward-wound.

    **Raises:**

    `InputError` naming the primitive and the keyword for an unknown primitive (with a close
    match if there is one), an unknown or missing keyword, or values trimesh rejects.
    """
    if name not in _PRIMITIVES:
        close = difflib.get_close_matches(str(name), _PRIMITIVES, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise InputError(f"unknown primitive {name!r}; {hint}expected one of {list(_PRIMITIVES)}")
    if not isinstance(params, Mapping):
        raise InputError(f"primitive {name!r}: parameters must be a mapping, got {params!r}")
    function = getattr(trimesh.creation, name)
    # Every creation function also takes **kwargs (forwarded to `Trimesh`), so a misspelt keyword
    # would be swallowed silently: accept only the named parameters.
    parameters = [
        p
        for p in inspect.signature(function).parameters.values()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    ]
    valid = [p.name for p in parameters]
    for key in params:
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise InputError(
                f"primitive {name!r}: unknown keyword {key!r}; {hint}valid keywords: {valid}"
            )
    for p in parameters:
        if p.default is p.empty and p.name not in params:
            raise InputError(f"primitive {name!r}: missing required keyword {p.name!r}")
    counts = ("subdivisions", "sections", "count", "major_sections", "minor_sections")
    for key, value in params.items():
        # trimesh coerces silently ("2" -> 2, 1.5 -> 1, true -> 1.0): accept only JSON numbers
        # (or lists of them), and whole numbers where trimesh counts something.
        flat = value if isinstance(value, list) else [value]
        what = f"primitive {name!r}: keyword {key!r}"
        if not flat or any(isinstance(v, bool) or not isinstance(v, int | float) for v in flat):
            raise InputError(f"{what} must be a number, got {value!r}")
        if key in counts and any(isinstance(v, float) and not v.is_integer() for v in flat):
            raise InputError(f"{what} must be an integer, got {value!r}")
    if budget is not None:
        faces = primitive_faces(name, dict(params))
        budget.add(f"primitive {name!r} {dict(params)} ({faces:,} faces)",
                   faces * (BYTES_PER_FACE + BYTES_PER_VERTEX))
    try:
        mesh = function(**params)
    except Exception as e:
        raise InputError(
            f"primitive {name!r}: bad parameters {dict(params)} ({_one_line(e)})"
        ) from e
    if len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
        raise InputError(f"primitive {name!r}: parameters {dict(params)} give an empty mesh")
    return mesh


def _vector3(value, what: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{what} must be 3 finite numbers, got {value!r}") from e
    if array.shape != (3,) or not np.isfinite(array).all():
        raise InputError(f"{what} must be 3 finite numbers, got {value!r}")
    return array


def _rotation(rotate_deg: np.ndarray) -> np.ndarray:
    cx, cy, cz = np.cos(np.radians(rotate_deg))
    sx, sy, sz = np.sin(np.radians(rotate_deg))
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def transform_mesh(
    mesh: trimesh.Trimesh,
    *,
    scale: _Numbers = 1.0,
    rotate_deg: _Numbers = (0.0, 0.0, 0.0),
    translate: _Numbers = (0.0, 0.0, 0.0),
) -> trimesh.Trimesh:
    """Place a mesh in the world: scale, then rotate, then translate.

    Each vertex maps to `R @ (s * v) + t` with `R = Rz @ Ry @ Rx`: the rotation about x is
    applied first, then about y, then about z (right-handed, degrees).

    A mirroring scale (an odd number of negative factors) would turn the mesh inside out, so the
    winding of every face is flipped to keep face normals pointing outward.

    **Arguments:**

    - `mesh`: the mesh to place; it is not modified.
    - `scale`: one factor, or three per-axis factors; none may be zero. Keyword only argument.
    - `rotate_deg`: `[x, y, z]` rotation angles in degrees. Keyword only argument.
    - `translate`: `[x, y, z]` offset. Keyword only argument.

    **Returns:**

    A new `trimesh.Trimesh` (`process=False`) with the same faces, in the same order, and
    the same texture coordinates (`mesh_uv`).
    """
    if np.ndim(scale) == 0:
        scale = [scale] * 3
    scale = _vector3(scale, "`transform_mesh(scale=...)`")
    if (scale == 0.0).any():
        raise InputError(f"`transform_mesh(scale=...)` must be non-zero, got {scale.tolist()}")
    matrix = _rotation(_vector3(rotate_deg, "`transform_mesh(rotate_deg=...)`")) * scale
    vertices = np.asarray(mesh.vertices, dtype=np.float64) @ matrix.T
    vertices = vertices + _vector3(translate, "`transform_mesh(translate=...)`")
    faces = np.asarray(mesh.faces)
    if np.prod(scale) < 0.0:
        faces = faces[:, [0, 2, 1]]
    uv = mesh_uv(mesh)
    visual = None if uv is None else trimesh.visual.TextureVisuals(uv=uv)
    return trimesh.Trimesh(vertices=vertices, faces=faces.copy(), process=False, visual=visual)


def _unit_rows(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Normalise the rows of `v`; rows of (near) zero length become `fallback`'s rows."""
    # einsum rather than np.linalg.norm: about 3x faster on (N, 3) rows.
    norm = np.sqrt(np.einsum("...d,...d->...", v, v))[..., None]
    ok = norm > 1e-12
    return np.where(ok, v / np.where(ok, norm, 1.0), fallback)


def _empty_gbuffer(height: int, width: int) -> dict[str, np.ndarray]:
    def f(*shape):
        return np.zeros((height * width, *shape), np.float64)

    def i():
        return np.full(height * width, -1, np.int64)

    return dict(
        position=f(3),
        normal=f(3),
        face_normal=f(3),
        barycentric=f(3),
        corner_position=f(3, 3),
        corner_normal=f(3, 3),
        face=i(),
        object=i(),
        material=i(),
        back_material=i(),
        front_facing=np.zeros(height * width, bool),
        mask=np.zeros(height * width, bool),
        view=f(3),
    )


def rasterize(objects: Sequence[RasterObject], camera: Camera) -> GBuffer:
    """Ray-cast the objects through every pixel centre of `camera` and record the nearest hit.

    All objects go into one embree scene, so the nearest hit wins across objects. Per hit:

    - `position`: the hit point, intersected in float64 with the plane of the hit face.
    - `barycentric`: of the hit point in the hit face, renormalised to sum to 1 (not clipped,
        so a hit just past an edge may carry a weight of about -1e-7).
    - `face_normal`: `normalize((b - a) x (c - a))` of the face corners `a, b, c`; for a
        degenerate face, the direction toward the viewer.
    - `normal`: `normalize(sum_k barycentric_k * n_k)` of the corners' vertex normals `n_k`, or
        the face normal for flat objects or if that sum is about zero.
    - `corner_position`, `corner_normal`: the face's corners and their unit vertex normals (the
        face normal at every corner for flat objects, and for a corner whose normal is zero).
    - `front_facing`: `face_normal . view > 0`, where `view = -ray_direction` points from the
        hit toward the viewer (for a perspective camera this is `normalize(eye - position)`).
    - `uv`: `sum_k barycentric_k * uv_k` of the corners' texture coordinates, when an object
        has them (`RasterObject.uv`; zeros on the others), else `None`.

    **Arguments:**

    - `objects`: the `RasterObject`s, in world space; `GBuffer.object` indexes this sequence
        and `GBuffer.face` the faces of that object's mesh.
    - `camera`: the `Camera` whose pixel-centre rays are cast.

    **Returns:**

    A `GBuffer` of float64/int64/bool NumPy arrays of shape `(camera.height, camera.width, ...)`.
    Pixels that no ray hits are masked out and hold zeros, `-1` and `False`.

    **Raises:**

    `ValueError` for an empty `objects` or malformed normals; `InputError` for a mesh with NaN
    or inf vertices (embree would silently miss every ray).
    """
    scene = _concatenate(tuple(objects))
    height, width = camera.height, camera.width
    out = _empty_gbuffer(height, width)
    if scene.uv is not None:
        out["uv"] = np.zeros((height * width, 2))
    origins, directions = camera.rays()
    if len(scene.faces):
        # Embree traces in float32 but trimesh re-intersects each hit with the face's plane in
        # float64, so `location` lies on that plane to ~1e-16 (checked in the tests).
        face, ray, location = scene.mesh.ray.intersects_id(
            origins, directions, multiple_hits=False, return_locations=True
        )
        _fill_hits(out, scene, face, ray, location, directions[ray])
    return GBuffer(**{k: v.reshape(height, width, *v.shape[1:]) for k, v in out.items()})


class _Scene(NamedTuple):
    """All objects' triangles in one index space, and per-object tables to map hits back."""

    mesh: trimesh.Trimesh
    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3), into `vertices`
    normals: np.ndarray  # (V, 3) unit vertex normals; zero rows for flat objects, zero normals
    uv: np.ndarray | None  # (V, 2) texture coordinates (zeros for objects without), or None
    no_normal: np.ndarray  # (V,) the vertex's `normals` row is zero: use the face normal
    face_offsets: np.ndarray  # (objects + 1,): object k owns faces [offsets[k], offsets[k+1])
    material: np.ndarray  # (F,) per face
    back_material: np.ndarray  # (F,) per face
    flat: np.ndarray  # (objects,)


def object_vertex_normals(obj: RasterObject, k: int = 0) -> np.ndarray:
    """The `(V, 3)` vertex normals `rasterize` shades object `obj` (number `k`, for errors)
    with: its own, or the mesh's (welded, see `RasterObject`); zeros for a flat object."""
    v = np.asarray(obj.mesh.vertices, dtype=np.float64)
    if obj.flat:
        # Flat objects never read vertex normals; skip computing them.
        return np.zeros_like(v)
    if obj.vertex_normals is None and (obj.uv is not None or np.ndim(obj.material)):
        return welded_vertex_normals(v, np.asarray(obj.mesh.faces, np.int64).reshape(-1, 3))
    if obj.vertex_normals is None:
        return np.asarray(obj.mesh.vertex_normals, dtype=np.float64)
    n = np.asarray(obj.vertex_normals, dtype=np.float64)
    if n.shape != v.shape or not np.isfinite(n).all():
        raise ValueError(
            f"`RasterObject(vertex_normals=...)` of object {k} must be finite with "
            f"shape {v.shape}, got shape {n.shape}."
        )
    return n


def _per_face(material, faces: int, k: int, name: str) -> np.ndarray:
    if np.ndim(material) == 0:
        return np.full(faces, int(material), np.int64)
    if np.shape(material) != (faces,):
        raise ValueError(f"`RasterObject({name}=...)` of object {k} must be one index or one "
                         f"per face {(faces,)}, got shape {np.shape(material)}.")
    return np.asarray(material, np.int64)


def _concatenate(objects: tuple[RasterObject, ...]) -> _Scene:
    if not objects:
        raise ValueError("`rasterize(objects=...)` must hold at least one object, got none.")
    vertices, faces, normals, uvs, materials, back_materials = [], [], [], [], [], []
    face_offsets, vertex_offset = [0], 0
    for k, obj in enumerate(objects):
        if not isinstance(obj, RasterObject):
            raise ValueError(f"`rasterize(objects=...)`[{k}] must be a RasterObject, got {obj!r}.")
        v = np.asarray(obj.mesh.vertices, dtype=np.float64)
        f = np.asarray(obj.mesh.faces, dtype=np.int64).reshape(-1, 3)
        if not np.isfinite(v).all():
            raise InputError(f"`rasterize(objects=...)`[{k}]: the mesh has NaN or inf vertices")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"`rasterize(objects=...)`[{k}]: face indices out of range.")
        n = object_vertex_normals(obj, k)
        if obj.uv is not None and np.shape(obj.uv) != (len(v), 2):
            raise ValueError(f"`RasterObject(uv=...)` of object {k} must have shape "
                             f"{(len(v), 2)}, got {np.shape(obj.uv)}.")
        uvs.append(np.zeros((len(v), 2)) if obj.uv is None else np.asarray(obj.uv, np.float64))
        front = _per_face(obj.material, len(f), k, "material")
        materials.append(front)
        back_materials.append(front if obj.back_material is None
                              else _per_face(obj.back_material, len(f), k, "back_material"))
        vertices.append(v)
        faces.append(f + vertex_offset)
        normals.append(n)
        vertex_offset += len(v)
        face_offsets.append(face_offsets[-1] + len(f))
    vertices = np.concatenate(vertices)
    faces = np.concatenate(faces)
    # Normalised once per vertex rather than once per hit corner.
    normals = np.concatenate(normals)
    normals = _unit_rows(normals, np.zeros(3))
    if len(objects) == 1:
        # The object's own mesh keeps its embree scene cached between calls.
        mesh = objects[0].mesh
    else:
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    return _Scene(
        mesh=mesh,
        vertices=vertices,
        faces=faces,
        normals=normals,
        uv=np.concatenate(uvs) if any(o.uv is not None for o in objects) else None,
        no_normal=~normals.any(axis=1),
        face_offsets=np.asarray(face_offsets),
        material=np.concatenate(materials),
        back_material=np.concatenate(back_materials),
        flat=np.array([o.flat for o in objects], bool),
    )


def _fill_hits(out, scene: _Scene, face, ray, location, direction):
    """Write the hits (`face` of the scene, pixel `ray`, float64 `location`) into `out`."""
    view = -direction
    obj = np.searchsorted(scene.face_offsets, face, side="right") - 1
    corners = scene.faces[face]
    corner_position = scene.vertices[corners]
    a, b, c = corner_position[:, 0], corner_position[:, 1], corner_position[:, 2]
    # np.cross is several times slower than spelling it out on (N, 3) rows.
    (ux, uy, uz), (vx, vy, vz) = (b - a).T, (c - a).T
    cross = np.stack([uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx], axis=1)
    face_normal = _unit_rows(cross, view)
    with np.errstate(divide="ignore", invalid="ignore"):
        barycentric = trimesh.triangles.points_to_barycentric(corner_position, location)
        barycentric = barycentric / barycentric.sum(axis=1, keepdims=True)
    # Only a (near) degenerate face gives non-finite weights; its centroid is as good as any.
    barycentric = np.where(np.isfinite(barycentric).all(axis=1, keepdims=True), barycentric, 1 / 3)
    corner_normal = scene.normals[corners]
    # Flat objects' vertices, and vertices without a normal, take the face normal at the corner.
    no_normal = scene.no_normal[corners]
    if no_normal.any():
        corner_normal = np.where(no_normal[..., None], face_normal[:, None, :], corner_normal)
    normal = _unit_rows(np.einsum("nc,ncd->nd", barycentric, corner_normal), face_normal)
    if scene.flat.any():
        # Exactly the face normal, not its barycentric average rounded.
        normal = np.where(scene.flat[obj][:, None], face_normal, normal)

    out["position"][ray] = location
    out["normal"][ray] = normal
    out["face_normal"][ray] = face_normal
    out["barycentric"][ray] = barycentric
    out["corner_position"][ray] = corner_position
    out["corner_normal"][ray] = corner_normal
    out["face"][ray] = face - scene.face_offsets[obj]
    out["object"][ray] = obj
    out["material"][ray] = scene.material[face]
    out["back_material"][ray] = scene.back_material[face]
    out["front_facing"][ray] = np.einsum("nd,nd->n", face_normal, view) > 0.0
    out["mask"][ray] = True
    out["view"][ray] = view
    if scene.uv is not None:
        out["uv"][ray] = np.einsum("nc,ncd->nd", barycentric, scene.uv[corners])
