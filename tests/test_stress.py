"""Property-based stress tests of shading, gradients and Jacobians (hypothesis).

Each property runs a fixed number of hypothesis examples and prints `[stress] NAME: K cases`
(through the `report_line` fixture, into the run's summary); the test also asserts that
all K cases ran. Inputs are adversarial on purpose: shininess 0 to 1e5, normals exactly
perpendicular to the light, `n.h` and `r.v` exactly 0, the mirror direction, a light exactly at
the shaded point, zero-length and denormal normals, view vectors and light directions, degenerate
faces, scene scales from 1e-96 to 1e96 (float64; 1e-11 to 1e11 in float32), float32 and
float64 (agreeing to stated tolerances). Nothing may be NaN or inf: not the colour, not the
forward Jacobian, not the reverse gradient.

Shapes are fixed (`N` samples, one directional, one point and one spot light, two materials), so
each (dtype, lighting model) pair compiles `_evaluate` once and every example reuses it.

Bugs found by these properties are pinned at the end as regression tests with concrete inputs.
"""

import functools
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import data_synth
import difflight as dl
from difflight._phong import specular_lobe
from difflight._safe import safe_pow


pytestmark = pytest.mark.slow  # hypothesis stress: `make test` only


N = 16  # samples per example: also the pixel count of the 4x4 rasterizer property
AXES = np.array(
    [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]]
)
# (dtype, specular model, two-sided): every switch is covered in both dtypes.
COMBOS = [
    ("float64", "blinn", False),
    ("float64", "phong", True),
    ("float32", "blinn", False),
    ("float32", "phong", True),
]
# `DIFFLIGHT_STRESS_FACTOR=20 pytest tests/test_stress.py` runs 20x the examples (a bug hunt).
STRESS_FACTOR = float(os.environ.get("DIFFLIGHT_STRESS_FACTOR", "1"))
SHININESS = [0.0, 5e-324, 1e-300, 1e-8, 0.5, 1.0, 128.0, 1e4, 1e5]


def _settings(n: int, **kwargs):
    return settings(
        max_examples=n, deadline=None, database=None, print_blob=True, **kwargs,
        suppress_health_check=[
            HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example,
        ],
    )


def _report(report_line, name: str, count: int, expected: int) -> None:
    report_line(f"[stress] {name}: {count} cases")
    assert count >= expected, f"{name}: only {count} of {expected} cases ran"


def _denormals(dtype) -> list[float]:
    if dtype == "float64":
        return [5e-324, 1e-310, 2.2250738585072014e-308]
    return [1.4e-45, 1e-40, 1.1754944e-38]


def _all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


def _nonfinite(tree) -> list[str]:
    """Paths of the pytree leaves holding NaN or inf (for the failure message)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [
        jax.tree_util.keystr(path) for path, x in flat if not np.all(np.isfinite(np.asarray(x)))
    ]


@eqx.filter_jit
def _evaluate(geometry, flags, materials, lights, model):
    """Colour, forward Jacobian and reverse gradient w.r.t. every float input.

    `geometry = (position, normal, view)`, `flags = (front_facing, material, back_material)`.
    """

    def shade(geometry, materials, lights):
        samples = dl.Samples(*geometry, *flags)
        return dl.shade_samples(samples, materials, lights, model)

    color = shade(geometry, materials, lights)
    jacobian = jax.jacfwd(shade, argnums=(0, 1, 2))(geometry, materials, lights)
    gradient = jax.grad(lambda *a: jnp.sum(shade(*a)), argnums=(0, 1, 2))(
        geometry, materials, lights
    )
    return color, jacobian, gradient


def _check_finite(color, jacobian, gradient, dtype):
    assert color.dtype == np.dtype(dtype)
    bad = {k: _nonfinite(v) for k, v in
           {"color": color, "jacobian": jacobian, "gradient": gradient}.items()}
    assert not any(bad.values()), bad


# ------------------------------------------------------------------ strategies


def _floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@functools.cache
def _grid():
    """Coordinates on a 1/8 grid: two points either coincide exactly or are >= 1/8 apart."""
    return st.tuples(*[st.integers(-16, 16).map(lambda i: i / 8.0)] * 3)


@functools.cache
def _vector(dtype):
    """Any vector, zero, signed-zero and denormal components included (their squares underflow,
    so such a vector counts as zero). Random components are 0 or >= 1e-6 in magnitude: a vector
    of length 1e-150..1e-103 (float64) or 1e-19..1e-13 (float32) hits a known bug, see
    `test_small_vector_normalize_gradient`."""
    special = st.sampled_from([0.0, -0.0, 1.0, -1.0, *_denormals(dtype)])
    random = _floats(-2.0, 2.0).filter(lambda x: x == 0 or abs(x) >= 1e-6)
    return st.tuples(*[special | random] * 3)


@functools.cache
def _nonzero(dtype):
    """A vector that is not zero once rounded to `dtype` (lights reject a zero direction)."""
    return _vector(dtype).filter(lambda v: bool(np.any(np.asarray(v).astype(dtype) != 0)))


@functools.cache
def _attenuation():
    """`[k0, k1, k2]` >= 0, not all zero; a zero k0 (GL's pure distance falloff) is common."""
    k = st.sampled_from([0.0, 1.0]) | _floats(1e-3, 10.0)
    return st.tuples(k, k, k).filter(lambda a: any(x > 0 for x in a))


@functools.cache
def _color():
    return st.tuples(*[_floats(0.0, 1.0)] * 3)


@functools.cache
def _material():
    return st.builds(
        lambda a, d, s, e, n: dict(ambient=a, diffuse=d, specular=s, emission=e, shininess=n),
        _color(), _color(), _color(), _color(),
        st.sampled_from(SHININESS) | _floats(0.0, 1e5),
    )


@st.composite
def _case(draw, dtype):
    """One adversarial example: samples, two materials, three lights, a global ambient."""
    tiny = _denormals(dtype)
    axis = draw(st.integers(0, 5))
    to_light = AXES[axis]
    perpendicular = [a for i, a in enumerate(AXES) if i // 2 != axis // 2]
    if draw(st.booleans()):
        direction = -to_light * draw(st.sampled_from([1.0, 1e-3, 1e3, tiny[0], tiny[1]]))
    else:
        direction = np.asarray(draw(_nonzero(dtype)))
    point, spot = np.asarray(draw(_grid())), np.asarray(draw(_grid()))
    lights = dict(
        directional=dict(direction=direction, diffuse=draw(_color()), specular=draw(_color())),
        point=dict(position=point, attenuation=draw(_attenuation()), ambient=draw(_color()),
                   diffuse=draw(_color()), specular=draw(_color())),
        spot=dict(
            position=spot,
            direction=draw(_nonzero(dtype)),
            cutoff_deg=draw(st.sampled_from([0.0, 90.0, 180.0]) | _floats(0.0, 90.0)),
            exponent=draw(st.sampled_from([0.0, 1.0, 128.0, 1e5]) | _floats(0.0, 128.0)),
            attenuation=draw(_attenuation()), ambient=draw(_color()), diffuse=draw(_color()),
            specular=draw(_color()),
        ),
    )
    # The rows: hypothesis picks each row's kind; a seeded generator fills in the rest (drawing
    # ~20 values per row through hypothesis made generation, not shading, the cost).
    kinds = draw(st.lists(st.integers(0, 6), min_size=N, max_size=N))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    specials = np.array([0.0, -0.0, 1.0, -1.0, *tiny])

    def vector():
        v = rng.uniform(-2.0, 2.0, 3)
        pick = rng.random(3) < 0.3
        return np.where(pick, specials[rng.integers(len(specials), size=3)], v)

    rows = []
    for kind in kinds:
        position = rng.integers(-16, 17, 3) / 8.0
        normal, view = vector(), vector()
        side = perpendicular[rng.integers(4)]
        length = (1.0, 1e-3, 1e3)[rng.integers(3)]
        if kind == 1:  # n perpendicular to the directional light: n.l == 0 exactly
            normal = side * length
        elif kind == 2:  # view along `side`: Blinn's n.h == 0 with n = l - v; Phong's r.v == 0
            view = side
            normal = (to_light - side) if rng.random() < 0.5 else to_light
        elif kind == 3:  # the mirror direction: n.h == r.v == 1, log cos == 0
            normal, view = to_light * length, to_light
        elif kind == 4:  # facing away from the light
            normal = -to_light
        elif kind == 5:  # exactly at the point light, or at the spot light
            position = point if rng.random() < 0.5 else spot
        elif kind == 6:  # zero-length or denormal normal, or view
            short = np.array([specials[[0, 1, 4, 5, 6][rng.integers(5)]], 0.0, -0.0])
            if rng.random() < 0.5:
                normal = short
            else:
                view = short
        rows.append((position, normal, view))
    flags = (
        rng.random(N) < 0.5,
        rng.integers(0, 2, N).astype(np.int32),
        rng.integers(0, 2, N).astype(np.int32),
    )
    geometry = tuple(np.array([r[k] for r in rows], np.float64) for k in range(3))
    materials = [draw(_material()), draw(_material())]
    return dict(geometry=geometry, flags=flags, materials=materials, lights=lights,
                global_ambient=draw(_color()))


def _build(case, dtype, model_switches, *, scale=1.0):
    """The case as difflight objects in `dtype` (call inside the matching x64 mode).

    `scale` multiplies every position and divides `k1` by it and `k2` by its square, which
    leaves the image unchanged.
    """
    f = lambda x: jnp.asarray(np.asarray(x, np.float64).astype(dtype))
    specular_model, two_sided = model_switches
    position, normal, view = case["geometry"]
    geometry = (f(position * scale), f(normal), f(view))
    flags = tuple(jnp.asarray(x) for x in case["flags"])
    materials = dl.stack_materials(
        [dl.Material(**{k: f(v) for k, v in m.items()}) for m in case["materials"]]
    )

    def attenuation(k):
        return f([k[0], k[1] / scale, k[2] / scale**2])

    d, p, s = (case["lights"][k] for k in ("directional", "point", "spot"))
    lights = (
        dl.DirectionalLight(**{k: f(v) for k, v in d.items()}),
        dl.PointLight(
            **{k: f(v) for k, v in p.items() if k not in ("position", "attenuation")},
            position=f(np.asarray(p["position"]) * scale),
            attenuation=attenuation(p["attenuation"]),
        ),
        dl.SpotLight(
            **{k: f(v) for k, v in s.items() if k not in ("position", "attenuation")},
            position=f(np.asarray(s["position"]) * scale),
            attenuation=attenuation(s["attenuation"]),
        ),
    )
    model = dl.LightingModel(
        global_ambient=f(case["global_ambient"]), specular_model=specular_model,
        two_sided=two_sided,
    )
    return geometry, flags, materials, lights, model


# ------------------------------------------------------------------ properties

ADVERSARIAL_CASES = round(150 * STRESS_FACTOR)


@pytest.mark.parametrize("dtype,specular_model,two_sided", COMBOS)
def test_adversarial_samples_are_finite(report_line, dtype, specular_model, two_sided):
    """Colour, forward Jacobian and reverse gradient w.r.t. every geometry, material and light
    input are finite on adversarial samples (exact perpendiculars, n.h = 0, mirror, light at
    the point, zero/denormal vectors, shininess 0 to 1e5, GL's 0^0 = 1)."""
    count = 0

    @_settings(ADVERSARIAL_CASES)
    @given(case=_case(dtype))
    def prop(case):
        nonlocal count
        count += 1
        with jax.enable_x64(dtype == "float64"):
            built = _build(case, dtype, (specular_model, two_sided))
            _check_finite(*jax.device_get(_evaluate(*built)), dtype)

    prop()
    _report(report_line, f"adversarial finite {dtype}/{specular_model}/two_sided={two_sided}",
            count, ADVERSARIAL_CASES)


SCALE_CASES = round(60 * STRESS_FACTOR)


@pytest.mark.parametrize("dtype,octaves", [("float64", 320), ("float32", 36)])
def test_scene_scale_changes_nothing(report_line, dtype, octaves):
    """Scaling every position by `2^k` (and `k1` by `2^-k`, `k2` by `2^-2k`) leaves the image
    unchanged, with finite Jacobians: |k| <= 320 (1e+-96) in float64 and <= 36 (1e+-11) in
    float32. Beyond, two known bugs: squared distances overflow
    (`test_far_point_light_matches_directional`) and so does the gradient of 1/|v|
    (`test_small_vector_normalize_gradient`). Powers of two scale exactly, so no gate (`n.l > 0`,
    the cone's edge) can flip by rounding; tolerance 1e-12 relative in float64, 1e-5 in float32
    (shininess capped at 128), plus 1e-12 / 1e-6 of the peak."""
    count = 0
    rtol, atol = (1e-12, 1e-12) if dtype == "float64" else (1e-5, 1e-6)
    model = ("blinn", False)

    @_settings(SCALE_CASES)
    @given(case=_case(dtype), k=st.integers(-octaves, octaves))
    def prop(case, k):
        nonlocal count
        count += 1
        for m in case["materials"]:
            m["shininess"] = min(m["shininess"], 128.0)
        case["lights"]["spot"]["exponent"] = min(case["lights"]["spot"]["exponent"], 128.0)
        with jax.enable_x64(dtype == "float64"):
            reference = np.asarray(_evaluate(*_build(case, dtype, model))[0], np.float64)
            color, jacobian, gradient = jax.device_get(
                _evaluate(*_build(case, dtype, model, scale=2.0**k))
            )
        _check_finite(color, jacobian, gradient, dtype)
        np.testing.assert_allclose(np.asarray(color, np.float64), reference, rtol=rtol,
                                   atol=atol * max(1.0, np.abs(reference).max()))

    prop()
    _report(report_line, f"scale invariance {dtype} (2^+-{octaves})", count, SCALE_CASES)


HIGHLIGHT_CASES = round(80 * STRESS_FACTOR)


@pytest.mark.parametrize("specular_model", ["blinn", "phong"])
def test_float32_matches_float64_at_high_shininess(report_line, specular_model):
    """On lit samples near the highlight with shininess up to 1e5, float32 and float64 agree
    once both see the same (float32-rounded) inputs. Stated tolerance, per channel:
    `|c32 - c64| <= 1e-6 + (1e-5 + 4 sqrt(14 s) eps32) |c64|`: rounding the unit vectors moves
    `1 - cos` by about `|n - h| eps32`, which the lobe multiplies by `s`, and inside the lobe
    (`s (1 - cos) <= 7`) `|n - h| <= sqrt(14 / s)`."""
    count = 0
    eps32 = float(np.finfo(np.float32).eps)
    model = (specular_model, specular_model == "phong")  # the compiled COMBOS (all front-facing)

    @_settings(HIGHLIGHT_CASES)
    @given(
        case=_case("float32"),
        log_s=_floats(math.log(128.0), math.log(1e5)),
        tilt=st.lists(_floats(-1.0, 1.0), min_size=2 * N, max_size=2 * N),
    )
    def prop(case, log_s, tilt):
        nonlocal count
        count += 1
        s = math.exp(log_s)
        # Lit geometry only: normals within the lobe of a light from +z, view from +z.
        # (The exact-zero gates are covered above; at a gate the two dtypes may round apart.)
        t = np.asarray(tilt).reshape(N, 2) * math.sqrt(7.0 / s)
        case["geometry"] = (
            np.zeros((N, 3)), np.column_stack([t, np.ones(N)]), np.tile([0.0, 0.0, 1.0], (N, 1))
        )
        case["flags"] = (np.ones(N, bool), *case["flags"][1:])
        case["lights"]["directional"]["direction"] = np.array([0.0, 0.0, -1.0])
        for light in ("point", "spot"):
            for key in ("ambient", "diffuse", "specular"):
                case["lights"][light][key] = (0.0, 0.0, 0.0)
        for m in case["materials"]:
            m["shininess"] = s
        # Round every input to float32 first, so both dtypes shade the same numbers.
        case = jax.tree.map(lambda x: np.asarray(x, np.float32).astype(np.float64)
                            if isinstance(x, float | np.ndarray) and np.asarray(x).dtype.kind == "f"
                            else x, case)
        with jax.enable_x64(True):
            c64 = np.asarray(_evaluate(*_build(case, "float64", model))[0])
        with jax.enable_x64(False):
            c32 = np.asarray(_evaluate(*_build(case, "float32", model))[0])
        tol = 1e-6 + (1e-5 + 4.0 * math.sqrt(14.0 * s) * eps32) * np.abs(c64)
        err = np.abs(c32.astype(np.float64) - c64)
        assert np.all(err <= tol), (s, float((err / np.maximum(tol, 1e-300)).max()))

    prop()
    _report(report_line, f"float32 vs float64 at s <= 1e5 ({specular_model})", count,
            HIGHLIGHT_CASES)


RANDOM_SCENE_CASES = round(25 * STRESS_FACTOR)
SCENE_SIZE = (12, 12)


def _scene_inputs(scene):
    """A random scene's first view as fixed-shape inputs: every pixel (uncovered ones give
    zero normals), three materials, one light of each type (black where the scene has none)."""
    view = scene.views[0]
    g = scene.gbuffers()[0]
    count = g.mask.size
    if view.model.local_viewer:
        view_vectors = g.view.reshape(-1, 3)
    else:
        view_vectors = np.broadcast_to(view.camera.view_axis, (count, 3))
    geometry = (g.position.reshape(-1, 3), g.normal.reshape(-1, 3), np.array(view_vectors))
    flags = (
        g.front_facing.reshape(-1),
        np.maximum(g.material.reshape(-1), 0).astype(np.int32),
        np.maximum(g.back_material.reshape(-1), 0).astype(np.int32),
    )
    materials = [dl.material_to_dict(m) for m in dl.unstack_materials(scene.materials)]
    materials += [dl.material_to_dict(dl.Material())] * (3 - len(materials))
    black = dict(ambient=(0.0, 0.0, 0.0), diffuse=(0.0, 0.0, 0.0), specular=(0.0, 0.0, 0.0))
    lights = dict(
        directional=dict(direction=(0.0, 0.0, -1.0), **black),
        point=dict(position=(0.0, 0.0, 0.0), attenuation=(1.0, 0.0, 0.0), **black),
        spot=dict(position=(0.0, 0.0, 0.0), direction=(0.0, 0.0, -1.0), cutoff_deg=180.0,
                  exponent=0.0, attenuation=(1.0, 0.0, 0.0), **black),
    )
    for light in view.lights:
        kind = {dl.DirectionalLight: "directional", dl.PointLight: "point",
                dl.SpotLight: "spot"}[type(light)]
        lights[kind] = {k: np.asarray(getattr(light, k), np.float64) for k in lights[kind]}
    return dict(geometry=geometry, flags=flags, materials=materials, lights=lights,
                global_ambient=np.asarray(view.model.global_ambient, np.float64)), g.mask.ravel()


def test_random_scenes_float32_matches_float64(report_line):
    """On data_synth's random scenes (12x12, shininess 5 to 2000, all light types) every pixel
    is finite with finite Jacobians in both dtypes, and float32 agrees with float64 to
    `2e-5 |c64| + 1e-6` on covered pixels: about 7x the worst error measured over 60 scenes
    (2.7e-6 relative), and well below the `s eps32 = 1.2e-4` a naive `pow(n.h, s)` would give
    at s = 2000. Derandomized (a fixed set of seeds): a pixel within ~1e-7 of a terminator or a
    cone's edge may legitimately differ between the dtypes, GL's gates being discontinuous."""
    count = 0

    @_settings(RANDOM_SCENE_CASES, derandomize=True)
    @given(seed=st.integers(0, 2**32 - 1))
    def prop(seed):
        nonlocal count
        count += 1
        scene = dl.parse_scene(data_synth.random_scene(seed=seed, size=SCENE_SIZE))
        case, mask = _scene_inputs(scene)
        colors = {}
        for dtype in ("float64", "float32"):
            with jax.enable_x64(dtype == "float64"):
                color, jacobian, gradient = jax.device_get(
                    _evaluate(*_build(case, dtype, ("blinn", False)))
                )
            _check_finite(color, jacobian, gradient, dtype)
            colors[dtype] = np.asarray(color, np.float64)[mask]
        err = np.abs(colors["float32"] - colors["float64"])
        tol = 2e-5 * np.abs(colors["float64"]) + 1e-6
        assert np.all(err <= tol), (seed, float(err.max()))

    prop()
    _report(report_line, "random scenes float32 vs float64", count, RANDOM_SCENE_CASES)


MESH_CASES = round(60 * STRESS_FACTOR)


@st.composite
def _mesh(draw):
    """Six vertices on a coarse grid (so some coincide) and six faces that may repeat an index:
    zero-area faces of every kind (a repeated vertex, collinear, all corners equal)."""
    coordinate = st.integers(-2, 2).map(float)
    vertices = np.array(draw(st.lists(st.tuples(coordinate, coordinate, coordinate),
                                      min_size=6, max_size=6)))
    faces = np.array(draw(st.lists(st.tuples(*[st.integers(0, 5)] * 3),
                                   min_size=6, max_size=6)), np.int32)
    # Cross products are integers times scale^2: exactly zero or >= 1e-80, clear of the range
    # where `safe_normalize`'s gradient overflows (`test_small_vector_normalize_gradient`).
    scale = 10.0 ** draw(st.integers(-40, 40))
    return vertices * scale, faces


@pytest.mark.parametrize("weighting", ["area", "unweighted", "angle"])
def test_degenerate_faces_normals_are_finite(report_line, weighting):
    """Face and vertex normals of meshes with zero-area faces, at scales 1e-40 to 1e40, are
    finite, unit or zero; their forward and reverse Jacobians are finite (except the angle
    weighting's, a known bug: see `test_angle_weighted_jacobian_at_coincident_vertices`)."""
    count = 0
    vn = jax.jit(lambda v, f: dl.vertex_normals(v, f, weighting=weighting))
    fn = jax.jit(dl.face_normals)
    jac = jax.jit(jax.jacfwd(lambda v, f: dl.vertex_normals(v, f, weighting=weighting)))
    rev = jax.jit(jax.jacrev(lambda v, f: dl.vertex_normals(v, f, weighting=weighting)))
    fjac = jax.jit(jax.jacfwd(dl.face_normals))

    @_settings(MESH_CASES)
    @given(mesh=_mesh())
    def prop(mesh):
        nonlocal count
        count += 1
        v, f = jnp.asarray(mesh[0]), jnp.asarray(mesh[1])
        for normals in (np.asarray(vn(v, f)), np.asarray(fn(v, f))):
            assert np.all(np.isfinite(normals))
            length = np.linalg.norm(normals, axis=-1)
            assert np.all((np.abs(length - 1) < 1e-12) | (length == 0)), length
        assert np.all(np.isfinite(np.asarray(fjac(v, f))))
        if weighting != "angle":
            assert np.all(np.isfinite(np.asarray(jac(v, f))))
            assert np.all(np.isfinite(np.asarray(rev(v, f))))

    prop()
    _report(report_line, f"degenerate-face normals ({weighting})", count, MESH_CASES)


RASTER_CASES = round(40 * STRESS_FACTOR)


def test_rasterized_degenerate_meshes_shade_finite(report_line):
    """A 4x4 view of a mesh with zero-area faces (repeated and collinear corners) and random
    triangles in front of the camera: the G-buffer holds no NaN or inf, and shading every
    pixel (covered or not), with its Jacobians, is finite."""
    count = 0
    camera = dl.Camera(eye=(0.0, 0.0, 5.0), look_at=(0.0, 0.0, 0.0), width=4, height=4,
                       fov_y_deg=30.0)

    @_settings(RASTER_CASES)
    @given(case=_case("float64"), mesh=_mesh(), flat=st.booleans())
    def prop(case, mesh, flat):
        import trimesh

        from difflight._raster import RasterObject, rasterize

        nonlocal count
        count += 1
        vertices, faces = mesh
        vertices = vertices / max(np.abs(vertices).max(), 1.0)  # back to the unit box
        # One big triangle facing the camera keeps some pixels covered.
        vertices = np.vstack([vertices, [[-3.0, -3.0, 0.5], [3.0, -3.0, 0.5], [0.0, 3.0, 0.5]]])
        faces = np.vstack([faces, [[6, 7, 8]]])
        obj = RasterObject(trimesh.Trimesh(vertices, faces, process=False), material=0,
                           back_material=1, flat=flat)
        g = rasterize([obj], camera)
        for name in ("position", "normal", "face_normal", "barycentric", "corner_position",
                     "corner_normal", "view"):
            assert np.all(np.isfinite(getattr(g, name))), name
        assert g.mask.any()
        case = dict(case)
        case["geometry"] = (g.position.reshape(-1, 3), g.normal.reshape(-1, 3),
                            g.view.reshape(-1, 3))
        case["flags"] = (g.front_facing.ravel(),
                         np.maximum(g.material.ravel(), 0).astype(np.int32),
                         np.maximum(g.back_material.ravel(), 0).astype(np.int32))
        with jax.enable_x64(True):
            _check_finite(*jax.device_get(_evaluate(*_build(case, "float64", ("blinn", False)))),
                          "float64")

    prop()
    _report(report_line, "rasterized degenerate meshes", count, RASTER_CASES)


# ------------------------------------------------------------------ signed zeros, exactly


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("log_cos", [0.0, -0.0])
@pytest.mark.parametrize("visible", [True, False])
@pytest.mark.parametrize("shininess", [0.0, 1.0, 1e5])
def test_lobe_at_signed_zero(dtype, log_cos, visible, shininess):
    """The staged lobe `cos^s` at `log cos = +-0` (cos exactly 1), visible or not, and
    `safe_pow` at `x = +-0`: GL's values (`1` for a visible lobe, `0^0 = 1`, `0^s = 0`) with
    finite derivatives in s."""
    with jax.enable_x64(dtype == "float64"):
        f = lambda x: jnp.asarray(x, dtype)
        one = jnp.ones((1, 1), dtype)
        terms = dl.staging.LightTerms(jnp.zeros(1, jnp.int32), one, one, one,
                              jnp.full((1, 1), log_cos, dtype), jnp.full((1, 1), visible))
        lobe = lambda s: specular_lobe(terms, s[None])[0, 0]
        value, slope = lobe(f(shininess)), jax.grad(lobe)(f(shininess))
        expected = 1.0 if visible or shininess == 0 else 0.0
        assert float(value) == expected and np.isfinite(slope)
        x = f(log_cos)  # +-0 as a cosine
        pow_value = safe_pow(x, f(shininess))
        grads = jax.grad(safe_pow, argnums=(0, 1))(x, f(shininess))
        assert float(pow_value) == (1.0 if shininess == 0 else 0.0)
        assert all(np.isfinite(g) for g in grads)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_denormal_attenuation_is_finite(dtype):
    """Two lights with the smallest positive attenuation the checks accept (a denormal k0, or a
    light on the point with k0 = 0) give a finite colour: `safe_reciprocal` floors the
    denominator at sqrt(tiny), so the sum of several such lights cannot overflow."""
    with jax.enable_x64(dtype == "float64"):
        f = lambda x: jnp.asarray(x, dtype)
        k0 = _denormals(dtype)[0]
        ones = f([1.0, 1.0, 1.0])
        samples = dl.Samples(f([[0.0, 0.0, 0.0]]), f([[0.0, 0.0, 1.0]]), f([[0.0, 0.0, 1.0]]),
                             jnp.array([True]), jnp.array([0]), jnp.array([0]))
        lights = (
            dl.PointLight(position=f([0.0, 0.0, 1.0]), attenuation=f([k0, 0.0, 0.0]),
                          ambient=ones),
            dl.SpotLight(position=f([0.0, 0.0, 1.0]), direction=f([0.0, 0.0, -1.0]),
                         attenuation=f([k0, 0.0, 0.0]), ambient=ones),
        )
        material = dl.Material(ambient=ones, diffuse=ones, specular=ones, shininess=f(1.0))
        color = dl.shade_samples(samples, material, lights, dl.LightingModel())
        assert np.all(np.isfinite(np.asarray(color)))


# ------------------------------------------------------- regressions of fixed bugs


@pytest.mark.parametrize("dtype,distance", [("float32", 1e20), ("float64", 1e155)])
def test_far_point_light_matches_directional(dtype, distance):
    """A point light very far away with GL's default attenuation [1, 0, 0] shades like the
    directional light from its direction (0.04 + 0.02 ambient + 0.8 diffuse)."""
    with jax.enable_x64(dtype == "float64"):
        f = lambda x: jnp.asarray(x, dtype)
        samples = dl.Samples(f([[0.0, 0.0, 0.0]]), f([[0.0, 0.0, 1.0]]), f([[0.0, 0.0, 1.0]]),
                             jnp.array([True]), jnp.array([0]), jnp.array([0]))
        ambient = f([0.1, 0.1, 0.1])
        far = dl.PointLight(position=f([0.0, 0.0, distance]), ambient=ambient)
        sun = dl.DirectionalLight(direction=f([0.0, 0.0, -1.0]), ambient=ambient)
        colors = [np.asarray(dl.shade_samples(samples, dl.Material(), (light,),
                                              dl.LightingModel())) for light in (far, sun)]
        np.testing.assert_allclose(colors[0], colors[1], rtol=1e-6)


@pytest.mark.parametrize("dtype,length,edge", [("float32", 1e20, 1e10),
                                               ("float64", 1e160, 1e80)])
def test_large_vectors_normalize(dtype, length, edge):
    """`safe_normalize` of a very long (finite) vector, and `face_normals` of a triangle whose
    cross product is that long, give unit vectors."""
    with jax.enable_x64(dtype == "float64"):
        f = lambda x: jnp.asarray(x, dtype)
        assert np.allclose(dl.safe_normalize(f([length, 0.0, 0.0])), [1.0, 0.0, 0.0])
        normal = dl.face_normals(f([[0, 0, 0], [edge, 0, 0], [0, edge, 0]]), jnp.array([[0, 1, 2]]))
        assert np.allclose(normal, [[0.0, 0.0, 1.0]])


@pytest.mark.parametrize("dtype,length", [("float64", 1e-120), ("float32", 1e-14)])
def test_small_vector_normalize_gradient(dtype, length):
    """A short but normal-range vector (a normal, a view vector, a light offset) has a finite
    normalize gradient, and shading with such a normal a finite gradient."""
    with jax.enable_x64(dtype == "float64"):
        f = lambda x: jnp.asarray(x, dtype)
        v = f([0.0, 0.0, length])
        grad = jax.grad(lambda x: jnp.sum(dl.safe_normalize(x) * f([1.0, 0.0, 0.0])))(v)
        assert np.all(np.isfinite(np.asarray(grad)))

        def shade(normal):
            samples = dl.Samples(f([[0.0, 0.0, 0.0]]), normal[None], f([[0.0, 0.0, 1.0]]),
                                 jnp.array([True]), jnp.array([0]), jnp.array([0]))
            light = dl.DirectionalLight(direction=f([0.0, 0.0, -1.0]))
            return jnp.sum(dl.shade_samples(samples, dl.Material(), (light,), dl.LightingModel()))

        assert np.all(np.isfinite(np.asarray(jax.grad(shade)(v))))


def test_angle_weighted_jacobian_at_coincident_vertices():
    """Angle-weighted vertex normals of a mesh with two coincident vertices have a finite
    Jacobian (the area and unweighted rules do)."""
    v = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]])
    f = jnp.array([[0, 1, 2], [0, 3, 4]])  # face 1 has a zero-length edge
    fn = lambda x: dl.vertex_normals(x, f, weighting="angle")
    assert np.all(np.isfinite(np.asarray(jax.jit(jax.jacfwd(fn))(v))))
    assert np.all(np.isfinite(np.asarray(jax.jit(jax.jacrev(fn))(v))))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_view_opposite_light_has_finite_jacobian(dtype):
    """Found by `test_scene_scale_changes_nothing` in CI: a lit sample whose view vector is the
    light direction reversed up to a denormal component. `l + v` then has length ~1e-307 and
    the half vector's Jacobian (~1 / |l + v|) overflowed to inf in the chain rule. Such a sum
    now counts as zero (no highlight), with a Jacobian bounded by 1 / eps."""
    tiny = _denormals(dtype)
    with jax.enable_x64(dtype == "float64"):
        f = lambda x: jnp.asarray(np.asarray(x, np.float64).astype(dtype))

        def shade(view, direction, shininess):
            normal = f([[-0.19481540668471498, -1.0, 0.9946681190752602]])
            samples = dl.Samples(f([[0.75, -1.375, -0.125]]), normal, view,
                                 jnp.array([True]), jnp.array([0]), jnp.array([0]))
            light = dl.DirectionalLight(direction=direction, diffuse=f([0, 0, 0]),
                                        specular=f([0, 0, 0]))
            material = dl.Material(specular=f([0.0, 0.0, 0.0]), shininess=shininess)
            return dl.shade_samples(samples, material, (light,), dl.LightingModel())

        args = (f([[0.090517285442639039, tiny[1], tiny[2]]]), f([1.0, 0.0, 0.0]), f(0.0))
        for derivative in (jax.jacfwd, jax.jacrev):
            jacobian = jax.jit(derivative(shade, argnums=(0, 1, 2)))(*args)
            assert _all_finite(jacobian), _nonfinite(jacobian)
