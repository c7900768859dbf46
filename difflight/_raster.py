"""Meshes in, G-buffer out: loading, primitives, placement and ray-cast rasterization.

This is the only `difflight` module that imports trimesh (and, through it, embree). Everything
here is NumPy float64; the shading core only ever sees the resulting `GBuffer`.
"""

import dataclasses
import difflib
import inspect
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh
from jaxtyping import Float

from ._camera import Camera
from ._errors import InputError, InputNote
from ._gbuffer import GBuffer
from ._limits import BYTES_PER_FACE, BYTES_PER_VERTEX, Budget, mesh_file_estimate, primitive_faces
from ._obj import read_obj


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
    - `vertex_normals`: `(V, 3)` vertex normals overriding trimesh's angle-weighted ones (a
        file's, `LoadedMesh.normals` placed by `transform_normals`); they are normalised
        before use, and a zero row takes the face normal at that corner. Ignored when `flat`.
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


def welded_vertex_normals(vertices: np.ndarray, faces: np.ndarray, *,
                          groups: np.ndarray | None = None) -> np.ndarray:
    """Angle-weighted vertex normals of the surface with vertices at equal positions merged
    (as trimesh computes them), given back per original vertex: a UV seam, where a loader
    splits vertices, stays smooth. With `groups` `(V,)`, only vertices of equal group merge
    (an OBJ's smoothing groups)."""
    keys = vertices if groups is None else np.column_stack([vertices, groups])
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    welded = trimesh.Trimesh(vertices=unique[:, :3], faces=inverse.reshape(-1)[faces],
                             process=False)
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


class LoadedMesh(NamedTuple):
    """A mesh file as `load_mesh_groups` reads it: the mesh, an OBJ's material groups (or
    `None`), and the normals the file states, `(V, 3)` in the mesh's own space (an OBJ's `vn`
    and smoothing groups, `difflight._obj.ObjMesh.normals`; a PLY's `nx ny nz`), or `None`
    where it states none (the renderer computes them, see `RasterObject`)."""

    mesh: trimesh.Trimesh
    groups: MeshGroups | None
    normals: np.ndarray | None


def load_mesh(path: str | os.PathLike, *, budget: Budget | None = None) -> trimesh.Trimesh:
    """Load a triangle mesh from an OBJ, PLY, STL, OFF, GLB or glTF file.

    The mesh is used as stored: no vertices are merged, dropped or reordered
    (`process=False`), so vertex indices match the file; an OBJ has one vertex per distinct
    `v/vt/vn` corner (and smoothing group), see `difflight._obj`. The primitives of a GLB or
    glTF scene are joined into one mesh in node order with their node transforms applied,
    each with its own UVs (`difflight._gltf`). STL stores unindexed triangles, so an STL mesh
    has three vertices per face.

    **Arguments:**

    - `path`: the mesh file; the format is chosen by its extension.
    - `budget`: keyword only; counts the memory the file will take (from its size and
      header) before it is read, and refuses it over the limit.

    **Returns:**

    A `trimesh.Trimesh` with at least one face and finite vertices.

    **Raises:**

    `InputError` naming the path if the file is missing, a directory, of an unsupported format,
    unreadable, has no faces, has NaN/inf vertices, or has face indices out of range.
    """
    return load_mesh_groups(path, budget=budget).mesh


def load_mesh_groups(path: str | os.PathLike, *, part: str | None = None,
                     budget: Budget | None = None) -> LoadedMesh:
    """`load_mesh`, with an OBJ file's material groups (`usemtl`), or a GLB or glTF file's
    (its primitives' materials; `None` for other files), and the normals the file states, as
    a `LoadedMesh`. Faces keep the file's order; UVs are the file's `vt` (a glTF's `TEXCOORD`
    with `v` flipped to GL's bottom-left origin). `part` (keyword only) keeps the faces of one
    `o` or `g` name of an OBJ file (an `InputError` lists the names for one it lacks)."""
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
    if part is not None and ext != "obj":
        raise InputError(f"{path}: part {part!r}: only OBJ files have named parts (o, g)")
    if budget is not None and ext not in ("glb", "gltf"):  # glTF counts its accessors
        estimate, what = mesh_file_estimate(Path(path))
        try:
            budget.add(what, estimate)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
    groups = normals = None
    try:
        if ext == "obj":
            mesh, groups, normals = _load_obj(Path(path), part)
        elif ext in ("glb", "gltf"):
            mesh, groups, normals = _load_gltf(Path(path), budget)
        else:
            mesh = trimesh.load_mesh(path, file_type=ext, process=False)
            normals = _ply_normals(mesh) if ext == "ply" else None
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
    if normals is not None and (normals.shape != vertices.shape or not np.isfinite(normals).all()):
        raise InputError(f"{path}: the file's normals must be finite, one per vertex")
    return LoadedMesh(mesh, groups, normals)


def _ply_normals(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """A PLY's vertex normals (`nx ny nz`) as trimesh read them, or `None`."""
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data", {})
    # A dict of columns from an ASCII file, a structured array from a binary one.
    names = raw.dtype.names or () if isinstance(raw, np.ndarray) else tuple(raw)
    if not {"nx", "ny", "nz"} <= set(names):
        return None
    return np.stack([np.asarray(raw[k], np.float64).reshape(-1) for k in ("nx", "ny", "nz")], 1)


def _load_obj(path: Path, part: str | None
              ) -> tuple[trimesh.Trimesh, MeshGroups | None, np.ndarray | None]:
    """An OBJ file (or one part) as one mesh, its `usemtl` groups and its normals."""
    obj = read_obj(path, part=part)
    visual = None if obj.uv is None else trimesh.visual.TextureVisuals(uv=obj.uv)
    mesh = trimesh.Trimesh(vertices=obj.vertices, faces=obj.faces, process=False,
                           visual=visual)
    groups = None if obj.face_material is None else MeshGroups(
        obj.material_names, obj.face_material, obj.libraries)
    normals = obj.normals
    smooth = obj.faces[obj.smoothing[obj.faces[:, 0]] >= 0] if normals is not None else ()
    if len(smooth):  # faces without `vn`, smooth within their smoothing group
        members = np.unique(smooth)
        welded = welded_vertex_normals(obj.vertices, smooth, groups=obj.smoothing)
        normals[members] = welded[members]
    return mesh, groups, normals


def _load_gltf(path: Path, budget: Budget | None
               ) -> tuple[trimesh.Trimesh, MeshGroups, np.ndarray | None]:
    """A glTF file's primitives in world space joined in node order, each keeping its own
    UVs (no atlas), grouped by material, with their `NORMAL`s where every primitive has
    them."""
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
    normals = (None if any(p.normals is None for p in parts)
               else np.concatenate([p.normals for p in parts]))
    return gltf_mesh(joined), MeshGroups(names, group, (), scene.materials, path), normals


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


def _placement(scale: _Numbers, rotate_deg: _Numbers) -> tuple[np.ndarray, np.ndarray]:
    """The checked `(scale (3,), rotation (3, 3))` of `transform_mesh`."""
    if np.ndim(scale) == 0:
        scale = [scale] * 3
    scale = _vector3(scale, "`transform_mesh(scale=...)`")
    if (scale == 0.0).any():
        raise InputError(f"`transform_mesh(scale=...)` must be non-zero, got {scale.tolist()}")
    return scale, _rotation(_vector3(rotate_deg, "`transform_mesh(rotate_deg=...)`"))


def transform_mesh(
    mesh: trimesh.Trimesh,
    *,
    scale: _Numbers = 1.0,
    rotate_deg: _Numbers = (0.0, 0.0, 0.0),
    translate: _Numbers = (0.0, 0.0, 0.0),
) -> trimesh.Trimesh:
    """Place a mesh in the world: scale, then rotate, then translate.

    Each vertex maps to `R @ (s * v) + t` with `R = Rz @ Ry @ Rx`: the rotation about x is
    applied first, then about y, then about z (right-handed, degrees). `transform_normals`
    places the normals a file gives with it.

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
    scale, rotation = _placement(scale, rotate_deg)
    vertices = np.asarray(mesh.vertices, dtype=np.float64) @ (rotation * scale).T
    vertices = vertices + _vector3(translate, "`transform_mesh(translate=...)`")
    faces = np.asarray(mesh.faces)
    if np.prod(scale) < 0.0:
        faces = faces[:, [0, 2, 1]]
    uv = mesh_uv(mesh)
    visual = None if uv is None else trimesh.visual.TextureVisuals(uv=uv)
    return trimesh.Trimesh(vertices=vertices, faces=faces.copy(), process=False, visual=visual)


def transform_normals(
    normals: Float[np.ndarray, "V 3"],
    *,
    scale: _Numbers = 1.0,
    rotate_deg: _Numbers = (0.0, 0.0, 0.0),
) -> Float[np.ndarray, "V 3"]:
    """The normals of a mesh placed by `transform_mesh` with the same `scale` and
    `rotate_deg`: mapped by the inverse transpose of its linear part, `R @ (n / s)`, and
    renormalised, so they stay perpendicular to the placed surface under a non-uniform scale
    and keep the side the file gave them under a mirroring one (which flips the winding, not
    the normals). Zero rows (the face normal, `RasterObject.vertex_normals`) stay zero."""
    scale, rotation = _placement(scale, rotate_deg)
    placed = (np.asarray(normals, np.float64) / scale) @ rotation.T
    # Each row over its largest component first, so a scale of 1e20 leaves no row too short
    # to normalise.
    peak = np.abs(placed).max(axis=1, keepdims=True)
    return _unit_rows(placed / np.where(peak > 0, peak, 1.0), np.zeros(3))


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
