"""Wavefront OBJ meshes read as the file states them: positions, texture coordinates, normals
(`vn`) and smoothing groups (`s`) per face corner, parts (`o`, `g`) and material groups
(`usemtl`, `mtllib`).

Polygons are fan-triangulated in file order (quads as `(a, b, c), (c, d, a)`, n-gons as
`(a, b, c), (a, c, d), ...`: the corner order trimesh gave them); indices may be negative
(relative to the statements above the face, as the OBJ text allows). A vertex of the mesh is
one distinct `(v, vt, vn)` of the file's corners, or `(v, vt, smoothing group)` where a face
has no `vn`, so a position with other normals on other faces is split there (a hard edge)
and kept where they agree. Vectorised in NumPy: a million faces read in seconds.
"""

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
from jaxtyping import Float, Int

from ._errors import InputError


# Smoothing codes of a face without `vn`: -1 flat (`s 0`, `s off`), 0 smooth before any `s`
# line, 1, 2, ... the file's smoothing groups in order of appearance.
_FLAT, _UNGROUPED = -1, 0
_NEWLINE, _SPACE, _SLASH = 10, 32, 47


class ObjMesh(NamedTuple):
    """An OBJ file (or one part of it) as triangles over its distinct face corners.

    - `vertices`, `faces`: `(V, 3)` positions and `(F, 3)` triangles, in file order.
    - `uv`: `(V, 2)` the file's `vt` where every face has them, else `None`.
    - `normals`, `smoothing`: where the file states normals at all (a corner's `vn`, or `s`), the
      corner's `vn` `(V, 3)` (zero rows elsewhere), and `(V,)` the smoothing group whose faces
      a vertex's normal is to be computed over (welded at equal positions, `0` for faces
      before any `s` line), `-1` where it has none: a `vn`, or a flat face (`s 0`, `s off`:
      the face normal). Both `None` where the file has neither `vn` nor `s`.
    - `material_names`, `face_material`: the `usemtl` names (`""` first, for faces before any)
      and `(F,)` each face's index into them; `None` and an empty tuple without `usemtl`.
    - `libraries`: the MTL files its `mtllib` lines name, resolved against its folder.
    - `parts`: the names of its `o` and `g` lines, in file order.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    uv: Float[np.ndarray, "V 2"] | None
    normals: Float[np.ndarray, "V 3"] | None
    smoothing: Int[np.ndarray, " V"] | None
    material_names: tuple[str, ...]
    face_material: Int[np.ndarray, " F"] | None
    libraries: tuple[Path, ...]
    parts: tuple[str, ...]


def mtllib_paths(folder: Path, names: str) -> list[Path]:
    """The MTL files an `mtllib` line names: several, space-separated, or one whose name
    holds spaces (as Blender writes it, unquoted) where the whole line names a file."""
    whole = folder / names.strip().replace("\\", "/")
    if " " in names.strip() and whole.is_file():
        return [whole]
    return [folder / n.replace("\\", "/") for n in names.split()]


class _Lines:
    """The file's text with the offsets of its lines, for vectorised access and for errors
    that name a line (comments and `\\` continuations blanked in place, so offsets hold)."""

    def __init__(self, path: Path, data: bytes):
        self.path = path
        text = np.frombuffer(data + b"\n", np.uint8).copy()
        self.physical = np.flatnonzero(text == _NEWLINE)  # for line numbers
        text[(text == 9) | (text == 13)] = _SPACE  # tabs, and the \r of \r\n
        hashes = np.flatnonzero(text == ord("#"))
        if len(hashes):
            line = np.searchsorted(self.physical, hashes)
            first = np.r_[True, np.diff(line) != 0]  # one comment per line
            text[_mask(len(text), hashes[first], self.physical[line[first]])] = _SPACE
        continued = np.flatnonzero((text[:-1] == ord("\\")) & (text[1:] == _NEWLINE))
        text[continued] = text[continued + 1] = _SPACE
        self.end = np.flatnonzero(text == _NEWLINE)
        self.text = np.concatenate([text, np.full(3, _NEWLINE, np.uint8)])
        # Leading blanks skipped: the first byte of each line that is not a space.
        self.first = np.r_[0, self.end[:-1] + 1]
        blank = np.flatnonzero(self.text[self.first] == _SPACE)
        while len(blank):
            self.first[blank] += 1
            blank = blank[self.text[self.first[blank]] == _SPACE]

    def number(self, offset: int) -> int:
        return int(np.searchsorted(self.physical, offset)) + 1

    def fail(self, line: int | np.integer, message: str):
        number = self.number(int(self.first[line]))
        raise InputError(f"{self.path}: line {number}: {message}")

    def keyword_is(self, word: bytes) -> np.ndarray:
        """Lines whose first word is `word`, followed by a space (so arguments follow)."""
        hit = np.ones(len(self.first), bool)
        for k, byte in enumerate(word + b" "):
            hit &= self.text[self.first + k] == byte
        return hit

    def words(self, line: int | np.integer) -> str:
        return self.text[self.first[line]:self.end[line]].tobytes().decode("utf-8", "replace")

    def arguments(self, lines: np.ndarray, skip: int) -> tuple[np.ndarray, np.ndarray]:
        """The argument text of `lines` (`skip` bytes of keyword dropped), one per line, as
        one byte array with a newline after each, and where each line's text starts in it."""
        starts, ends = self.first[lines] + skip, self.end[lines] + 1
        return self.text[_mask(len(self.text), starts, ends)], _offsets(ends - starts)


def _mask(length: int, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """`(length,)` true on the disjoint ranges `[start, end)` (a byte each, not an index)."""
    edges = np.zeros(length + 1, np.int8)
    edges[starts] += 1
    edges[ends] -= 1
    return np.cumsum(edges[:-1], dtype=np.int8).astype(bool)


def _offsets(counts: np.ndarray) -> np.ndarray:
    """Where each of consecutive runs of `counts` items starts."""
    return np.cumsum(counts) - counts


def _tokens(blob: np.ndarray, separators: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(starts, ends)` of the runs of non-separator bytes in `blob`."""
    inside = ~separators
    edges = np.diff(np.r_[0, inside.astype(np.int8), 0])
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def _per_line(positions: np.ndarray | np.integer, line_starts: np.ndarray) -> np.ndarray:
    return np.searchsorted(line_starts, positions, side="right") - 1


def _numbers(lines: _Lines, which: np.ndarray, keyword: str, low: int, high: int
             ) -> np.ndarray:
    """The first `high` numbers of each of the `which` lines `(N, high)` (missing ones 0),
    each line holding `low` numbers or more."""
    blob, starts = lines.arguments(np.flatnonzero(which), len(keyword) + 1)
    begin, _ = _tokens(blob, (blob == _SPACE) | (blob == _NEWLINE))
    counts = np.bincount(_per_line(begin, starts), minlength=len(starts))
    short = np.flatnonzero(counts < low)
    if len(short):
        lines.fail(np.flatnonzero(which)[short[0]],
                   f"{keyword}: needs at least {low} numbers, got {counts[short[0]]}")
    tokens = blob.tobytes().split()
    flat = _parse(tokens, lambda k: lines.fail(
        np.flatnonzero(which)[_per_line(begin[[k]], starts)[0]],
        f"{keyword}: {tokens[k].decode('utf-8', 'replace')!r} is not a number"))
    out = np.zeros((len(starts), high), np.float64)
    offsets = _offsets(counts)
    for k in range(high):
        has = counts > k
        out[has, k] = flat[offsets[has] + k]
    return out


def _parse(tokens: list[bytes], fail) -> np.ndarray:
    """`tokens` as float64 numbers, or `fail(k)` with the first that is not one."""
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        for k, token in enumerate(tokens):
            try:
                float(token)
            except ValueError:
                fail(k)
        raise


def _integers(blob: np.ndarray, begin: np.ndarray, end: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """The tokens `[begin, end)` of `blob` as int64 (an optional sign, then digits), and
    which are not such: one digit position of all tokens at a time (faces have short
    indices; 4x sooner than Python's int per token)."""
    sign = (blob[begin] == ord("-")) | (blob[begin] == ord("+"))
    start = begin + sign
    length = end - start
    value = np.zeros(len(begin), np.int64)
    bad = (length < 1) | (length > 18)
    for k in range(int(length.max(initial=0))):
        has = np.flatnonzero(length > k)
        digit = blob[start[has] + k].astype(np.int64) - ord("0")
        bad[has] |= (digit < 0) | (digit > 9)
        value[has] = value[has] * 10 + digit
    return np.where(blob[begin] == ord("-"), -value, value), bad


class _Statements(NamedTuple):
    """The state lines of the file (all but `v`, `vt`, `vn`, `f`), as changes by line."""

    lines: dict[str, list[int]]  # statement -> the line indices where it changes
    values: dict[str, list]  # statement -> the value from that line on
    libraries: list[Path]
    parts: list[str]


def _statements(lines: _Lines, other: np.ndarray, folder: Path) -> _Statements:
    changes = {key: [] for key in ("o", "g", "s", "usemtl")}
    values = {key: [] for key in changes}
    libraries, parts, smoothing = [], [], {}
    for line in np.flatnonzero(other):
        keyword, _, rest = lines.words(line).partition(" ")
        rest = rest.strip()
        if keyword in ("v", "vt", "vn", "f"):
            lines.fail(line, f"{keyword}: needs values")
        if keyword == "mtllib":
            libraries.extend(mtllib_paths(folder, rest))
        elif keyword in ("o", "g"):
            names = [rest] if keyword == "o" else rest.split()
            parts.extend(n for n in names if n and n not in parts)
            changes[keyword].append(line)
            values[keyword].append(tuple(names))
        elif keyword == "usemtl":
            changes[keyword].append(line)
            values[keyword].append(rest)
        elif keyword == "s":
            if rest in ("off", "0"):
                code = _FLAT
            elif rest.isdigit():
                code = smoothing.setdefault(int(rest), len(smoothing) + 1)
            else:
                lines.fail(line, f"s: must be a smoothing group number or off, got {rest!r}")
            changes[keyword].append(line)
            values[keyword].append(code)
        # Every other statement (l, p, curves, surfaces, display attributes) draws no face.
    return _Statements(changes, values, libraries, parts)


def _governing(statements: _Statements, key: str, face_lines: np.ndarray) -> np.ndarray:
    """Per face line, the index of the last `key` statement above it, -1 where none is: so
    `np.r_[table, default][index]` looks a value up per face."""
    return np.searchsorted(np.asarray(statements.lines[key], np.int64), face_lines) - 1


def read_obj(path: str | os.PathLike, *, part: str | None = None) -> ObjMesh:
    """Read an OBJ file, or the faces of one of its parts (an `o` or `g` name), as an
    `ObjMesh` (see its fields and the module).

    **Raises:** `InputError` naming the file and the line for a malformed statement (a number
    that does not parse, a face of fewer than three corners or of mixed `v/vt/vn` forms, an
    index 0 or out of range), and naming the file's parts for an unknown `part`.
    """
    path = Path(path)
    lines = _Lines(path, path.read_bytes())
    is_v, is_vt, is_vn, is_f = (lines.keyword_is(w) for w in (b"v", b"vt", b"vn", b"f"))
    empty = lines.text[lines.first] == _NEWLINE
    statements = _statements(lines, ~(empty | is_v | is_vt | is_vn | is_f), path.parent)
    v = _numbers(lines, is_v, "v", 3, 3)
    vt = _numbers(lines, is_vt, "vt", 1, 2)  # `vt u [v [w]]`: v defaults to 0
    vn = _numbers(lines, is_vn, "vn", 3, 3)
    face_lines = np.flatnonzero(is_f)
    if not len(face_lines):
        raise InputError(f"{path}: the file holds no triangle faces")
    corners, present, corner_line = _corners(lines, face_lines)

    # OBJ indices count from 1; a negative one counts back from the statements above.
    resolved = []
    for column, (name, kind, table) in enumerate((("v", is_v, v), ("vt", is_vt, vt),
                                                  ("vn", is_vn, vn))):
        index = corners[:, column]
        above = np.cumsum(kind)[face_lines][corner_line]
        out = np.where(index > 0, index - 1, above + index)
        bad = present[:, column] & ((out < 0) | (out >= len(table)))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            lines.fail(face_lines[corner_line[k]], f"f: {name} index {int(index[k])} is out "
                                                   f"of range ({len(table)} {name} lines)")
        resolved.append(np.where(present[:, column], out, -1))
    v_index, vt_index, vn_index = resolved
    has_uv = bool(present[:, 1].all())
    if not has_uv:  # UVs on some faces only are no texture mapping: drop them
        vt_index = np.full_like(vt_index, -1)
    stated = bool(present[:, 2].any() or statements.lines["s"])
    corner_group = np.r_[np.asarray(statements.values["s"], np.int64), _UNGROUPED][
        _governing(statements, "s", face_lines)][corner_line]
    # One vertex per distinct corner: a `vn` names its normal, else its smoothing group does.
    group = np.where(vn_index >= 0, 0, corner_group) if stated else np.zeros_like(corner_group)
    unique, vertex_of_corner = _distinct(v_index, vt_index, vn_index, group)
    vertices = v[unique[:, 0]]
    triangles, triangle_line = _fan(corner_line, len(face_lines))
    faces = vertex_of_corner[triangles]
    normals = smoothing = None
    if stated:
        normals = np.zeros_like(vertices)
        given = unique[:, 2] >= 0
        normals[given] = vn[unique[given, 2]]
        smoothing = np.where(given, _FLAT, unique[:, 3])
    names, face_material = (), None
    if statements.lines["usemtl"]:
        lookup = {name: k for k, name in enumerate(dict.fromkeys(["", *statements.values[
            "usemtl"]]))}
        names = tuple(lookup)
        index = np.array([lookup[n] for n in statements.values["usemtl"]] + [0])
        face_material = index[_governing(statements, "usemtl", face_lines)][triangle_line]
    mesh = ObjMesh(vertices, faces, vt[unique[:, 1]] if has_uv else None, normals, smoothing,
                   names, face_material, tuple(statements.libraries), tuple(statements.parts))
    if part is None:
        return mesh
    named = np.zeros(len(face_lines), bool)
    for key in ("o", "g"):
        flags = [part in names for names in statements.values[key]] + [False]
        named |= np.asarray(flags)[_governing(statements, key, face_lines)]
    if not named.any():
        known = ", ".join(repr(p) for p in mesh.parts) or "none (no o or g lines)"
        raise InputError(f"{path}: no part named {part!r} with faces; its parts: {known}")
    return _select(mesh, named[triangle_line])


def _corners(lines: _Lines, face_lines: np.ndarray):
    """Every corner of every face line: `(indices (C, 3) as written, present (C, 3) which of
    v vt vn it gives, face line (C,))`, checked to be one form per face, three or more."""
    blob, starts = lines.arguments(face_lines, 2)
    blank = (blob == _SPACE) | (blob == _NEWLINE)
    begin, finish = _tokens(blob, blank)
    corner_line = _per_line(begin, starts)
    counts = np.bincount(corner_line, minlength=len(face_lines))
    if (counts < 3).any():
        k = int(np.flatnonzero(counts < 3)[0])
        lines.fail(face_lines[k], f"f: needs at least 3 corners, got {counts[k]}")
    slash = blob == _SLASH
    # Per corner (its text and the blanks after it), its slashes and `//` pairs.
    count = np.add.reduceat(slash, begin, dtype=np.int32)
    doubled = np.add.reduceat(np.r_[slash[:-1] & slash[1:], False], begin, dtype=np.int32)
    # Forms: 0 `v`, 1 `v/vt`, 2 `v//vn`, 3 `v/vt/vn`.
    form = np.where(count == 2, np.where(doubled > 0, 2, 3), count)
    number_begin, number_end = _tokens(blob, slash | blank)
    corner_of_number = np.searchsorted(begin, number_begin, side="right") - 1
    numbers = np.bincount(corner_of_number, minlength=len(begin))
    wrong = (count > 2) | (numbers != np.array([1, 2, 2, 3])[np.minimum(form, 3)])
    wrong |= form != form[_offsets(counts)][corner_line]
    if wrong.any():
        k = int(np.flatnonzero(wrong)[0])
        text = blob[begin[k]:finish[k]].tobytes().decode("utf-8", "replace")
        lines.fail(face_lines[corner_line[k]], f"f: corner {text!r} is not v, v/vt, v//vn or "
                                               "v/vt/vn in the form of the face's first")
    flat, bad = _integers(blob, number_begin, number_end)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        text = blob[number_begin[k]:number_end[k]].tobytes().decode("utf-8", "replace")
        lines.fail(face_lines[corner_line[corner_of_number[k]]],
                   f"f: {text!r} is not a whole number")
    present = np.array([[1, 0, 0], [1, 1, 0], [1, 0, 1], [1, 1, 1]], bool)[form]
    column = np.cumsum(present, axis=1) - 1 + _offsets(numbers)[:, None]
    corners = np.where(present, flat[np.where(present, column, 0)], 0)
    zero = (corners == 0) & present
    if zero.any():
        k = int(np.flatnonzero(zero.any(axis=1))[0])
        lines.fail(face_lines[corner_line[k]],
                   "f: index 0 (OBJ indices count from 1, or back from -1)")
    return corners, present, corner_line


def _distinct(v: np.ndarray, vt: np.ndarray, vn: np.ndarray, group: np.ndarray):
    """The distinct rows of `(v, vt, vn, group)` (sorted by v first) and each row's index into
    them, as `np.unique(axis=0)`, through one int64 key where the counts allow (10x sooner)."""
    # vn and group never both matter: a corner with a `vn` has group 0.
    normal = np.where(vn >= 0, vn + 1, -(group + 3))
    low = int(normal.min())
    spans = [int(vt.max()) + 2, int(normal.max()) - low + 1]
    if (int(v.max()) + 1) * spans[0] * spans[1] >= 2**62:
        rows = np.stack([v, vt, vn, group], axis=1)
        unique, inverse = np.unique(rows, axis=0, return_inverse=True)
        return unique, inverse.reshape(-1)
    key = (v * spans[0] + vt + 1) * spans[1] + (normal - low)
    unique_key, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return np.stack([v, vt, vn, group], axis=1)[first], inverse.reshape(-1)


def _fan(corner_line: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangles `(T, 3)` into the corners, and the face line of each: a quad as `(a, b, c),
    (c, d, a)`, an n-gon as the fan `(a, b, c), (a, c, d), ...`."""
    corners = np.bincount(corner_line, minlength=count)
    first = np.r_[0, np.cumsum(corners)[:-1]]
    per = corners - 2
    line = np.repeat(np.arange(count), per)
    k = np.arange(len(line)) - np.repeat(np.cumsum(per) - per, per) + 1
    a = first[line]
    triangles = np.stack([a, a + k, a + k + 1], axis=1)
    second_of_quad = (corners[line] == 4) & (k == 2)
    triangles[second_of_quad] = np.stack([a + 2, a + 3, a], axis=1)[second_of_quad]
    return triangles, line


def _select(mesh: ObjMesh, keep: np.ndarray) -> ObjMesh:
    """The mesh of the faces `keep`, with the vertices they use (in the same order)."""
    used, faces = np.unique(mesh.faces[keep], return_inverse=True)
    pick = lambda a: None if a is None else a[used]
    return mesh._replace(
        vertices=mesh.vertices[used], faces=faces.reshape(-1, 3), uv=pick(mesh.uv),
        normals=pick(mesh.normals), smoothing=pick(mesh.smoothing),
        face_material=None if mesh.face_material is None else mesh.face_material[keep])
