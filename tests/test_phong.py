"""The GL fixed-function lighting equation (`difflight._phong`): terms, reference, gradients.

Sections:

1. every term against hand-worked numbers at known angles;
2. the whole equation against an independent float64 NumPy implementation (explicit loops);
3. `check_grads` for every material and light parameter;
4. finite values and derivatives at the degenerate configurations;
5. float32 accuracy of a sharp highlight; forward/reverse Jacobian agreement.
"""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import difflight as dl


Z = (0.0, 0.0, 1.0)
SQRT_HALF = 0.7071067811865476  # cos 45 deg


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _deg(theta_deg):
    """Unit vector in the xz-plane at `theta_deg` from +z (toward +x)."""
    t = math.radians(theta_deg)
    return (math.sin(t), 0.0, math.cos(t))


def _samples(normal, view=None, position=None, front=None, material=None, back=None, dtype=None):
    normal = jnp.asarray(normal, dtype)
    if normal.ndim == 1:
        normal = normal[None]
    n = normal.shape[0]
    view = jnp.broadcast_to(jnp.asarray(Z if view is None else view, normal.dtype), (n, 3))
    position = jnp.broadcast_to(
        jnp.asarray((0.0, 0.0, 0.0) if position is None else position, normal.dtype), (n, 3)
    )
    front = jnp.broadcast_to(jnp.asarray(True if front is None else front), (n,))
    material = jnp.broadcast_to(jnp.asarray(0 if material is None else material), (n,))
    back = jnp.broadcast_to(jnp.asarray(0 if back is None else back), (n,))
    return dl.Samples(position, normal, view, front, material, back)


def _components(samples, material, lights, **model):
    model.setdefault("global_ambient", (0.0, 0.0, 0.0))
    primary, secondary = dl.shade_components(samples, material, lights, dl.LightingModel(**model))
    return np.asarray(primary), np.asarray(secondary)


def _close(actual, expected, rtol=1e-14, atol=1e-15):
    np.testing.assert_allclose(
        np.asarray(actual), np.broadcast_to(expected, np.shape(actual)), rtol=rtol, atol=atol
    )


# --------------------------------------------------------------------------------------------
# 1. Hand-worked terms
# --------------------------------------------------------------------------------------------

DIFFUSE_ONLY = dict(ambient=(0.0, 0.0, 0.0), diffuse=(0.8, 0.4, 0.2))


def test_emission_and_global_ambient_without_lights():
    """No lights: c = e_m + a_m * a_global, per channel."""
    material = dl.Material(
        ambient=(0.5, 0.25, 1.0), diffuse=(1.0, 1.0, 1.0), emission=(0.1, 0.2, 0.3)
    )
    primary, secondary = _components(
        _samples(Z), material, (), global_ambient=(0.2, 0.4, 0.6)
    )
    _close(primary, [[0.2, 0.3, 0.9]])
    _close(secondary, 0.0, atol=0.0)


@pytest.mark.parametrize("light_side", ["front", "behind"])
def test_per_light_ambient_is_independent_of_orientation(light_side):
    """a_m * a_i is added whether the light is in front of or behind the surface."""
    direction = (0.0, 0.0, -1.0) if light_side == "front" else (0.0, 0.0, 1.0)
    light = dl.DirectionalLight(
        direction=direction, ambient=(0.3, 0.6, 0.9), diffuse=(0.0, 0.0, 0.0),
        specular=(0.0, 0.0, 0.0),
    )
    primary, _ = _components(_samples(Z), dl.Material(ambient=(0.5, 0.5, 1.0)), (light,))
    _close(primary, [[0.15, 0.3, 0.9]])


@pytest.mark.parametrize(
    "theta_deg, cosine",
    [
        (0.0, 1.0),
        (45.0, SQRT_HALF),
        (60.0, 0.5),
        (89.0, 0.01745240643728351),  # grazing
        (90.0, 0.0),  # exactly tangent (exact vector below)
        (120.0, 0.0),  # behind the surface
        (180.0, 0.0),
    ],
)
def test_diffuse_term_at_known_angles(theta_deg, cosine):
    """(n . l)+ * d_m * d_i: cos at 0/45/60/89 deg, zero at 90 deg and behind."""
    to_light = (1.0, 0.0, 0.0) if theta_deg == 90.0 else _deg(theta_deg)
    light = dl.DirectionalLight(direction=-np.asarray(to_light), diffuse=(1.0, 0.5, 0.25))
    primary, secondary = _components(_samples(Z), dl.Material(**DIFFUSE_ONLY), (light,))
    _close(primary, [[0.8 * cosine, 0.2 * cosine, 0.05 * cosine]], rtol=1e-13)
    _close(secondary, 0.0, atol=0.0)  # specular material is GL's default 0


@pytest.mark.parametrize(
    "model, view, shininess, lobe",
    [
        # Blinn, v = +z, l at 45 deg: h at 22.5 deg, n.h = cos(22.5 deg) = 0.92387953...
        ("blinn", Z, 1.0, 0.9238795325112867),
        ("blinn", Z, 10.0, 0.4530576408488159),
        # Blinn, v the mirror direction of l: h = n, the lobe is 1 at any shininess.
        ("blinn", _deg(-45.0), 37.0, 1.0),
        # Phong: r = 2(n.l)n - l at -45 deg, r.v = cos 45 deg; (1/sqrt 2)^2 = 1/2.
        ("phong", Z, 2.0, 0.5),
        ("phong", Z, 6.0, 0.125),
        ("phong", _deg(-45.0), 37.0, 1.0),
        # Phong with v at -15 deg: angle(r, v) = 30 deg.
        ("phong", _deg(-15.0), 3.0, 0.6495190528383291),  # cos(30)^3
    ],
)
def test_specular_lobe_at_45_degrees(model, view, shininess, lobe):
    """f_i (n.h)+^s s_m s_i (Blinn) and (r.v)+^s s_m s_i (Phong) with the light at 45 deg."""
    light = dl.DirectionalLight(direction=(-1.0, 0.0, -1.0), specular=(1.0, 0.5, 2.0))
    material = dl.Material(specular=(0.5, 0.5, 0.25), shininess=shininess)
    _, secondary = _components(_samples(Z, view=view), material, (light,), specular_model=model)
    _close(secondary, [[0.5 * lobe, 0.25 * lobe, 0.5 * lobe]], rtol=1e-13)


@pytest.mark.parametrize("model", ["blinn", "phong"])
@pytest.mark.parametrize("theta_deg", [90.0, 100.0, 135.0])
def test_specular_gate_no_highlight_when_light_is_behind(model, theta_deg):
    """f_i = [n.l > 0]: no specular at n.l <= 0 even where the ungated lobe cosine is > 0."""
    to_light = np.array((1.0, 0.0, 0.0) if theta_deg == 90.0 else _deg(theta_deg))
    view = _unit((-0.95, 0.0, 0.3)) if model == "phong" else np.array(Z)
    n = np.array(Z)
    # The ungated cosine really is positive here (the gate, not the lobe, removes it).
    if model == "blinn":
        cosine = n @ _unit(to_light + view)
    else:
        cosine = (2.0 * (n @ to_light) * n - to_light) @ view
    assert cosine > 0.1
    light = dl.DirectionalLight(direction=-to_light)
    for shininess in (0.0, 1.0, 20.0):
        material = dl.Material(specular=(1.0, 1.0, 1.0), shininess=shininess)
        _, secondary = _components(
            _samples(Z, view=view), material, (light,), specular_model=model
        )
        _close(secondary, 0.0, atol=0.0)


@pytest.mark.parametrize("model", ["blinn", "phong"])
def test_shininess_zero_lobe_is_the_step(model):
    """s = 0: the lobe is [n.l > 0] (GL's 0^0 = 1), also where the lobe cosine is <= 0."""
    to_light = np.array([_deg(0.0), _deg(45.0), _deg(85.0), _deg(85.0), (1.0, 0.0, 0.0),
                         _deg(95.0), _deg(180.0)])
    # Sample 3 looks from below the surface: n.h < 0 (Blinn) and r.v < 0 (Phong) with n.l > 0.
    view = np.array([Z, Z, Z, (0.0, 0.0, -1.0), Z, Z, Z])
    expected_step = np.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    h = to_light[3] + view[3]
    assert h[2] < 0 and (2 * to_light[3, 2] * np.array(Z) - to_light[3]) @ view[3] < 0
    material = dl.Material(specular=(0.5, 0.25, 1.0), shininess=0.0)
    colors = []
    for k in range(len(to_light)):
        light = dl.DirectionalLight(direction=-to_light[k], specular=(1.0, 1.0, 1.0))
        _, secondary = _components(
            _samples(Z, view=view[k]), material, (light,), specular_model=model
        )
        colors.append(secondary[0])
    _close(np.array(colors), expected_step[:, None] * np.array([0.5, 0.25, 1.0]), atol=0.0)


# Point light on the +z axis over a sample at the origin, n = v = +z: n.l = 1 and the lobe is 1.
AMB_DIF_SPEC = dict(ambient=(0.5, 0.5, 0.5), diffuse=(0.8, 0.8, 0.8), specular=(0.6, 0.6, 0.6))
UNATTENUATED = 0.5 * 0.3 + 0.8 + 0.6  # a_m a_i + d_m d_i (n.l) + s_m s_i lobe = 1.55


@pytest.mark.parametrize(
    "attenuation, expected",
    [
        ((1.0, 0.0, 0.0), 1.0),
        ((0.0, 1.0, 0.0), 0.5),  # 1 / d, d = 2
        ((0.0, 0.0, 1.0), 0.25),  # 1 / d^2
        ((1.0, 0.5, 0.25), 1.0 / 3.0),  # 1 / (1 + 1 + 1)
        ((2.0, 1.0, 0.5), 1.0 / 6.0),  # 1 / (2 + 2 + 2)
    ],
)
@pytest.mark.parametrize("kind", ["point", "spot"])
def test_attenuation_scales_all_three_terms(attenuation, expected, kind):
    """att = 1 / (k0 + k1 d + k2 d^2) multiplies the ambient, diffuse and specular terms."""
    colors = dict(ambient=(0.3, 0.3, 0.3), diffuse=(1.0, 1.0, 1.0), specular=(1.0, 1.0, 1.0))
    if kind == "point":
        light = dl.PointLight(position=(0.0, 0.0, 2.0), attenuation=attenuation, **colors)
    else:  # a spot with no cone attenuates the same way
        light = dl.SpotLight(
            position=(0.0, 0.0, 2.0), direction=(0.0, 0.0, -1.0), attenuation=attenuation,
            **colors,
        )
    material = dl.Material(shininess=7.0, **AMB_DIF_SPEC)
    primary, secondary = _components(_samples(Z), material, (light,))
    _close(primary + secondary, UNATTENUATED * expected, rtol=1e-14)


def test_attenuation_off_axis_point_light():
    """Light at (3, 0, 4): d = 5, l = (0.6, 0, 0.8); k2 = 1 gives att = 1/25, diffuse 0.8/25."""
    light = dl.PointLight(position=(3.0, 0.0, 4.0), attenuation=(0.0, 0.0, 1.0))
    primary, _ = _components(_samples(Z), dl.Material(**DIFFUSE_ONLY), (light,))
    _close(primary, [[0.8 * 0.8 / 25, 0.4 * 0.8 / 25, 0.2 * 0.8 / 25]])


# Spot at (0, 0, 2) pointing down; a sample at (x, 0, 0) sees it at atan(x / 2) off axis, with
# -VP.s = n.l = 2 / sqrt(4 + x^2), so spot^2 = 4 / (4 + x^2).
SPOT_COLORS = dict(ambient=(0.3, 0.3, 0.3), diffuse=(1.0, 1.0, 1.0), specular=(0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    "x, cutoff, exponent, spot",
    [
        (0.0, 30.0, 2.0, 1.0),  # on the axis
        (0.5, 30.0, 2.0, 4.0 / 4.25),  # inside: 14.04 deg < 30 deg
        (0.5, 30.0, 0.0, 1.0),  # exponent 0: the cone is a hard on/off mask
        (0.5, 30.0, 1.0, 0.9701425001453319),  # 2 / sqrt(4.25)
        (0.5, 30.0, 10.0, (4.0 / 4.25) ** 5),
        (1.1, 30.0, 2.0, 4.0 / 5.21),  # 28.8 deg, just inside
        (1.2, 30.0, 2.0, 0.0),  # 30.96 deg, just outside: nothing at all, not even ambient
        (1.5, 30.0, 2.0, 0.0),
        (1.5, 90.0, 2.0, 0.64),  # the 90 deg cone holds the whole lower half-space
        (1.5, 180.0, 5.0, 1.0),  # cutoff 180: no cone, the exponent is ignored
        (50.0, 180.0, 5.0, 1.0),
    ],
)
def test_spot_cone_and_exponent(x, cutoff, exponent, spot):
    """spot = (-VP . s)^exponent inside the cone, 0 outside (ambient too), 1 at cutoff 180."""
    light = dl.SpotLight(
        position=(0.0, 0.0, 2.0), direction=(0.0, 0.0, -7.0), cutoff_deg=cutoff,
        exponent=exponent, **SPOT_COLORS,
    )
    material = dl.Material(ambient=(0.5, 0.5, 0.5), diffuse=(0.8, 0.8, 0.8))
    primary, _ = _components(_samples(Z, position=(x, 0.0, 0.0)), material, (light,))
    n_dot_l = 2.0 / math.sqrt(4.0 + x * x)
    _close(primary, spot * (0.5 * 0.3 + 0.8 * n_dot_l), rtol=1e-13)


def test_directional_light_direction_need_not_be_unit():
    """`direction` is normalised: (0, 0, -5) is the same light as (0, 0, -1)."""
    material = dl.Material(specular=(1.0, 1.0, 1.0), shininess=3.0)
    a = _components(_samples(_deg(30.0)), material, (dl.DirectionalLight(direction=(0, 0, -5.0)),))
    b = _components(_samples(_deg(30.0)), material, (dl.DirectionalLight(direction=(0, 0, -1.0)),))
    _close(a[0], b[0])
    _close(a[1], b[1])


TWO_MATERIALS = dl.stack_materials(
    [
        dl.Material(ambient=(0.5, 0.0, 0.0), diffuse=(0.8, 0.0, 0.0)),  # front: red
        dl.Material(ambient=(0.0, 0.0, 0.25), diffuse=(0.0, 0.0, 0.6)),  # back: blue
    ]
)


@pytest.mark.parametrize("two_sided", [True, False])
def test_two_sided_back_face_uses_back_material_and_negated_normal(two_sided):
    """Back-facing point (n = +z, eye and light below): two-sided lights it with the back
    material and n = -z; one-sided keeps the front material and n = +z (so it is unlit)."""
    samples = _samples(Z, view=(0.0, 0.0, -1.0), front=False, material=0, back=1)
    light = dl.DirectionalLight(direction=(0.0, 0.0, 1.0))  # toward +z: l = -z
    primary, _ = _components(
        samples, TWO_MATERIALS, (light,), two_sided=two_sided, global_ambient=(1.0, 1.0, 1.0)
    )
    if two_sided:
        _close(primary, [[0.0, 0.0, 0.25 + 0.6]])
    else:
        _close(primary, [[0.5, 0.0, 0.0]])


@pytest.mark.parametrize("two_sided", [True, False])
def test_front_face_uses_front_material_and_normal_as_given(two_sided):
    """A front-facing point is shaded the same with and without two-sided lighting."""
    samples = _samples(_deg(60.0), front=True, material=0, back=1)
    light = dl.DirectionalLight(direction=(0.0, 0.0, -1.0))
    primary, _ = _components(samples, TWO_MATERIALS, (light,), two_sided=two_sided)
    _close(primary, [[0.8 * 0.5, 0.0, 0.0]], rtol=1e-13)


def test_two_sided_negated_normal_changes_specular():
    """Two-sided: the back side's highlight is computed with -n (mirror of one-sided)."""
    material = dl.Material(specular=(1.0, 1.0, 1.0), shininess=5.0)
    light = dl.DirectionalLight(direction=-np.asarray(_deg(170.0)))  # l below the surface
    view = _deg(-170.0)  # eye below, at the mirror direction of l about -z
    back = _samples(Z, view=view, front=False)
    _, two = _components(back, material, (light,), two_sided=True)
    _, one = _components(back, material, (light,), two_sided=False)
    _close(two, 1.0, rtol=1e-13)  # h = -n exactly: lobe 1
    _close(one, 0.0, atol=0.0)  # n.l < 0 with the given normal


def test_material_index_selects_per_sample():
    """Each sample is shaded with `materials[material[k]]` from the stack."""
    samples = _samples(np.array([Z, Z, Z]), material=np.array([1, 0, 1]))
    primary, _ = _components(
        samples, TWO_MATERIALS, (dl.DirectionalLight(direction=(0.0, 0.0, -1.0)),)
    )
    _close(primary, [[0.0, 0.0, 0.6], [0.8, 0.0, 0.0], [0.0, 0.0, 0.6]])


def test_normal_length_is_ignored():
    """Normals of any length are normalised first."""
    material = dl.Material(specular=(1.0, 1.0, 1.0), shininess=12.0)
    light = (dl.DirectionalLight(direction=(-1.0, 0.0, -2.0)),)
    short = _components(_samples(np.array(_deg(20.0)) * 1e-3), material, light)
    long = _components(_samples(np.array(_deg(20.0)) * 1e3), material, light)
    _close(short[0], long[0])
    _close(short[1], long[1])


def test_stage_combine_equals_shade_samples():
    """`combine(stage(...))` is `shade_components`, and primary + secondary is shade_samples."""
    scene = random_scene(11)
    samples, materials, lights, model = scene.library(local_viewer=True, specular_model="blinn")
    terms = dl.staging.stage(samples, lights, model)
    colors = dl.staging.light_colors(lights, terms.factor.dtype)
    primary, secondary = dl.staging.combine(terms, materials, colors, model.global_ambient)
    p2, s2 = dl.shade_components(samples, materials, lights, model)
    total = dl.shade_samples(samples, materials, lights, model)
    _close(primary, p2, atol=0.0, rtol=0.0)
    _close(secondary, s2, atol=0.0, rtol=0.0)
    _close(primary + secondary, total, atol=0.0, rtol=0.0)


# --------------------------------------------------------------------------------------------
# 2. Independent float64 reference: plain NumPy/Python loops, no library helpers
# --------------------------------------------------------------------------------------------


def reference_shade(scene, *, local_viewer, two_sided, specular_model):
    """The GL 2.1 section 2.14.1 equation, one sample and one light at a time, in float64."""
    out = np.zeros((scene.n, 3))
    for k in range(scene.n):
        p = scene.position[k]
        n = scene.normal[k] / math.sqrt(float(scene.normal[k] @ scene.normal[k]))
        if local_viewer:
            v = scene.eye - p
            v = v / math.sqrt(float(v @ v))
        else:
            v = np.array([0.0, 0.0, 1.0])
        m = scene.materials[scene.material[k]]
        if two_sided and not scene.front[k]:
            n = -n
            m = scene.materials[scene.back[k]]
        color = m["emission"] + m["ambient"] * scene.global_ambient
        for light in scene.lights:
            if light["kind"] == "directional":
                d = np.asarray(light["direction"])
                to_light = -d / math.sqrt(float(d @ d))
                att, spot = 1.0, 1.0
            else:
                offset = light["position"] - p
                dist = math.sqrt(float(offset @ offset))
                to_light = offset / dist
                k0, k1, k2 = light["attenuation"]
                att = 1.0 / (k0 + k1 * dist + k2 * dist * dist)
                spot = 1.0
                if light["kind"] == "spot" and light["cutoff"] != 180.0:
                    s = light["direction"]
                    s_hat = s / math.sqrt(float(s @ s))
                    c = float(-to_light @ s_hat)
                    if c >= math.cos(math.radians(light["cutoff"])):
                        spot = max(c, 0.0) ** light["exponent"]
                    else:
                        spot = 0.0
            n_dot_l = float(n @ to_light)
            if specular_model == "blinn":
                h = to_light + v
                h = h / math.sqrt(float(h @ h))
                lobe_cos = float(n @ h)
            else:
                r = 2.0 * n_dot_l * n - to_light
                lobe_cos = float(r @ v)
            gate = 1.0 if n_dot_l > 0 else 0.0
            lobe = max(lobe_cos, 0.0) ** m["shininess"]  # Python: 0.0 ** 0.0 == 1.0
            color = color + att * spot * (
                m["ambient"] * light["ambient"]
                + max(n_dot_l, 0.0) * m["diffuse"] * light["diffuse"]
                + gate * lobe * m["specular"] * light["specular"]
            )
        out[k] = color
    return out


class Scene:
    """A random scene as plain NumPy data, convertible to library objects."""

    def __init__(self, rng, n):
        self.n = n
        self.position = rng.uniform(-1.0, 1.0, (n, 3)) * np.array([1.0, 1.0, 0.3])
        normal = rng.normal(size=(n, 3)) + np.array([0.0, 0.0, 1.2])
        self.normal = normal * rng.uniform(0.3, 3.0, (n, 1))  # not unit on purpose
        self.eye = np.array([0.4, -0.3, 4.0])
        self.front = rng.random(n) < 0.6
        self.material = rng.integers(0, 3, n)
        self.back = rng.integers(0, 3, n)
        self.global_ambient = rng.uniform(0.0, 0.3, 3)
        self.materials = [
            dict(
                ambient=rng.uniform(0, 1, 3), diffuse=rng.uniform(0, 1, 3),
                specular=rng.uniform(0, 1, 3), emission=rng.uniform(0, 0.2, 3),
                shininess=float(s),
            )
            for s in (rng.uniform(1.0, 60.0), rng.choice([0.0, 0.5, 1.0]),
                      rng.uniform(100.0, 1000.0))
        ]

        def colors():
            return dict(ambient=rng.uniform(0, 0.3, 3), diffuse=rng.uniform(0, 1.5, 3),
                        specular=rng.uniform(0, 1.5, 3))

        def aim(position):
            return rng.uniform(-0.5, 0.5, 3) * np.array([1, 1, 0]) - position

        spot_pos = [np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(2, 3)])
                    for _ in range(3)]
        self.lights = [
            dict(kind="directional",
                 direction=rng.normal(size=3) * 0.5 + np.array([0, 0, -1.0]), **colors()),
            dict(kind="point", position=np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 2.5]),
                 attenuation=np.array([1.0, rng.uniform(0, 0.5), rng.uniform(0, 0.3)]),
                 **colors()),
            dict(kind="point", position=np.array([rng.uniform(-2, 2), 1.0, 1.5]),
                 attenuation=np.array([0.0, 1.0, 0.0]), **colors()),
            dict(kind="spot", position=spot_pos[0], direction=aim(spot_pos[0]),
                 cutoff=float(rng.choice([15.0, 25.0])), exponent=rng.uniform(0, 8),
                 attenuation=np.array([1.0, rng.uniform(0, 0.3), rng.uniform(0, 0.1)]),
                 **colors()),
            dict(kind="spot", position=spot_pos[1], direction=aim(spot_pos[1]), cutoff=90.0,
                 exponent=rng.uniform(0, 3), attenuation=np.array([1.0, 0.0, 0.0]), **colors()),
            dict(kind="spot", position=spot_pos[2], direction=aim(spot_pos[2]), cutoff=180.0,
                 exponent=3.0, attenuation=np.array([0.5, 0.2, 0.0]), **colors()),
        ]

    def library(self, *, local_viewer, specular_model, two_sided=False, dtype=jnp.float64):
        if local_viewer:
            view = self.eye[None, :] - self.position
        else:  # GL's infinite viewer: the fixed axis toward the eye
            view = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (self.n, 3))
        arr = lambda x: jnp.asarray(np.asarray(x), dtype)
        samples = dl.Samples(
            arr(self.position), arr(self.normal), arr(view), jnp.asarray(self.front),
            jnp.asarray(self.material, jnp.int32), jnp.asarray(self.back, jnp.int32),
        )
        materials = dl.stack_materials(
            [dl.Material(**{k: arr(v) for k, v in m.items()}) for m in self.materials]
        )
        lights = []
        for light in self.lights:
            c = {k: arr(light[k]) for k in ("ambient", "diffuse", "specular")}
            if light["kind"] == "directional":
                lights.append(dl.DirectionalLight(direction=arr(light["direction"]), **c))
            elif light["kind"] == "point":
                lights.append(dl.PointLight(position=arr(light["position"]),
                                            attenuation=arr(light["attenuation"]), **c))
            else:
                lights.append(dl.SpotLight(
                    position=arr(light["position"]), direction=arr(light["direction"]),
                    cutoff_deg=arr(light["cutoff"]), exponent=arr(light["exponent"]),
                    attenuation=arr(light["attenuation"]), **c))
        model = dl.LightingModel(
            global_ambient=arr(self.global_ambient), local_viewer=local_viewer,
            two_sided=two_sided, specular_model=specular_model,
        )
        return samples, materials, tuple(lights), model


def random_scene(seed, n=24):
    return Scene(np.random.default_rng(seed), n)


def _spot_coverage(scene):
    """(inside, outside) counts of sample-spot pairs with a real cone."""
    inside = outside = 0
    for light in scene.lights:
        if light["kind"] != "spot" or light["cutoff"] == 180.0:
            continue
        for p in scene.position:
            to_light = _unit(light["position"] - p)
            c = -to_light @ _unit(light["direction"])
            if c >= math.cos(math.radians(light["cutoff"])):
                inside += 1
            else:
                outside += 1
    return inside, outside


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("local_viewer", [True, False])
@pytest.mark.parametrize("specular_model", ["blinn", "phong"])
@pytest.mark.parametrize("two_sided", [True, False])
def test_matches_independent_reference(seed, local_viewer, specular_model, two_sided):
    """The whole equation (six mixed lights, attenuation, cones, three materials, two-sided,
    local/infinite viewer, Blinn/Phong) equals the loop reference to ~1e-12 relative."""
    scene = random_scene(seed)
    inside, outside = _spot_coverage(scene)
    assert inside > 0 and outside > 0  # the scene exercises both sides of a cone
    expected = reference_shade(
        scene, local_viewer=local_viewer, two_sided=two_sided, specular_model=specular_model
    )
    args = scene.library(
        local_viewer=local_viewer, specular_model=specular_model, two_sided=two_sided
    )
    actual = np.asarray(dl.shade_samples(*args))
    assert actual.dtype == np.float64
    np.testing.assert_allclose(actual, expected, rtol=1e-12, atol=1e-14)


def test_reference_scenes_have_visible_highlights():
    """Guard against a vacuous comparison: the random scenes do contain specular light."""
    for seed in range(4):
        scene = random_scene(seed)
        args = scene.library(local_viewer=True, specular_model="blinn")
        _, secondary = dl.shade_components(*args)
        assert np.count_nonzero(np.asarray(secondary).sum(-1) > 1e-3) >= 3


# --------------------------------------------------------------------------------------------
# 3. check_grads for every parameter (float64)
# --------------------------------------------------------------------------------------------


def _kink_margin(scene):
    """Smallest distance of any sample-light pair to a kink (n.l = 0, the cone's edge):
    check_grads' finite differences must not cross one."""
    margins = []
    for k in range(scene.n):
        p, n = scene.position[k], _unit(scene.normal[k])
        for light in scene.lights:
            if light["kind"] == "directional":
                to_light = -_unit(light["direction"])
            else:
                to_light = _unit(light["position"] - p)
                if light["kind"] == "spot" and light["cutoff"] != 180.0:
                    c = -to_light @ _unit(light["direction"])
                    margins.append(abs(c - math.cos(math.radians(light["cutoff"]))))
            margins.append(abs(n @ to_light))
    return min(margins)


@functools.cache
def _grad_setup():
    """A fixed random scene (12 samples; directional, point and narrow spot lights) and ONE
    jitted renderer of `{"material", "lights"}`, shared by all parameter checks."""
    scene = random_scene(5, n=12)
    scene.lights = [scene.lights[i] for i in (0, 1, 3)]
    scene.lights[1]["attenuation"] = np.array([0.5, 0.3, 0.1])
    scene.materials[1]["shininess"] = 3.0  # no s < 1 (infinite slope at the lobe's edge)
    assert _kink_margin(scene) > 1e-3
    samples, materials, lights, model = scene.library(
        local_viewer=True, specular_model="blinn", two_sided=True
    )
    assert not np.all(np.asarray(samples.front_facing))
    render = jax.jit(lambda p: dl.shade_samples(samples, p["material"], p["lights"], model))
    return {"material": materials, "lights": lights}, render


def _checked(params, render, where, transform=lambda x: x):
    """`x -> render(params with where(params) = transform(x))`.

    Every other leaf gets `+ 0 * sum(x)`, so jvp/vjp see non-zero tangents on all inputs and
    reuse one compiled derivative of `render` for every parameter (a large time saving)."""

    def f(x):
        zero = 0.0 * jnp.sum(x)
        full = jax.tree.map(lambda leaf: leaf + zero, params)
        return render(eqx.tree_at(where, full, transform(x)))

    return f


MATERIAL_FIELDS = ["ambient", "diffuse", "specular", "emission", "shininess"]


@pytest.mark.parametrize("field", MATERIAL_FIELDS)
def test_check_grads_material(field):
    """First-order fwd and rev derivatives w.r.t. each field of a three-material stack match
    finite differences (two-sided, so front and back materials both matter)."""
    params, render = _grad_setup()
    where = lambda p: getattr(p["material"], field)
    check_grads(_checked(params, render, where), (where(params),), order=1,
                modes=("fwd", "rev"), eps=1e-6)


LIGHT_FIELDS = [
    (0, "direction"), (0, "ambient"), (0, "diffuse"), (0, "specular"),
    (1, "position"), (1, "attenuation"), (1, "ambient"), (1, "diffuse"), (1, "specular"),
    (2, "position"), (2, "direction"), (2, "attenuation"), (2, "exponent"),
    (2, "ambient"), (2, "diffuse"), (2, "specular"),
]


@pytest.mark.parametrize("index, field", LIGHT_FIELDS)
def test_check_grads_light(index, field):
    """First-order fwd and rev derivatives w.r.t. each light parameter: directional (0),
    point (1) and spot (2) lights."""
    params, render = _grad_setup()
    where = lambda p: getattr(p["lights"][index], field)
    check_grads(_checked(params, render, where), (where(params),), order=1,
                modes=("fwd", "rev"), eps=1e-6)


def test_cutoff_gradient_is_finite_and_zero():
    """The cone's edge is a step: d/d cutoff is 0 almost everywhere, and finite (fwd and rev)."""
    params, render = _grad_setup()
    where = lambda p: p["lights"][2].cutoff_deg
    loss = lambda c: jnp.sum(_checked(params, render, where)(c))
    cutoff = where(params)
    rev = jax.grad(loss)(cutoff)
    fwd = jax.jvp(loss, (cutoff,), (jnp.ones_like(cutoff),))[1]
    assert np.isfinite(rev) and np.isfinite(fwd)
    assert rev == 0.0 and fwd == 0.0


def _near_highlight_normals(rng, n, to_light, view, max_angle):
    """Normals tilted from the Blinn half vector by up to `max_angle` radians."""
    h = _unit(to_light + view)
    a = _unit(np.cross(h, [1.0, 0.0, 0.0]))
    b = np.cross(h, a)
    theta = rng.uniform(0.0, max_angle, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    return (np.cos(theta)[:, None] * h
            + np.sin(theta)[:, None] * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b))


@jax.jit
def _lobe_render(p):
    """Specular only, one directional light, v = +z, of `{"shininess", "specular", "normal",
    "direction"}`: the Blinn lobe's colours stacked over the Phong lobe's, `(2N, 3)`, so one
    compiled program (and its derivatives) serves both lobes."""
    material = dl.Material(ambient=jnp.zeros(3), diffuse=jnp.zeros(3), specular=p["specular"],
                           shininess=p["shininess"])
    light = (dl.DirectionalLight(direction=p["direction"]),)
    samples = _samples(p["normal"], view=Z)
    return jnp.concatenate([
        dl.shade_samples(samples, material, light, dl.LightingModel(specular_model=model))
        for model in ("blinn", "phong")
    ])


def _lobe_params(shininess):
    """10 normals inside both lobes (within 1/sqrt(s) rad of the half vector; the Phong lobe,
    seen in the normal, is half as wide as Blinn's)."""
    rng = np.random.default_rng(3)
    to_light = _unit((0.3, 0.2, 1.0))
    normal = _near_highlight_normals(rng, 10, to_light, np.array(Z), 1.0 / math.sqrt(shininess))
    # Strong float64 leaves only: a weak-typed leaf would change the jit signature.
    params = dict(shininess=jnp.asarray(shininess, jnp.float64),
                  specular=jnp.array([1.0, 0.5, 0.25]),
                  normal=jnp.asarray(normal), direction=jnp.asarray(-to_light))
    assert np.asarray(_lobe_render(params))[:, 0].min() > 1e-3  # all inside the lobe
    return params


@pytest.mark.parametrize("shininess", [30.0, 1e4, 1e5])
def test_check_grads_inside_the_highlight(shininess):
    """Inside the highlight (Blinn and Phong lobes), d/ds, d/d specular, d/dn and d/dl match
    finite differences up to s = 1e5 (eps = 1e-8: the default 1e-4 steps across such
    sharply curved functions and fails in both dtypes)."""
    params = _lobe_params(shininess)
    for name in params:
        where = lambda p: p[name]
        check_grads(_checked(params, _lobe_render, where), (params[name],), order=1,
                    modes=("fwd", "rev"), eps=1e-8)


@pytest.mark.slow  # order 2
@pytest.mark.parametrize("shininess", [30.0, 1e3])
def test_check_grads_log_shininess_second_order(shininess):
    """Second-order derivatives in u = log(s) (where the lobe is smooth enough for
    finite differences at the default step) match finite differences of
    the first, in the highlight, Blinn and Phong lobes."""
    params = _lobe_params(shininess)
    f = _checked(params, _lobe_render, lambda p: p["shininess"], jnp.exp)
    check_grads(f, (jnp.log(params["shininess"]),), order=2, modes=MODES2, eps=1e-7)


MODES2 = ("rev",)


# --------------------------------------------------------------------------------------------
# 4. Degenerate configurations: no NaN / inf in values, grad, jacfwd, jvp
# --------------------------------------------------------------------------------------------

TINY = 1e-310  # a float64 denormal


def _degenerate_case(name):
    """Four samples plus three lights (directional, point, spot), overridden per case."""
    p = dict(
        position=np.zeros((4, 3)),
        normal=np.tile([0.0, 0.0, 1.0], (4, 1)),
        view=np.tile([0.0, 0.0, 1.0], (4, 1)),
        dir_direction=np.array([-0.6, 0.0, -0.8]),
        point_position=np.array([0.0, 1.0, 2.0]),
        point_attenuation=np.array([1.0, 0.1, 0.1]),
        spot_position=np.array([1.0, 0.0, 2.0]),
        spot_direction=np.array([-0.5, 0.0, -1.0]),
        spot_attenuation=np.array([1.0, 0.0, 0.1]),
        spot_cutoff=np.array(45.0),
        spot_exponent=np.array(2.0),
        light_color=np.array([0.7, 0.8, 0.9]),
    )
    front = np.array([True, True, False, False])
    if name == "n.l = 0":  # light exactly tangent to the surface
        p["dir_direction"] = np.array([-1.0, 0.0, 0.0])
        p["point_position"] = np.array([0.0, 3.0, 0.0])
        p["spot_position"] = np.array([3.0, 0.0, 0.0])
        p["spot_direction"] = np.array([-1.0, 0.0, 0.0])
    elif name == "n.h = 0":  # n.l = 0.8 > 0 but l + v is tangent
        p["dir_direction"] = np.array([-0.6, 0.0, -0.8])
        p["view"] = np.tile([0.6, 0.0, -0.8], (4, 1))
    elif name == "n.h < 0":
        p["view"] = np.tile([0.0, 0.0, -1.0], (4, 1))
    elif name == "highlight peak":  # n = h exactly: log cos = 0
        p["dir_direction"] = np.array([0.0, 0.0, -1.0])
        p["point_position"] = np.array([0.0, 0.0, 3.0])
        p["spot_position"] = np.array([0.0, 0.0, 2.0])
        p["spot_direction"] = np.array([0.0, 0.0, -1.0])
    elif name == "zero normal":
        p["normal"] = np.zeros((4, 3))
    elif name == "zero view":
        p["view"] = np.zeros((4, 3))
    elif name == "light at the point":  # point and spot exactly at the samples, k0 = 0, k1 = 1
        p["point_position"] = np.zeros(3)
        p["spot_position"] = np.zeros(3)
        p["point_attenuation"] = np.array([0.0, 1.0, 0.0])
        p["spot_attenuation"] = np.array([0.0, 1.0, 0.0])
    elif name == "light at the point, k0 = 1":
        p["point_position"] = np.zeros(3)
        p["spot_position"] = np.zeros(3)
        p["spot_cutoff"] = np.array(180.0)
    elif name == "back faces":
        front = np.zeros(4, bool)
        p["view"] = np.tile([0.0, 0.0, -1.0], (4, 1))
        p["dir_direction"] = np.array([0.3, 0.0, 1.0])
    elif name == "denormal vectors":
        p["normal"] = np.array([[TINY, 0, 0], [0, TINY, TINY], [0, 0, 5e-324], [0, 0, 1.0]])
        p["view"] = np.array([[0, 0, 1.0], [TINY, 0, 0], [0, 0, 1.0], [0, 0, TINY]])
        p["dir_direction"] = np.array([0.0, 0.0, -TINY])
        p["point_position"] = np.array([TINY, 0.0, 0.0])
        p["spot_position"] = np.array([0.0, 0.0, TINY])
    elif name == "exactly tangent and behind mix":
        p["normal"] = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    else:
        raise AssertionError(name)
    return {k: jnp.asarray(v) for k, v in p.items()}, jnp.asarray(front)


DEGENERATE_CASES = [
    "n.l = 0", "n.h = 0", "n.h < 0", "highlight peak", "zero normal", "zero view",
    "light at the point", "light at the point, k0 = 1", "back faces", "denormal vectors",
    "exactly tangent and behind mix",
]
SHININESS_VALUES = [0.0, 0.5, 1.0, 1e4, 1e5]


def _degenerate_shade(params, front, specular_model, two_sided):
    c = params["light_color"]
    lights = (
        dl.DirectionalLight(direction=params["dir_direction"], ambient=0.1 * c, diffuse=c,
                            specular=c),
        dl.PointLight(position=params["point_position"], attenuation=params["point_attenuation"],
                      ambient=0.1 * c, diffuse=c, specular=c),
        dl.SpotLight(position=params["spot_position"], direction=params["spot_direction"],
                     cutoff_deg=params["spot_cutoff"], exponent=params["spot_exponent"],
                     attenuation=params["spot_attenuation"], ambient=0.1 * c, diffuse=c,
                     specular=c),
    )
    s = params["shininess"]
    materials = dl.Material(
        ambient=params["ambient"], diffuse=params["diffuse"], specular=params["specular"],
        emission=params["emission"], shininess=jnp.stack([s, 2.0 * s]),
    )
    n = params["position"].shape[0]
    samples = dl.Samples(
        params["position"], params["normal"], params["view"], front,
        jnp.zeros((n,), jnp.int32), jnp.ones((n,), jnp.int32),
    )
    model = dl.LightingModel(two_sided=two_sided, specular_model=specular_model)
    return dl.shade_samples(samples, materials, lights, model)


VARIANTS = (("blinn", True), ("phong", False))  # (specular model, two-sided)


@jax.jit
def _all_derivatives(params, front, tangent):
    """Value, jax.grad of the sum, jax.jacfwd and jax.jvp, for both model variants."""
    out = {}
    for specular_model, two_sided in VARIANTS:
        f = lambda q: _degenerate_shade(q, front, specular_model, two_sided)
        value, grad = jax.value_and_grad(lambda q: jnp.sum(f(q)))(params)
        out[specular_model, two_sided] = (
            value, grad, jax.jacfwd(f)(params), jax.jvp(f, (params,), (tangent,))
        )
    return out


@pytest.mark.parametrize("shininess", SHININESS_VALUES)
@pytest.mark.parametrize("case", DEGENERATE_CASES)
def test_degenerate_cases_are_finite(case, shininess):
    """No NaN or inf in value, jax.grad, jax.jacfwd or jax.jvp at the degenerate inputs, for
    every parameter (samples, material, lights) and every model variant."""
    params, front = _degenerate_case(case)
    params.update(
        ambient=jnp.array([[0.2, 0.2, 0.2], [0.1, 0.3, 0.2]]),
        diffuse=jnp.array([[0.8, 0.6, 0.4], [0.3, 0.5, 0.7]]),
        specular=jnp.array([[0.5, 0.5, 0.5], [0.9, 0.8, 0.7]]),
        emission=jnp.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]),
        shininess=jnp.asarray(shininess),
    )
    tangent = jax.tree.map(jnp.ones_like, params)
    results = _all_derivatives(params, front, tangent)
    for variant, arrays in results.items():
        for leaf in jax.tree.leaves(arrays):
            assert np.all(np.isfinite(np.asarray(leaf))), (case, shininess, variant)


def test_light_at_the_point_has_no_diffuse_or_specular():
    """A point light exactly at the sample has no direction: only its ambient term remains,
    attenuated by 1/k0 (here k0 = 2)."""
    light = dl.PointLight(position=(0.0, 0.0, 0.0), attenuation=(2.0, 1.0, 0.0),
                          ambient=(0.4, 0.4, 0.4))
    material = dl.Material(ambient=(0.5, 0.5, 0.5), specular=(1.0, 1.0, 1.0), shininess=0.0)
    primary, secondary = _components(_samples(Z), material, (light,))
    _close(primary, 0.5 * 0.4 / 2.0)
    _close(secondary, 0.0, atol=0.0)


def test_light_at_the_point_with_k0_zero_has_finite_gradients():
    """Regression: a point light exactly at the sample with attenuation (0, 1, 0) has a
    finite (huge) factor 1/tiny, and its gradient must be finite too, not 0 * inf = NaN."""
    samples = _samples(Z)
    material = dl.Material()

    def f(attenuation, ambient):
        light = dl.PointLight(position=(0.0, 0.0, 0.0), attenuation=attenuation,
                              ambient=ambient)
        return jnp.sum(dl.shade_samples(samples, material, (light,), dl.LightingModel()))

    k, a = jnp.array([0.0, 1.0, 0.0]), jnp.array([0.1, 0.1, 0.1])
    assert np.isfinite(f(k, a))
    grads = jax.jit(jax.grad(f, argnums=(0, 1)))(k, a)
    tangents = jax.jit(lambda k, a: jax.jvp(f, (k, a), (jnp.ones(3), jnp.zeros(3)))[1])(k, a)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads), grads
    assert np.isfinite(tangents), tangents


def test_spot_light_shades_several_points():
    """Regression: `SpotLight.incidence` on N > 1 points (scalar exponent against (N,)
    cosines) must also pass the project's jaxtyping/beartype runtime checks."""
    light = dl.SpotLight(position=(0.0, 0.0, 2.0), direction=(0.0, 0.0, -1.0),
                         cutoff_deg=30.0, exponent=2.0)
    points = jnp.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.5, 0.0, 0.0]])
    to_light, factor = light.incidence(points)
    _close(factor, [1.0, 4.0 / 4.25, 0.0], rtol=1e-14)
    _close(to_light[0], Z)


@pytest.mark.parametrize(
    "case", ["zero normal", "denormal vectors", "light at the point", "n.h = 0", "highlight peak"]
)
def test_degenerate_cases_are_finite_in_float32(float32, case):
    """The same degenerate inputs in float32 (denormals 1e-40, s = 1e5): finite value and
    gradient."""
    params, front = _degenerate_case(case)
    params = {k: v.astype(jnp.float32) for k, v in params.items()}
    if case == "denormal vectors":  # the float64 denormals underflow to 0 in float32
        params["normal"] = jnp.array([[1e-40, 0, 0], [0, 1e-40, 1e-40], [0, 0, 1e-45], [0, 0, 1]])
        params["view"] = jnp.array([[0, 0, 1.0], [1e-40, 0, 0], [0, 0, 1], [0, 0, 1e-40]])
        params["dir_direction"] = jnp.array([0.0, 0.0, -1e-40])
    params.update(
        ambient=jnp.full((2, 3), 0.2), diffuse=jnp.full((2, 3), 0.8),
        specular=jnp.full((2, 3), 0.5), emission=jnp.zeros((2, 3)), shininess=jnp.asarray(1e5),
    )
    value, grad = _value_and_grad(params, front)
    for leaf in jax.tree.leaves((value, grad)):
        assert leaf.dtype == jnp.float32
        assert np.all(np.isfinite(np.asarray(leaf))), case


@jax.jit
def _value_and_grad(params, front):
    """Value and jax.grad of the sum (Blinn, two-sided): a cheaper compile for float32."""
    return jax.value_and_grad(lambda q: jnp.sum(_degenerate_shade(q, front, "blinn", True)))(
        params
    )


# --------------------------------------------------------------------------------------------
# 5. float32 highlights; forward-mode compatibility
# --------------------------------------------------------------------------------------------


def _reference_specular(normal, to_light, view, shininess, specular_model):
    """float64 lobe (gated) from the given (float32-rounded, upcast) vectors."""
    out = np.zeros(len(normal))
    l = _unit(to_light)
    for k in range(len(normal)):
        n = _unit(normal[k])
        v = _unit(view[k])
        if n @ l <= 0:
            continue
        if specular_model == "blinn":
            c = n @ _unit(l + v)
        else:
            c = (2 * (n @ l) * n - l) @ v
        out[k] = max(c, 0.0) ** shininess
    return out


def _float32_highlight_error(shininess, specular_model):
    rng = np.random.default_rng(7)
    to_light = _unit((0.3, -0.4, 1.0)).astype(np.float32)
    view = np.tile(_unit((-0.1, 0.2, 1.0)), (256, 1)).astype(np.float32)
    h = _unit(to_light.astype(np.float64) + view[0])
    # Angle range covering the lobe (Phong's lobe is about half as wide in the normal).
    normal = _near_highlight_normals(rng, 256, to_light, view[0], 3.0 / math.sqrt(shininess))
    normal = (normal * rng.uniform(0.5, 2.0, (256, 1))).astype(np.float32)
    unit_normal = normal / np.linalg.norm(normal.astype(np.float64), axis=1, keepdims=True)
    assert (unit_normal @ h).min() > 0.99
    expected = _reference_specular(
        normal.astype(np.float64), to_light.astype(np.float64), view.astype(np.float64),
        shininess, specular_model,
    )
    inside = expected >= 1e-3  # the peak is 1
    assert inside.sum() > 50
    light = (dl.DirectionalLight(direction=jnp.asarray(-to_light), diffuse=jnp.zeros(3)),)
    material = dl.Material(ambient=jnp.zeros(3), diffuse=jnp.zeros(3), specular=jnp.ones(3),
                           shininess=jnp.asarray(shininess, jnp.float32))
    model = dl.LightingModel(global_ambient=jnp.zeros(3), specular_model=specular_model)
    samples = _samples(normal, view=view, dtype=jnp.float32)
    out = jax.jit(dl.shade_samples)(samples, material, light, model)
    assert out.dtype == jnp.float32
    actual = np.asarray(out, np.float64)[:, 0]
    return np.max(np.abs(actual[inside] - expected[inside]) / expected[inside])


@pytest.mark.parametrize("specular_model", ["blinn", "phong"])
@pytest.mark.parametrize("shininess, tolerance", [(1e3, 1e-4), (1e4, 1e-4), (1e5, 1e-3)])
def test_float32_highlight_accuracy(float32, shininess, tolerance, specular_model):
    """float32 highlight at s = 1e4 within 1e-4 relative of float64 on the same rounded inputs,
    at s = 1e5 within 1e-3 (the achieved error is printed; run with -s to see it)."""
    error = _float32_highlight_error(shininess, specular_model)
    print(f"\nfloat32 {specular_model} s={shininess:g}: max rel error in lobe {error:.2e}")
    assert error <= tolerance


def test_jacfwd_equals_jacrev_wrt_material():
    """Forward-mode compatibility: the material Jacobian is the same in fwd and rev mode."""
    params, render = _grad_setup()
    f = lambda m: render({"material": m, "lights": params["lights"]})
    fwd = jax.jacfwd(f)(params["material"])
    rev = jax.jacrev(f)(params["material"])
    for name in MATERIAL_FIELDS:
        a, b = np.asarray(getattr(fwd, name)), np.asarray(getattr(rev, name))
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14, err_msg=name)
    assert np.abs(np.asarray(fwd.shininess)).max() > 0  # the highlight is seen
