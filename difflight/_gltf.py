"""glTF 2.0 files (`.glb`, `.gltf`): meshes, materials, cameras and `KHR_lights_punctual`
lights, read into world space.

The file is parsed here with `json` and NumPy (the GLB's 12-byte header, its JSON and BIN
chunks, accessors over buffer views) rather than through trimesh, which merges a file's meshes
into one with their textures packed into an atlas (rewriting the UVs) and reads no lights, or
pygltflib, which would be a dependency for what is a page of code.

Conventions (glTF 2.0 specification, sections 3.5-3.10, and `KHR_lights_punctual`):

- Node transforms (`matrix`, or `translation`, `rotation`, `scale` composed as `T R S`) are
  composed from the scene's roots down; vertices are mapped by the world matrix, normals by
  its inverse transpose (renormalised), and a mirroring transform (negative determinant)
  flips each face's winding so that faces stay counter-clockwise seen from outside.
- UVs: glTF's origin is the top-left of the image, GL's (and difflight's, and trimesh's) the
  bottom-left, so a `TEXCOORD` `(u, v)` is kept as `(u, 1 - v)`: a texel lands where the file
  puts it.
- Cameras and lights look down their node's local -Z, with local +Y up.
- Materials are PBR (metallic-roughness), not Phong: only `baseColorFactor` (RGB, times
  `baseColorTexture` when there is one) is read, as the diffuse colour, and `emissiveFactor`
  as the emission; metallic, roughness, alpha, normal, occlusion and emissive maps and material
  extensions are ignored, so the other fields take GL's defaults.
"""

import base64
import dataclasses
import json
import math
import os
import struct
import tempfile
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np

from ._camera import Camera
from ._errors import InputError
from ._light import AbstractLight, DirectionalLight, PointLight, SpotLight
from ._limits import BYTES_PER_FACE, BYTES_PER_VERTEX, Budget, json_depth_error
from ._texture import Texture


FORMATS = ("glb", "gltf")
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
               5125: np.uint32, 5126: np.float32}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_TRIANGLES, _STRIP, _FAN = 4, 5, 6
_MODE_NAMES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP"}
_REPEAT, _CLAMP, _MIRRORED, _NEAREST = 10497, 33071, 33648, 9728
_IMAGE_SUFFIXES = {"image/png": ".png", "image/jpeg": ".jpg"}
# Extensions whose absence would change what the file means: their data is read here.
_READ_EXTENSIONS = {"KHR_lights_punctual", "KHR_materials_emissive_strength"}
# Blender's default (photometric) export writes a 1 W/m^2 sun as 683 lux: intensities this
# far above GL's unit light colours are lux or candela, not a colour.
_PHOTOMETRIC = 100.0


@dataclasses.dataclass(frozen=True)
class GltfPrimitive:
    """One mesh primitive where the node hierarchy places it (a mesh used by two nodes gives
    two), in world space.

    - `name`: `NODE/MESH` with `[k]` for the primitive's index when its mesh has several.
    - `vertices` `(V, 3)` and `faces` `(F, 3)` (counter-clockwise seen from the front).
    - `normals`: the file's unit `NORMAL`s `(V, 3)` in world space, or `None`.
    - `uv`: `(V, 2)` in GL's convention (`v` up from the image's bottom), or `None`.
    - `material`: the name of its material (`GltfScene.materials`).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    uv: np.ndarray | None
    material: str


@dataclasses.dataclass(frozen=True)
class GltfCamera:
    """A camera node in world space. `fov_y_deg` is `yfov` in degrees (perspective),
    `ortho_height` twice `ymag` (orthographic); `aspect` the file's `aspectRatio` (or
    `xmag / ymag`), `None` when it leaves it to the viewport."""

    name: str
    eye: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    projection: str
    fov_y_deg: float | None
    ortho_height: float | None
    aspect: float | None

    def camera(self, width: int, height: int) -> Camera:
        """This camera at `width` x `height` pixels (its vertical view kept; the horizontal
        one follows `width / height`)."""
        return Camera(eye=self.eye, look_at=self.look_at, up=self.up, width=width,
                      height=height, projection=self.projection,
                      **({"fov_y_deg": self.fov_y_deg} if self.projection == "perspective"
                         else {"ortho_height": self.ortho_height}))


@dataclasses.dataclass(frozen=True)
class GltfScene:
    """What `read_gltf` reads from a glTF file.

    - `primitives`: every mesh primitive the scene's nodes place, in node order.
    - `materials`: by unique name (`materials[i].name`; `material_i` when missing, `_i` added
      when taken), the fields the file gives in a scene file's terms: `diffuse` (an RGB, or a
      `Texture`: `baseColorTexture` times `baseColorFactor`) and, when not black,
      `emission`. `default`, glTF's default material (white),
      is there when a primitive names none.
    - `cameras`: the camera nodes in node order (depth first from the scene's roots).
    - `lights`: the nodes' `KHR_lights_punctual` lights as GL lights, in node order.
    - `notes`: one line each on what was approximated or ignored (a scene warns them as
      `InputNote`s).
    """

    path: Path
    primitives: tuple[GltfPrimitive, ...]
    materials: dict[str, dict[str, Any]]
    cameras: tuple[GltfCamera, ...]
    lights: tuple[AbstractLight, ...]
    notes: tuple[str, ...]

    def camera(self, name: str | None = None) -> GltfCamera:
        """The camera node or camera named `name` (the first in node order when `None`)."""
        if not self.cameras:
            raise InputError(f"{self.path}: the file has no camera")
        if name is None:
            return self.cameras[0]
        for camera in self.cameras:
            if camera.name == name:
                return camera
        names = ", ".join(repr(c.name) for c in self.cameras)
        raise InputError(f"{self.path}: no camera named {name!r} (the file has {names})")


def spot_exponent(inner: float, outer: float) -> tuple[float, float]:
    """GL's spot exponent `e` closest to glTF's cone falloff, and the error of the fit.

    glTF's spot factor is `clamp((cos a - cos outer) / (cos inner - cos outer), 0, 1)^2` at
    angle `a` off the axis; GL's is `cos(a)^e` within `cutoff = outer`. `e` minimises their
    squared difference over the cone's solid angle (uniform in `cos a` over
    `[cos outer, 1]`: each direction the light sends counts once).

    **Returns:** `(e, rms)`, `rms` the root mean square difference over the cone.
    """
    from scipy.optimize import minimize_scalar

    c = np.linspace(math.cos(outer), 1.0, 2001)
    span = max(math.cos(inner) - math.cos(outer), 1e-3)  # the extension's own floor
    target = np.clip((c - math.cos(outer)) / span, 0.0, 1.0) ** 2

    def rms(e):
        return float(np.sqrt(np.mean((c ** e - target) ** 2)))

    # A coarse log grid brackets the minimum; a bounded search refines it.
    grid = np.concatenate([[0.0], np.geomspace(1e-2, 1e5, 71)])
    best = int(np.argmin([rms(e) for e in grid]))
    low, high = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    found = minimize_scalar(rms, bounds=(low, high), method="bounded",
                            options={"xatol": 1e-6 * max(high, 1.0)})
    e = float(found.x) if found.fun <= rms(grid[best]) else float(grid[best])
    return e, rms(e)


def read_gltf(path: str | os.PathLike, *, budget: Budget | None = None,
              light_scale: float = 1.0) -> GltfScene:
    """Read a `.glb` or `.gltf` file (with its `.bin` and image files, or data URIs).

    **Arguments:**

    - `path`: the file.
    - `budget`: keyword only; counts the memory its meshes (from the accessors' counts, times
      the nodes that use each mesh) and textures will take before they are built, and refuses
      them over the limit.
    - `light_scale`: keyword only; multiplies every light's `color * intensity` (1: the file's
      intensities as GL light colours).

    **Returns:** a `GltfScene`.

    **Raises:** `InputError`, one line naming the file and the field, for a missing or malformed
    file, an index to a missing item, a primitive that is not triangles (strips and fans are
    converted), a required extension not read here, or values out of range.
    """
    return _Reader(Path(path), budget).scene(light_scale)


class _Reader:
    """One file's JSON and binary data, read on demand, every error naming the field."""

    def __init__(self, path: Path, budget: Budget | None):
        self.path, self.budget = path, budget
        if not path.exists():
            raise InputError(f"{path}: no such glTF file")
        if path.is_dir():
            raise InputError(f"{path}: is a directory, not a glTF file")
        data = self.read(path, "")
        self.bin = None
        text = self._glb_chunks(data) if path.suffix.lower() == ".glb" or data[:4] == b"glTF" \
            else data
        try:
            text = text.decode("utf-8")
            # Python's JSON parser recurses: a file nested 100,000 deep would end in
            # RecursionError.
            too_deep = json_depth_error(text)
            if too_deep:
                self.fail("", f"invalid JSON: {too_deep}")
            self.json = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{path}: not glTF JSON ({' '.join(str(e).split())})") from None
        if not isinstance(self.json, dict):
            self.fail("", "the JSON must be an object")
        version = str(self.json.get("asset", {}).get("version", "")) if isinstance(
            self.json.get("asset"), dict) else ""
        if not version.startswith("2."):
            self.fail("asset.version", f"must be 2.x (glTF 2.0), got {version or 'none'!r}")
        unread = [e for e in self.array("extensionsRequired")
                  if not isinstance(e, str) or e not in _READ_EXTENSIONS]
        if unread:
            self.fail("extensionsRequired", f"needs {', '.join(map(str, unread))}, which "
                                            "difflight does not read")
        self.notes: list[str] = []
        self.buffers: dict[int, bytes] = {}

    def read(self, file: Path, where: str) -> bytes:
        """A file's bytes, counted against the budget before they are read."""
        try:
            size = file.stat().st_size
            if self.budget is not None:
                self.budget.add(f"{file} ({size:,} bytes)", size)
            return file.read_bytes()
        except OSError as e:
            self.fail(where, f"cannot read {file} ({e.strerror})")
        except InputError as e:
            self.fail(where, str(e))

    def fail(self, where: str, message: str):
        text = f"{self.path}: {where + ': ' if where else ''}{message}"
        raise InputError(text.replace("\r", "\\r").replace("\n", "\\n"))

    def _glb_chunks(self, data: bytes) -> bytes:
        if len(data) < 20:
            self.fail("", f"not a GLB file ({len(data)} bytes, shorter than its headers)")
        magic, version, length = struct.unpack_from("<III", data, 0)
        if magic != _GLB_MAGIC:
            self.fail("", "not a GLB file (its first 4 bytes are not 'glTF')")
        if version != 2:
            self.fail("", f"GLB version {version}, expected 2")
        if length > len(data):
            self.fail("", f"truncated: the header says {length} bytes, the file has {len(data)}")
        chunks, offset = [], 12
        while offset + 8 <= length:
            size, kind = struct.unpack_from("<II", data, offset)
            if offset + 8 + size > length:
                self.fail("", f"truncated chunk at byte {offset} ({size} bytes)")
            chunks.append((kind, data[offset + 8:offset + 8 + size]))
            offset += 8 + size
        if not chunks or chunks[0][0] != _JSON_CHUNK:
            self.fail("", "the GLB's first chunk is not JSON")
        self.bin = next((body for kind, body in chunks[1:] if kind == _BIN_CHUNK), None)
        return chunks[0][1]

    # Typed access to the JSON, every error naming the field.

    def array(self, key: str) -> list:
        value = self.json.get(key, [])
        if not isinstance(value, list):
            self.fail(key, "must be a list")
        return value

    def item(self, key: str, index: Any, where: str) -> dict:
        items = self.array(key)
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(items):
            self.fail(where, f"refers to {key}[{json.dumps(index)}], but the file has "
                             f"{len(items)} {key}")
        if not isinstance(items[index], dict):
            self.fail(f"{key}[{index}]", "must be an object")
        return items[index]

    def numbers(self, value: Any, where: str, count: int) -> np.ndarray:
        if (not isinstance(value, list) or len(value) != count or any(
                isinstance(x, bool) or not isinstance(x, int | float) for x in value)):
            self.fail(where, f"must be a list of {count} numbers, got {json.dumps(value)}")
        array = np.asarray(value, np.float64)
        if not np.isfinite(array).all():
            self.fail(where, "must be finite")
        return array

    def number(self, obj: dict, key: str, where: str, default=None, *, low=None) -> float:
        value = obj.get(key, default)
        if value is None:
            self.fail(where, f"missing required field '{key}'")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(
                value) or (low is not None and value < low):
            bound = f" >= {low}" if low is not None else ""
            self.fail(f"{where}.{key}", f"must be a finite number{bound}, got {json.dumps(value)}")
        return float(value)

    # Binary data.

    def buffer(self, index: Any, where: str) -> bytes:
        buffer = self.item("buffers", index, where)
        if index in self.buffers:
            return self.buffers[index]
        where = f"buffers[{index}]"
        uri = buffer.get("uri")
        if uri is None:
            if self.bin is None:
                self.fail(where, "has no uri and the file no GLB BIN chunk")
            data = self.bin
        else:
            data = self.uri(uri, f"{where}.uri")
        length = buffer.get("byteLength")
        if isinstance(length, int) and length > len(data):
            self.fail(where, f"byteLength is {length} but the data has {len(data)} bytes")
        self.buffers[index] = data
        return data

    def uri(self, uri: Any, where: str) -> bytes:
        if not isinstance(uri, str):
            self.fail(where, "must be a string")
        if uri.startswith("data:"):
            header, _, payload = uri.partition(",")
            if not header.endswith(";base64"):
                self.fail(where, "a data URI must be base64-encoded")
            try:
                return base64.b64decode(payload, validate=True)
            except ValueError:
                self.fail(where, "is not valid base64")
        return self.read(self.path.parent / urllib.parse.unquote(uri), where)

    def view(self, index: Any, where: str) -> memoryview:
        view = self.item("bufferViews", index, where)
        where = f"bufferViews[{index}]"
        data = self.buffer(view.get("buffer"), f"{where}.buffer")
        start = int(self.number(view, "byteOffset", where, 0, low=0))
        length = int(self.number(view, "byteLength", where, low=1))
        if start + length > len(data):
            self.fail(where, f"bytes [{start}, {start + length}) lie past its buffer's "
                             f"{len(data)} bytes")
        return memoryview(data)[start:start + length]

    def accessor(self, index: Any, where: str, types: tuple[str, ...],
                 components: tuple[int, ...]) -> np.ndarray:
        """The accessor's elements as `(count, width)` (normalised integers as floats)."""
        accessor = self.item("accessors", index, where)
        where = f"accessors[{index}]"
        kind, component = accessor.get("type"), accessor.get("componentType")
        if kind not in types or component not in components:
            self.fail(where, f"type {kind} of componentType {component}: expected "
                             f"{' or '.join(types)} of {' or '.join(map(str, components))}")
        if "sparse" in accessor:
            self.fail(where, "sparse accessors are not read")
        count = int(self.number(accessor, "count", where, low=1))
        width, dtype = _WIDTHS[kind], np.dtype(_COMPONENTS[component]).newbyteorder("<")
        if "bufferView" not in accessor:  # no data: zeros, as the specification says
            return np.zeros((count, width), dtype)
        view = self.view(accessor["bufferView"], f"{where}.bufferView")
        element = width * dtype.itemsize
        stride = int(self.number(self.json["bufferViews"][accessor["bufferView"]], "byteStride",
                                 f"bufferViews[{accessor['bufferView']}]", element, low=1))
        start = int(self.number(accessor, "byteOffset", where, 0, low=0))
        end = start + stride * (count - 1) + element
        if stride < element or end > len(view):
            self.fail(where, f"{count} elements of {element} bytes every {stride} from byte "
                             f"{start} need {end} bytes, its bufferView has {len(view)}")
        values = np.ndarray((count, width), dtype, buffer=view, offset=start,
                            strides=(stride, dtype.itemsize)).copy()
        if accessor.get("normalized") and dtype.kind in "iu":
            limit = np.iinfo(dtype).max
            values = np.maximum(values / limit, -1.0)
        return values

    # The scene.

    def scene(self, light_scale: float) -> GltfScene:
        self.material_names = self._material_names()
        roots = self._roots()
        primitives, cameras, lights = [], [], []
        placed = self._placements(roots)
        self._count_memory(placed)
        for index, matrix in placed:
            node = self.json["nodes"][index]
            where = f"nodes[{index}]"
            name = str(node.get("name", where))
            if "mesh" in node:
                primitives.extend(self._primitives(node["mesh"], matrix, name, where))
                if "skin" in node:
                    self.notes.append(f"{self.path}: {where}: skin ignored (the mesh as stored)")
            if "camera" in node:
                cameras.append(self._camera(node["camera"], matrix, node.get("name"), where))
            light = node.get("extensions", {}).get("KHR_lights_punctual") if isinstance(
                node.get("extensions"), dict) else None
            if light is not None:
                lights.append(self._light(light, matrix, where, light_scale))
        used = {p.material for p in primitives}
        materials = {name: self._material(i) for i, name in enumerate(self.material_names)
                     if name in used}
        if "default" in used and "default" not in materials:
            materials["default"] = {"diffuse": (1.0, 1.0, 1.0)}
        return GltfScene(self.path, tuple(primitives), materials, tuple(cameras),
                         tuple(lights), tuple(self.notes))

    def _roots(self) -> list:
        scenes = self.array("scenes")
        if scenes:
            scene = self.json.get("scene", 0)
            chosen = self.item("scenes", scene, "scene")
            roots = chosen.get("nodes", [])
            if not isinstance(roots, list):
                self.fail(f"scenes[{scene}].nodes", "must be a list")
            return roots
        # No scenes: every node no other node lists as a child is a root.
        children = {c for node in self.array("nodes") if isinstance(node, dict)
                    for c in node.get("children", []) if isinstance(c, int)}
        return [i for i in range(len(self.array("nodes"))) if i not in children]

    def _placements(self, roots: list) -> list[tuple[int, np.ndarray]]:
        """Every node under the roots, depth first, with its world matrix."""
        out, seen = [], set()
        stack = [(r, np.eye(4), "scene.nodes") for r in reversed(roots)]
        while stack:
            index, parent, where = stack.pop()
            node = self.item("nodes", index, where)
            if index in seen:
                self.fail(f"nodes[{index}]", "is reached twice in the hierarchy (a cycle, or "
                                             "two parents)")
            seen.add(index)
            matrix = parent @ self._local(node, f"nodes[{index}]")
            out.append((index, matrix))
            children = node.get("children", [])
            if not isinstance(children, list):
                self.fail(f"nodes[{index}].children", "must be a list")
            stack.extend((c, matrix, f"nodes[{index}].children")
                         for c in reversed(children))
        return out

    def _local(self, node: dict, where: str) -> np.ndarray:
        if "matrix" in node:
            return self.numbers(node["matrix"], f"{where}.matrix", 16).reshape(4, 4).T
        t = self.numbers(node.get("translation", [0, 0, 0]), f"{where}.translation", 3)
        x, y, z, w = self.numbers(node.get("rotation", [0, 0, 0, 1]), f"{where}.rotation", 4)
        s = self.numbers(node.get("scale", [1, 1, 1]), f"{where}.scale", 3)
        norm = math.sqrt(x * x + y * y + z * z + w * w)
        if norm == 0:
            self.fail(f"{where}.rotation", "must be a non-zero quaternion")
        x, y, z, w = x / norm, y / norm, z / norm, w / norm
        rotation = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
        matrix = np.eye(4)
        matrix[:3, :3] = rotation * s
        matrix[:3, 3] = t
        return matrix

    def _count_memory(self, placed: list[tuple[int, np.ndarray]]) -> None:
        """Count the placed meshes from their accessors' counts before reading them (a mesh
        placed by many nodes is counted for each)."""
        if self.budget is None:
            return
        accessors = self.array("accessors")

        def count(index) -> int:
            valid = isinstance(index, int) and 0 <= index < len(accessors)
            value = accessors[index].get("count", 0) if valid and isinstance(
                accessors[index], dict) else 0
            return value if isinstance(value, int) else 0

        vertices = faces = 0
        for index, _ in placed:
            node = self.json["nodes"][index]
            if "mesh" not in node:
                continue
            mesh = self.item("meshes", node["mesh"], f"nodes[{index}].mesh")
            primitives = mesh.get("primitives")
            for primitive in primitives if isinstance(primitives, list) else []:
                if not isinstance(primitive, dict) or not isinstance(
                        primitive.get("attributes"), dict):
                    continue  # reported when the primitive is read
                v = count(primitive["attributes"].get("POSITION"))
                vertices += v
                faces += (count(primitive["indices"]) if "indices" in primitive else v) // 3 + 1
        try:
            self.budget.add(f"the meshes' {vertices:,} vertices and about {faces:,} faces",
                            faces * BYTES_PER_FACE + vertices * BYTES_PER_VERTEX)
        except InputError as e:
            self.fail("meshes", str(e))

    def _primitives(self, index: Any, matrix: np.ndarray, node_name: str, where: str):
        mesh = self.item("meshes", index, f"{where}.mesh")
        primitives = mesh.get("primitives")
        if not isinstance(primitives, list) or not primitives:
            self.fail(f"meshes[{index}].primitives", "must be a non-empty list")
        mesh_name = str(mesh.get("name", f"mesh{index}"))
        linear = matrix[:3, :3]
        if abs(np.linalg.det(linear)) < 1e-300:
            self.fail(where, "its world transform is singular (a zero scale)")
        normal_matrix = np.linalg.inv(linear).T
        for k, primitive in enumerate(primitives):
            at = f"meshes[{index}].primitives[{k}]"
            if not isinstance(primitive, dict):
                self.fail(at, "must be an object")
            attributes = primitive.get("attributes")
            if not isinstance(attributes, dict) or "POSITION" not in attributes:
                self.fail(f"{at}.attributes", "needs a POSITION accessor")
            positions = self.accessor(attributes["POSITION"], f"{at}.attributes.POSITION",
                                      ("VEC3",), (5126,)).astype(np.float64)
            if not np.isfinite(positions).all():
                self.fail(f"{at}.attributes.POSITION", "has NaN or inf values")
            faces = self._faces(primitive, len(positions), at)
            normals = None
            if "NORMAL" in attributes:
                normals = self.accessor(attributes["NORMAL"], f"{at}.attributes.NORMAL",
                                        ("VEC3",), (5126,)).astype(np.float64)
                if len(normals) != len(positions):
                    self.fail(f"{at}.attributes.NORMAL", f"has {len(normals)} elements, "
                                                         f"POSITION {len(positions)}")
                normals = normals @ normal_matrix.T
                length = np.linalg.norm(normals, axis=1, keepdims=True)
                normals = np.where(length > 0, normals / np.where(length > 0, length, 1), 0.0)
            material = primitive.get("material")
            name = "default" if material is None else self.material_names[
                self._index("materials", material, f"{at}.material")]
            uv = self._uv(primitive, material, attributes, len(positions), at)
            if "targets" in primitive:
                self.notes.append(f"{self.path}: {at}: morph targets ignored (the base shape)")
            vertices = positions @ linear.T + matrix[:3, 3]
            if np.linalg.det(linear) < 0:  # mirrored: keep the faces counter-clockwise
                faces = faces[:, [0, 2, 1]]
            suffix = f"[{k}]" if len(primitives) > 1 else ""
            yield GltfPrimitive(f"{node_name}/{mesh_name}{suffix}", vertices, faces, normals,
                                uv, name)

    def _index(self, key: str, index: Any, where: str) -> int:
        self.item(key, index, where)
        return index

    def _faces(self, primitive: dict, vertices: int, where: str) -> np.ndarray:
        mode = primitive.get("mode", _TRIANGLES)
        if mode not in (_TRIANGLES, _STRIP, _FAN):
            self.fail(f"{where}.mode", f"{_MODE_NAMES.get(mode, json.dumps(mode))} primitives "
                                       "are not surfaces (expected triangles, strips or fans)")
        if "indices" in primitive:
            indices = self.accessor(primitive["indices"], f"{where}.indices", ("SCALAR",),
                                    (5121, 5123, 5125))[:, 0].astype(np.int64)
        else:
            indices = np.arange(vertices)
        if len(indices) and indices.max() >= vertices:
            self.fail(f"{where}.indices", f"index {int(indices.max())} is past the "
                                          f"{vertices} vertices")
        if mode == _TRIANGLES:
            if len(indices) % 3:
                self.fail(where, f"{len(indices)} indices do not make whole triangles")
            faces = indices.reshape(-1, 3)
        else:
            if len(indices) < 3:
                self.fail(where, f"a strip or fan needs 3 or more indices, got {len(indices)}")
            i = np.arange(len(indices) - 2)
            # The specification's orders: strip (i, i + 1 + i % 2, i + 2 - i % 2), fan
            # (i + 1, i + 2, 0); both keep every triangle's winding.
            corners = ((i, i + 1 + i % 2, i + 2 - i % 2) if mode == _STRIP
                       else (i + 1, i + 2, np.zeros_like(i)))
            faces = np.stack([indices[c] for c in corners], axis=1)
        if not len(faces):
            self.fail(where, "has no triangles")
        return faces

    def _uv(self, primitive: dict, material: Any, attributes: dict, vertices: int,
            where: str) -> np.ndarray | None:
        channel = 0
        if material is not None:
            texture = self._base_color(self.json["materials"][material]).get("baseColorTexture")
            if isinstance(texture, dict):
                channel = texture.get("texCoord", 0)
        key = f"TEXCOORD_{channel}"
        if key not in attributes:
            return None
        uv = self.accessor(attributes[key], f"{where}.attributes.{key}", ("VEC2",),
                           (5126, 5121, 5123)).astype(np.float64)
        if len(uv) != vertices or not np.isfinite(uv).all():
            self.fail(f"{where}.attributes.{key}", f"must hold {vertices} finite UVs")
        return np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)

    # Materials.

    def _material_names(self) -> list[str]:
        names: list[str] = []
        for i, material in enumerate(self.array("materials")):
            name = material.get("name") if isinstance(material, dict) else None
            name = name if isinstance(name, str) and name else f"material_{i}"
            while name in names or name == "default":
                name = f"{name}_{i}"
            names.append(name)
        return names

    def _base_color(self, material: Any) -> dict:
        pbr = material.get("pbrMetallicRoughness", {}) if isinstance(material, dict) else {}
        return pbr if isinstance(pbr, dict) else {}

    def _material(self, index: int) -> dict[str, Any]:
        material = self.item("materials", index, "materials")
        where = f"materials[{index}]"
        pbr = self._base_color(material)
        factor = self.numbers(pbr.get("baseColorFactor", [1, 1, 1, 1]),
                              f"{where}.pbrMetallicRoughness.baseColorFactor", 4)[:3]
        if (factor < 0).any():
            self.fail(f"{where}.pbrMetallicRoughness.baseColorFactor", "must be >= 0")
        fields: dict[str, Any] = {"diffuse": tuple(float(x) for x in factor)}
        if "baseColorTexture" in pbr:
            image = self._texture(pbr["baseColorTexture"],
                                  f"{where}.pbrMetallicRoughness.baseColorTexture")
            fields["diffuse"] = image.with_texels(np.asarray(image.texels) * factor)
        emission = self.numbers(material.get("emissiveFactor", [0, 0, 0]),
                                f"{where}.emissiveFactor", 3)
        extensions = material.get("extensions")
        strength = extensions.get("KHR_materials_emissive_strength") if isinstance(
            extensions, dict) else None
        if isinstance(strength, dict) and "emissiveStrength" in strength:
            emission = emission * self.number(strength, "emissiveStrength", where, low=0.0)
        if (emission < 0).any():
            self.fail(f"{where}.emissiveFactor", "must be >= 0")
        if emission.any():
            fields["emission"] = tuple(float(x) for x in emission)
        return fields

    def _texture(self, info: Any, where: str) -> Texture:
        from ._io import read_image

        if not isinstance(info, dict):
            self.fail(where, "must be an object")
        texture = self.item("textures", info.get("index"), f"{where}.index")
        at = f"textures[{info['index']}]"
        if "extensions" in info and "KHR_texture_transform" in info["extensions"]:
            self.notes.append(f"{self.path}: {where}: KHR_texture_transform ignored")
        image = self.item("images", texture.get("source"), f"{at}.source")
        image_at = f"images[{texture['source']}]"
        wrap, filter = "repeat", "linear"
        if "sampler" in texture:
            sampler = self.item("samplers", texture["sampler"], f"{at}.sampler")
            modes = [sampler.get(axis, _REPEAT) for axis in ("wrapS", "wrapT")]
            if not all(m in (_REPEAT, _CLAMP, _MIRRORED) for m in modes):
                self.fail(f"samplers[{texture['sampler']}]", f"wrap modes must be {_REPEAT}, "
                                                             f"{_CLAMP} or {_MIRRORED}")
            if modes == [_CLAMP, _CLAMP]:
                wrap = "clamp"
            elif modes != [_REPEAT, _REPEAT]:
                self.notes.append(f"{self.path}: samplers[{texture['sampler']}]: wrap modes "
                                  f"{modes} sampled as GL_REPEAT (only REPEAT and "
                                  "CLAMP_TO_EDGE on both axes are kept)")
            filter = "nearest" if sampler.get("magFilter") == _NEAREST else "linear"
        limit = None if self.budget is None else self.budget.limit
        if "uri" in image and not str(image["uri"]).startswith("data:"):
            file = self.path.parent / urllib.parse.unquote(str(image["uri"]))
            try:
                pixels = read_image(file, max_memory=limit).pixels
            except InputError as e:
                self.fail(f"{image_at}.uri", str(e))
        else:
            if "uri" in image:
                data = self.uri(image["uri"], f"{image_at}.uri")
                mime = image["uri"][5:].partition(";")[0]
            else:
                data = bytes(self.view(image.get("bufferView"), f"{image_at}.bufferView"))
                mime = image.get("mimeType")
            if not isinstance(mime, str) or mime not in _IMAGE_SUFFIXES:
                self.fail(image_at, f"image type {mime!r}: expected "
                                    f"{' or '.join(_IMAGE_SUFFIXES)}")
            # OpenImageIO's Python binding reads files only (no in-memory IOProxy).
            with tempfile.TemporaryDirectory() as folder:
                file = Path(folder) / f"image{_IMAGE_SUFFIXES[mime]}"
                file.write_bytes(data)
                try:
                    pixels = read_image(file, max_memory=limit).pixels
                except InputError as e:
                    self.fail(image_at, str(e).replace(str(file), "the embedded image"))
        if self.budget is not None:
            h, w = pixels.shape[:2]
            try:
                self.budget.add(f"a {w}x{h} texture", w * h * 3 * 8 * 4)
            except InputError as e:
                self.fail(image_at, str(e))
        return Texture(np.asarray(pixels, np.float64), wrap=wrap, filter=filter)

    # Cameras and lights.

    def _camera(self, index: Any, matrix: np.ndarray, node_name: Any, where: str) -> GltfCamera:
        camera = self.item("cameras", index, f"{where}.camera")
        at = f"cameras[{index}]"
        kind = camera.get("type")
        eye, forward, up = self._frame(matrix, where)
        if kind == "perspective":
            params = camera.get("perspective")
            if not isinstance(params, dict):
                self.fail(f"{at}.perspective", "must be an object")
            yfov = self.number(params, "yfov", f"{at}.perspective", low=0.0)
            if not 0.0 < yfov < math.pi:
                self.fail(f"{at}.perspective.yfov", f"must be in (0, pi), got {yfov}")
            aspect = (self.number(params, "aspectRatio", f"{at}.perspective", low=1e-6)
                      if "aspectRatio" in params else None)
            fov, height = math.degrees(yfov), None
        elif kind == "orthographic":
            params = camera.get("orthographic")
            if not isinstance(params, dict):
                self.fail(f"{at}.orthographic", "must be an object")
            ymag = self.number(params, "ymag", f"{at}.orthographic")
            xmag = self.number(params, "xmag", f"{at}.orthographic")
            if ymag == 0 or xmag == 0:
                self.fail(f"{at}.orthographic", "xmag and ymag must not be zero")
            fov, height, aspect = None, 2.0 * abs(ymag), abs(xmag / ymag)
        else:
            self.fail(f"{at}.type", f"must be perspective or orthographic, got {kind!r}")
        # Named as its node (Blender's object name), else as the camera itself.
        name = next((n for n in (node_name, camera.get("name")) if isinstance(n, str) and n), where)
        return GltfCamera(name, tuple(eye), tuple(eye + forward), tuple(up), kind, fov, height,
                          aspect)

    def _light(self, ref: Any, matrix: np.ndarray, where: str, scale: float) -> AbstractLight:
        at = f"{where}.extensions.KHR_lights_punctual"
        if not isinstance(ref, dict):
            self.fail(at, "must be an object")
        extension = self.json.get("extensions", {}).get("KHR_lights_punctual", {}) if isinstance(
            self.json.get("extensions"), dict) else {}
        lights = extension.get("lights", []) if isinstance(extension, dict) else []
        if not isinstance(lights, list):
            self.fail("extensions.KHR_lights_punctual.lights", "must be a list")
        index = ref.get("light")
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(lights):
            self.fail(f"{at}.light", f"refers to light {json.dumps(index)}, but the file's "
                                     f"KHR_lights_punctual has {len(lights)} lights")
        light = lights[index]
        here = f"extensions.KHR_lights_punctual.lights[{index}]"
        if not isinstance(light, dict):
            self.fail(here, "must be an object")
        color = self.numbers(light.get("color", [1, 1, 1]), f"{here}.color", 3)
        intensity = self.number(light, "intensity", here, 1.0, low=0.0)
        if (color < 0).any():
            self.fail(f"{here}.color", "must be >= 0")
        colors = dict(ambient=(0.0, 0.0, 0.0), diffuse=color * intensity * scale,
                      specular=color * intensity * scale)
        name = repr(light["name"]) if isinstance(light.get("name"), str) else here
        if intensity * scale > _PHOTOMETRIC:
            self.notes.append(
                f"{self.path}: light {name}: intensity {intensity:g} (x light_scale {scale:g}) is "
                "photometric (lux or candela; Blender's default export): used as the GL light "
                "colour as it is; set light_scale (1/683 for Blender's watts) or export with "
                "export_import_convert_lighting_mode='COMPAT'")
        eye, forward, _ = self._frame(matrix, where)
        kind = light.get("type")
        if kind == "directional":
            return DirectionalLight(direction=forward, **colors)
        if "range" in light:
            self.notes.append(f"{self.path}: light {name}: range ignored (an unbounded 1/d^2 "
                              "falloff)")
        if kind == "point":
            return PointLight(position=eye, attenuation=(0.0, 0.0, 1.0), **colors)
        if kind != "spot":
            self.fail(f"{here}.type", f"must be directional, point or spot, got {kind!r}")
        spot = light.get("spot", {})
        if not isinstance(spot, dict):
            self.fail(f"{here}.spot", "must be an object")
        inner = self.number(spot, "innerConeAngle", f"{here}.spot", 0.0, low=0.0)
        outer = self.number(spot, "outerConeAngle", f"{here}.spot", math.pi / 4, low=0.0)
        if not inner < outer <= math.pi / 2:
            self.fail(f"{here}.spot", "needs 0 <= innerConeAngle < outerConeAngle <= pi/2, got "
                                      f"{inner} and {outer}")
        exponent, error = spot_exponent(inner, outer)
        self.notes.append(
            f"{self.path}: light {name}: glTF's smooth spot falloff (inner "
            f"{math.degrees(inner):.3g} deg, outer {math.degrees(outer):.3g} deg) approximated "
            f"by GL's cos^{exponent:.3g} within a {math.degrees(outer):.3g} deg cutoff (RMS "
            f"error {error:.2g} of the full spot factor over the cone)")
        return SpotLight(position=eye, direction=forward, cutoff_deg=math.degrees(outer),
                         exponent=exponent, attenuation=(0.0, 0.0, 1.0), **colors)

    def _frame(self, matrix: np.ndarray, where: str
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A camera's or light's world position, forward (local -Z) and up (local +Y)."""
        forward, up = matrix[:3, :3] @ (0.0, 0.0, -1.0), matrix[:3, :3] @ (0.0, 1.0, 0.0)
        if min(np.linalg.norm(forward), np.linalg.norm(up)) < 1e-12:
            self.fail(where, "its world transform is singular (a zero scale)")
        return (matrix[:3, 3].copy(), forward / np.linalg.norm(forward),
                up / np.linalg.norm(up))
