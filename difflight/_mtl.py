"""Wavefront MTL material libraries, read for OBJ meshes and written for fitted materials.

A material's statements map onto the fixed-function fields: `Ka` ambient, `Kd` diffuse, `Ks`
specular, `Ke` emission, `Ns` shininess, and `map_Ka`, `map_Kd`, `map_Ks`, `map_Ke` textures.
As the MTL text specifies, a map is multiplied by its colour statement (`Kd 0.5 0.5 0.5` with
`map_Kd` halves the texture); without one the map is used as it is. `illum 1` turns the
highlight off (`Ks` is ignored) and `illum 0` is a constant colour (`Kd` as emission, the
other fields black); other `illum` models keep every field. Statements with no place in the
Phong model (`d`, `Tr`, `Ni`, `Tf`, bump, displacement, reflection and PBR maps) are skipped.
A field a material leaves out takes the scene file's (GL's) default.
"""

import dataclasses
import math
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ._errors import InputError


# MTL statement -> the material field it sets.
COLOR_STATEMENTS = {"Ka": "ambient", "Kd": "diffuse", "Ks": "specular", "Ke": "emission"}
MAP_STATEMENTS = {"map_" + k: field for k, field in COLOR_STATEMENTS.items()}
# Texture map options that change what a texel means, which this reader does not model.
_UNSUPPORTED_OPTIONS = {"-o", "-s", "-t", "-mm", "-bm", "-boost", "-imfchan", "-texres",
                        "-cc", "-type"}
_SKIPPED_OPTION_ARGS = {"-blendu": 1, "-blendv": 1}


@dataclasses.dataclass(frozen=True)
class MtlMap:
    """A `map_K?` statement: the image file and its wrap (`-clamp on` is `"clamp"`)."""

    path: Path
    wrap: str = "repeat"


@dataclasses.dataclass(frozen=True)
class MtlMaterial:
    """One `newmtl` block as given: colours by field, maps by field, `Ns`, `illum`."""

    name: str
    file: Path
    line: int
    colors: Mapping[str, tuple[float, float, float]]
    maps: Mapping[str, MtlMap]
    shininess: float | None
    illum: int | None

    def fields(self) -> tuple[dict[str, tuple[float, float, float]], dict[str, MtlMap]]:
        """The colours and maps per material field after `illum` (see the module)."""
        colors, maps = dict(self.colors), dict(self.maps)
        if self.illum == 0:
            constant = colors.get("diffuse")
            colors = {f: (0.0, 0.0, 0.0) for f in COLOR_STATEMENTS.values()}
            maps = {"emission": maps["diffuse"]} if "diffuse" in maps else {}
            if constant is not None:
                colors["emission"] = constant
            elif "emission" in maps:
                del colors["emission"]
        elif self.illum == 1:
            colors["specular"] = (0.0, 0.0, 0.0)
            maps.pop("specular", None)
        return colors, maps


def read_mtl(path: Path) -> dict[str, MtlMaterial]:
    """The materials of an MTL file by name. **Raises:** `InputError` naming the file and
    line for a missing or unreadable file, a malformed statement or a repeated name."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise InputError(f"{path}: no such MTL file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read MTL file ({e.strerror})") from None
    materials: dict[str, MtlMaterial] = {}
    current = None

    def fail(number: int, message: str):
        raise InputError(f"{path}: line {number}: {message}")

    def finish():
        if current is not None:
            materials[current["name"]] = MtlMaterial(**current)

    for number, raw in enumerate(text.replace("\r\n", "\n").split("\n"), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        keyword, _, rest = line.partition(" ")
        rest = rest.strip()
        if keyword == "newmtl":
            if not rest:
                fail(number, "newmtl: needs a material name")
            finish()
            if rest in materials:
                fail(number, f"newmtl: material '{rest}' is defined twice")
            current = dict(name=rest, file=path, line=number, colors={}, maps={},
                           shininess=None, illum=None)
            continue
        if keyword not in COLOR_STATEMENTS and keyword not in MAP_STATEMENTS \
                and keyword not in ("Ns", "illum"):
            continue  # no place in the Phong model (see the module)
        if current is None:
            fail(number, f"{keyword}: comes before any newmtl")
        if keyword in COLOR_STATEMENTS:
            current["colors"][COLOR_STATEMENTS[keyword]] = _color(rest, keyword, number, fail)
        elif keyword in MAP_STATEMENTS:
            current["maps"][MAP_STATEMENTS[keyword]] = _map(rest, keyword, number, fail,
                                                            path.parent)
        elif keyword == "Ns":
            current["shininess"] = _number(rest, keyword, number, fail, low=0.0)
        else:
            value = _number(rest, keyword, number, fail, low=0.0)
            if value != int(value) or value > 10:
                fail(number, f"illum: must be an integer 0 to 10, got {rest}")
            current["illum"] = int(value)
    finish()
    return materials


def _number(text: str, keyword: str, number: int, fail, *, low=None) -> float:
    try:
        value = float(text)
    except ValueError:
        fail(number, f"{keyword}: must be a number, got {text!r}")
    if not math.isfinite(value) or (low is not None and value < low):
        fail(number, f"{keyword}: must be a finite number >= {low}, got {text}")
    return value


def _color(text: str, keyword: str, number: int, fail) -> tuple[float, float, float]:
    parts = text.split()
    if parts and parts[0] in ("spectral", "xyz"):
        fail(number, f"{keyword}: '{parts[0]}' colours are not supported (give r g b)")
    # `Ka r [g b]`: g and b default to r.
    if len(parts) not in (1, 3):
        fail(number, f"{keyword}: must be 1 or 3 numbers (r g b), got {text!r}")
    values = [_number(p, keyword, number, fail, low=0.0) for p in parts]
    return tuple(values * 3) if len(values) == 1 else tuple(values)


def _map(text: str, keyword: str, number: int, fail, folder: Path) -> MtlMap:
    parts = text.split()
    wrap, k = "repeat", 0
    while k < len(parts) and parts[k].startswith("-"):
        option = parts[k]
        if option == "-clamp" and k + 1 < len(parts) and parts[k + 1] in ("on", "off"):
            wrap = "clamp" if parts[k + 1] == "on" else "repeat"
            k += 2
        elif option in _SKIPPED_OPTION_ARGS:
            k += 1 + _SKIPPED_OPTION_ARGS[option]
        elif option in _UNSUPPORTED_OPTIONS:
            fail(number, f"{keyword}: the option {option} is not supported (it changes how the "
                         "texture maps; bake it into the image or the UVs)")
        else:
            fail(number, f"{keyword}: unknown option {option}")
    name = " ".join(parts[k:])  # file names may hold spaces
    if not name:
        fail(number, f"{keyword}: needs an image file")
    name = name.replace("\\", "/")
    return MtlMap(Path(name) if os.path.isabs(name) else folder / name, wrap)


def _format(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def write_mtl(path: str | os.PathLike, materials: Mapping, *, textures: Mapping | None = None
              ) -> list[Path]:
    """Write materials (name -> `Material` of one material) as an MTL file, and their
    textures (name -> field -> `Texture`) as 16-bit PNG beside it, `STEM.NAME.FIELD.png`
    (sRGB-encoded as the 8/16-bit files a scene reads). A texture with texels above 1 is
    written divided by its largest texel per channel, that factor as its colour statement
    (a map is multiplied by it), so the product is the fitted texture. Floats are written
    with every digit. **Returns:** the files written (the MTL last)."""
    from ._io import write_image

    path = Path(path)
    textures = textures or {}
    written, lines = [], ["# difflight: fitted materials (Phong: Ka Kd Ks Ke Ns)"]
    for name, material in materials.items():
        if any(c.isspace() for c in name):
            raise InputError(f"{path}: material name {name!r} holds white space, which MTL "
                             "cannot store")
        lines += ["", f"newmtl {name}", "illum 2"]
        own = textures.get(name, {})
        for keyword, field in COLOR_STATEMENTS.items():
            texture = own.get(field)
            if texture is None:
                lines.append(f"{keyword} {_format(np.asarray(getattr(material, field)))}")
                continue
            texels = np.asarray(texture.texels, np.float64)
            scale = np.maximum(texels.reshape(-1, 3).max(axis=0), 1.0)
            image = path.parent / f"{path.stem}.{name}.{field}.png"
            write_image(image, texels / scale, bits=16)
            written.append(image)
            lines.append(f"{keyword} {_format(scale)}")
            clamp = " -clamp on" if texture.wrap == "clamp" else ""
            lines.append(f"map_{keyword}{clamp} {image.name}")
        lines.append(f"Ns {float(np.asarray(material.shininess))!r}")
    path.write_text("\n".join(lines) + "\n")
    written.append(path)
    return written


def write_obj(path: str | os.PathLike, scene, *, mtllib: str) -> Path:
    """Write a `Scene`'s objects as one OBJ file in world space, each face under `usemtl`
    of its (front) material, with the UVs and the normals the renderer shades with (`vn` per
    corner, the face normal where a vertex has none; `s 0` and no `vn` for a flat object),
    referring to the material library `mtllib` (a path relative to the OBJ). OBJ has no back
    materials: a two-sided object's back material is left out. **Returns:** the path."""
    from ._raster import mesh_uv, object_vertex_normals

    path = Path(path)
    lines = ["# difflight: the scene's objects in world space", f"mtllib {mtllib}"]
    v_offset = vt_offset = vn_offset = 0
    for k, (obj, raster) in enumerate(zip(scene.objects, scene.raster_objects())):
        vertices = np.asarray(obj.mesh.vertices, np.float64)
        faces = np.asarray(obj.mesh.faces, np.int64).reshape(-1, 3)
        uv = mesh_uv(obj.mesh)
        lines.append(f"o {'_'.join(obj.name.split()) or f'object{k}'}")
        lines += [f"v {_format(p)}" for p in vertices]
        if uv is not None:
            lines += [f"vt {_format(t)}" for t in uv]
        normals, corner_normal = [], None
        if raster.flat:
            lines.append("s 0")
        else:
            corner = object_vertex_normals(raster, k)[faces]
            face = np.asarray(obj.mesh.face_normals, np.float64)[:, None, :]
            corner = np.where((corner == 0).all(axis=-1, keepdims=True), face, corner)
            normals, corner_normal = np.unique(corner.reshape(-1, 3), axis=0,
                                               return_inverse=True)
            corner_normal = corner_normal.reshape(-1, 3)
            lines += [f"vn {_format(n)}" for n in normals]
        names = (np.full(len(faces), obj.material, object) if obj.face_group is None
                 else np.asarray(obj.material, object)[obj.face_group])
        current = None
        for f, (face, name) in enumerate(zip(faces, names)):
            if name != current:
                lines.append(f"usemtl {name}")
                current = name
            corners = []
            for c, i in enumerate(face):  # v/vt/vn, v//vn, v/vt or v
                parts = [str(i + 1 + v_offset)]
                if uv is not None or corner_normal is not None:
                    parts.append("" if uv is None else str(i + 1 + vt_offset))
                if corner_normal is not None:
                    parts.append(str(corner_normal[f, c] + 1 + vn_offset))
                corners.append("/".join(parts))
            lines.append("f " + " ".join(corners))
        v_offset += len(vertices)
        vt_offset += 0 if uv is None else len(uv)
        vn_offset += len(normals)
    path.write_text("\n".join(lines) + "\n")
    return path
