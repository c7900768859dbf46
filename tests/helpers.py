"""Shared test fixtures: small synthetic datasets and their ground truth."""

import functools
import tempfile
from pathlib import Path

import jax
import numpy as np

import data_synth
import difflight as dl
from data_synth import load_truth, neutral_scene


SMALL = (48, 48)
_ROOT = Path(tempfile.mkdtemp(prefix="difflight-tests-"))


@functools.cache
def dataset(name: str, size: tuple[int, int] = SMALL, **capture) -> Path:
    """A preset's folder, written once per pytest process (the cache lives as long as it)."""
    tag = "-".join(f"{k}{v}" for k, v in sorted(capture.items()))
    return data_synth.write_preset(
        name, _ROOT / f"{name}-{size[0]}x{size[1]}-{tag}", size=size,
        capture=data_synth.Capture(**capture),
    )


def problem(name: str, size: tuple[int, int] = SMALL, **capture):
    """`(neutral_scene, exact_float64_targets, file_targets, truth)` for a preset."""
    folder = dataset(name, size, **capture)
    truth_scene = dl.load_scene(folder / "scene.json")
    with jax.enable_x64(True):
        exact = [np.asarray(t) for t in truth_scene.render()]
    files = [dl.read_image(v.target) for v in truth_scene.views]
    truth = load_truth([v.target for v in truth_scene.views])
    return neutral_scene(folder / "scene.json"), exact, files, truth


def interior(mask: np.ndarray) -> np.ndarray:
    """`mask` eroded by one pixel (4-neighbourhood): pixels away from its edges."""
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    inner[0] = inner[-1] = inner[:, 0] = inner[:, -1] = False
    return inner


# Blender 5.0's OBJ export of its default cube, flat-shaded (`s 0`, one `vn` per face used at
# every corner, quads, `usemtl`, a `mtllib` name holding a space), and its MTL.
BLENDER_CUBE_OBJ = """# Blender 5.0.1
# www.blender.org
mtllib cube materials.mtl
o Cube
v 1.000000 1.000000 -1.000000
v 1.000000 -1.000000 -1.000000
v 1.000000 1.000000 1.000000
v 1.000000 -1.000000 1.000000
v -1.000000 1.000000 -1.000000
v -1.000000 -1.000000 -1.000000
v -1.000000 1.000000 1.000000
v -1.000000 -1.000000 1.000000
vn -0.0000 1.0000 -0.0000
vn -0.0000 -0.0000 1.0000
vn -1.0000 -0.0000 -0.0000
vn -0.0000 -1.0000 -0.0000
vn 1.0000 -0.0000 -0.0000
vn -0.0000 -0.0000 -1.0000
vt 0.625000 0.500000
vt 0.875000 0.500000
vt 0.875000 0.750000
vt 0.625000 0.750000
vt 0.375000 0.750000
vt 0.625000 1.000000
vt 0.375000 1.000000
vt 0.375000 0.000000
vt 0.625000 0.000000
vt 0.625000 0.250000
vt 0.375000 0.250000
vt 0.125000 0.500000
vt 0.375000 0.500000
vt 0.125000 0.750000
s 0
usemtl Material
f 1/1/1 5/2/1 7/3/1 3/4/1
f 4/5/2 3/4/2 7/6/2 8/7/2
f 8/8/3 7/9/3 5/10/3 6/11/3
f 6/12/4 2/13/4 4/5/4 8/14/4
f 2/13/5 1/1/5 3/4/5 4/5/5
f 6/11/6 5/10/6 1/1/6 2/13/6
"""
BLENDER_CUBE_MTL = """# Blender 5.0.1 MTL File: 'None'
# www.blender.org

newmtl Material
Ns 160.000000
Ka 1.000000 1.000000 1.000000
Kd 0.500000 0.300000 0.200000
Ks 0.500000 0.500000 0.500000
Ke 0.000000 0.000000 0.000000
Ni 1.500000
d 1.000000
illum 2
"""


def obj_corners(text: str) -> tuple[np.ndarray, np.ndarray]:
    """An OBJ text's faces fan-triangulated `(a, b, c), (c, d, a)` for quads, as `(positions,
    normals)` `(3T, 3)` of their corners from the `v` and `vn` the corners name (positive
    indices only): read here, apart from difflight's reader."""
    v = [list(map(float, line.split()[1:4])) for line in text.splitlines()
         if line.startswith("v ")]
    vn = [list(map(float, line.split()[1:4])) for line in text.splitlines()
          if line.startswith("vn ")]
    positions, normals = [], []
    for line in text.splitlines():
        if not line.startswith("f "):
            continue
        corners = [c.split("/") for c in line.split()[1:]]
        order = [(0, 1, 2), (2, 3, 0)] if len(corners) == 4 else [(0, 1, 2)]
        for triangle in order:
            for k in triangle:
                positions.append(v[int(corners[k][0]) - 1])
                normals.append(vn[int(corners[k][2]) - 1])
    return np.array(positions), np.array(normals)


def ridge(segments: int = 6) -> tuple[str, np.ndarray, np.ndarray]:
    """A roof of two curved sides meeting at a crease along y, one smoothing group each
    (`s 1`, `s 2`), no `vn`: each side a polygonal arc of a circle, extruded along y in
    quads, the crease vertices shared by both sides in the file.

    **Returns:** `(obj_text, positions, normals)`: the file, and per triangle corner (quads
    as `(a, b, c), (c, d, a)`) its position and the normal its smoothing group gives it,
    computed here from the circles: at an arc's inner vertices the radius (the
    angle-weighted mean of two equal rectangles' normals), at its ends the normal of the one
    quad there (the radius at that quad's middle angle)."""
    centre, radius = np.array([0.6, -1.0]), np.hypot(0.6, 1.0)
    top = np.arctan2(1.0, -0.6)  # the crease at the origin
    angles = top + np.linspace(0.0, np.radians(40.0), segments + 1)
    lines, positions, normals = [], [], []
    points = {}
    for side, sign in ((1, 1.0), (2, -1.0)):
        for k, a in enumerate(angles):
            x, z = centre + radius * np.array([np.cos(a), np.sin(a)])
            for y in (-1.0, 1.0):
                key = (round(sign * x, 12), y, round(z, 12))
                if key not in points:
                    points[key] = len(points) + 1
                    lines.append(f"v {sign * x:.17g} {y:.17g} {z:.17g}")
    faces = []
    for side, sign in ((1, 1.0), (2, -1.0)):
        faces.append(f"s {side}")

        def index(k, y, sign=sign):
            x, z = centre + radius * np.array([np.cos(angles[k]), np.sin(angles[k])])
            return points[(round(sign * x, 12), y, round(z, 12))]

        def normal(a, sign=sign):
            return np.array([sign * np.cos(a), 0.0, np.sin(a)])

        for k in range(segments):
            quad = [(k + 1, -1.0), (k, -1.0), (k, 1.0), (k + 1, 1.0)]
            if sign < 0:  # mirrored: the other winding faces outward
                quad = quad[::-1]
            faces.append("f " + " ".join(str(index(q, y)) for q, y in quad))
            for c in (0, 1, 2, 2, 3, 0):
                q, y = quad[c]
                x, z = centre + radius * np.array([np.cos(angles[q]), np.sin(angles[q])])
                positions.append([sign * x, y, z])
                inner = 0 < q < segments
                middle = angles[k] + 0.5 * (angles[k + 1] - angles[k])
                normals.append(normal(angles[q] if inner else middle))
    return "\n".join(lines + faces) + "\n", np.array(positions), np.array(normals)
