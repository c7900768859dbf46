"""Shading modes over a G-buffer (`difflight._shade`): flat, Gouraud and Phong shading,
background, shapes; Phong shading of the analytic sphere."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl


H, W = 2, 3
CAMERA = dl.Camera(eye=(0.0, 0.0, 5.0), look_at=(0.0, 0.0, 0.0), width=W, height=H)
AXIS = np.array([0.0, 0.0, 1.0])  # CAMERA.view_axis


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _hand_gbuffer():
    """A 2x3 G-buffer: pixels (0,2) and (1,1) uncovered; (1,0) back-facing; the shading
    normal differs from the face normal everywhere, and the corners differ from the hit point."""
    rng = np.random.default_rng(0)
    mask = np.array([[True, True, False], [True, False, True]])
    front = np.array([[True, True, False], [False, False, True]])
    position = rng.uniform(-0.5, 0.5, (H, W, 3))
    face_normal = _unit(rng.normal(size=(H, W, 3)) * 0.3 + AXIS)
    normal = _unit(face_normal + rng.normal(size=(H, W, 3)) * 0.3)
    corner_position = position[:, :, None, :] + rng.uniform(-0.2, 0.2, (H, W, 3, 3))
    corner_normal = _unit(normal[:, :, None, :] + rng.normal(size=(H, W, 3, 3)) * 0.3)
    barycentric = rng.uniform(0.1, 1.0, (H, W, 3))
    barycentric /= barycentric.sum(-1, keepdims=True)
    view = _unit(np.asarray(CAMERA.eye) - position)
    material = np.array([[0, 1, -1], [1, -1, 0]])
    back_material = np.array([[1, 0, -1], [2, -1, 2]])
    face = np.where(mask, np.arange(H * W).reshape(H, W), -1)
    m3, m4 = mask[..., None], mask[..., None, None]
    return dl.GBuffer(
        position=np.where(m3, position, 0.0),
        normal=np.where(m3, normal, 0.0),
        face_normal=np.where(m3, face_normal, 0.0),
        barycentric=np.where(m3, barycentric, 0.0),
        corner_position=np.where(m4, corner_position, 0.0),
        corner_normal=np.where(m4, corner_normal, 0.0),
        face=face,
        object=np.where(mask, 0, -1),
        material=np.where(mask, material, -1),
        back_material=np.where(mask, back_material, -1),
        front_facing=front & mask,
        mask=mask,
        view=np.where(m3, view, 0.0),
    )


MATERIALS = dl.stack_materials(
    [
        dl.Material(ambient=(0.2, 0.1, 0.1), diffuse=(0.8, 0.3, 0.2), specular=(0.5, 0.5, 0.5),
                    shininess=20.0, emission=(0.01, 0.0, 0.0)),
        dl.Material(ambient=(0.1, 0.2, 0.1), diffuse=(0.2, 0.7, 0.3), specular=(0.3, 0.3, 0.6),
                    shininess=5.0),
        dl.Material(ambient=(0.1, 0.1, 0.2), diffuse=(0.1, 0.2, 0.9), specular=(0.9, 0.9, 0.9),
                    shininess=80.0),
    ]
)
FIRST, _, THIRD = dl.unstack_materials(MATERIALS)
LIGHTS = (
    dl.DirectionalLight(direction=(-0.3, -0.2, -1.0), ambient=(0.05, 0.05, 0.05)),
    dl.PointLight(position=(1.0, 2.0, 3.0), attenuation=(1.0, 0.1, 0.02),
                  diffuse=(0.6, 0.6, 0.5), specular=(0.8, 0.8, 0.8)),
    dl.DirectionalLight(direction=(0.2, 0.1, 1.0), diffuse=(0.3, 0.3, 0.3)),  # lights backs
)


def _samples(position, normal, view, front, material, back):
    return dl.Samples(
        position=jnp.asarray(position), normal=jnp.asarray(normal), view=jnp.asarray(view),
        front_facing=jnp.asarray(front), material=jnp.asarray(material, jnp.int32),
        back_material=jnp.asarray(back, jnp.int32),
    )


def _shade(samples, model):
    return np.asarray(dl.shade_samples(samples, MATERIALS, LIGHTS, model))


MODEL_VARIANTS = [
    dict(local_viewer=False, two_sided=False),
    dict(local_viewer=True, two_sided=True, specular_model="phong"),
]


@pytest.mark.parametrize("variant", MODEL_VARIANTS)
def test_phong_shading_per_pixel(variant):
    """Phong shading evaluates the equation on the interpolated normal, once per covered
    pixel at the hit point; the view vector is the G-buffer's (local viewer) or the camera
    axis (infinite viewer)."""
    g = _hand_gbuffer()
    model = dl.LightingModel(shading="phong", **variant)
    image = np.asarray(dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, model))
    m = g.mask
    normal = g.normal
    view = g.view[m] if model.local_viewer else np.broadcast_to(AXIS, (m.sum(), 3))
    expected = _shade(
        _samples(g.position[m], normal[m], view, g.front_facing[m], g.material[m],
                 g.back_material[m]),
        model,
    )
    np.testing.assert_allclose(image[m], expected, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("variant", MODEL_VARIANTS)
def test_flat_is_the_provoking_vertex(variant):
    """GL_FLAT: every pixel of a triangle takes the equation at its provoking vertex, the
    last corner (`c` of `(a, b, c)`), with that vertex's position and normal (the view
    vector toward the eye from it, for a local viewer)."""
    g = _hand_gbuffer()
    model = dl.LightingModel(shading="flat", clamp_vertex_color=False, **variant)
    image = np.asarray(dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, model))
    m = g.mask
    position, normal = g.corner_position[m][:, 2], g.corner_normal[m][:, 2]
    view = (_unit(np.asarray(CAMERA.eye) - position) if model.local_viewer
            else np.broadcast_to(AXIS, position.shape))
    expected = _shade(_samples(position, normal, view, g.front_facing[m], g.material[m],
                               g.back_material[m]), model)
    np.testing.assert_allclose(image[m], expected, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("shading", ["gouraud", "flat"])
@pytest.mark.parametrize("separate", [False, True])
def test_vertex_colors_are_clamped_before_blending(shading, separate):
    """GL_CLAMP_VERTEX_COLOR (on by default): each vertex colour is clamped to [0, 1], the
    primary and the secondary apart with GL_SEPARATE_SPECULAR_COLOR, then blended; off,
    the unclamped blend. Under a light bright enough to take most vertices past 1."""
    g = _hand_gbuffer()
    bright = tuple(eqx_scale(light, 4.0) for light in LIGHTS)
    m = g.mask
    k = 3 if shading == "gouraud" else 1
    corners = slice(3 - k, 3)
    position = g.corner_position[m][:, corners].reshape(-1, 3)
    normal = g.corner_normal[m][:, corners].reshape(-1, 3)
    view = np.broadcast_to(AXIS, position.shape)
    per_corner = lambda a: np.repeat(a[m], k)
    samples = _samples(position, normal, view, per_corner(g.front_facing),
                       per_corner(g.material), per_corner(g.back_material))
    model = dl.LightingModel(shading=shading, separate_specular=separate)
    primary, secondary = (np.asarray(x).reshape(-1, k, 3) for x in dl.shade_components(
        samples, MATERIALS, bright, model))
    weights = g.barycentric[m] if shading == "gouraud" else np.ones((m.sum(), 1))
    mix = lambda c: np.einsum("pc,pcj->pj", weights, c)
    if separate:
        expected = mix(np.clip(primary, 0, 1)) + mix(np.clip(secondary, 0, 1))
    else:
        expected = mix(np.clip(primary + secondary, 0, 1))
    image = np.asarray(dl.shade_gbuffer(g, CAMERA, MATERIALS, bright, model))
    np.testing.assert_allclose(image[m], expected, rtol=1e-13, atol=1e-15)
    assert np.mean(primary + secondary > 1) > 0.3  # the clamp is exercised
    off = np.asarray(dl.shade_gbuffer(g, CAMERA, MATERIALS, bright, dl.LightingModel(
        shading=shading, separate_specular=separate, clamp_vertex_color=False)))
    np.testing.assert_allclose(off[m], mix(primary + secondary), rtol=1e-13, atol=1e-15)


def eqx_scale(light, factor):
    """`light` with its ambient, diffuse and specular colours times `factor`."""
    return eqx.tree_at(lambda l: (l.ambient, l.diffuse, l.specular), light,
                       replace_fn=lambda c: c * factor)


def test_flat_differs_from_phong_when_normals_differ():
    """Guard: the hand G-buffer really separates flat from Phong shading."""
    g = _hand_gbuffer()
    flat = dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, dl.LightingModel(shading="flat"))
    phong = dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, dl.LightingModel(shading="phong"))
    assert np.abs(np.asarray(flat) - np.asarray(phong))[g.mask].min() > 1e-4


@pytest.mark.parametrize("variant", MODEL_VARIANTS)
def test_gouraud_is_the_barycentric_blend_of_corner_colors(variant):
    """Gouraud: the equation at the hit face's three corners (corner position and vertex
    normal; per-corner view vector toward the eye for a local viewer), blended with the
    pixel's barycentric weights."""
    g = _hand_gbuffer()
    model = dl.LightingModel(shading="gouraud", clamp_vertex_color=False, **variant)
    image = np.asarray(dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, model))
    m = g.mask
    k = m.sum()
    position = g.corner_position[m].reshape(-1, 3)  # (pixel, corner) major
    normal = g.corner_normal[m].reshape(-1, 3)
    if model.local_viewer:
        view = _unit(np.asarray(CAMERA.eye) - position)
    else:
        view = np.broadcast_to(AXIS, position.shape)
    per_corner = lambda a: np.repeat(a[m], 3)
    corners = _shade(
        _samples(position, normal, view, per_corner(g.front_facing), per_corner(g.material),
                 per_corner(g.back_material)),
        model,
    ).reshape(k, 3, 3)
    expected = np.einsum("pc,pcj->pj", g.barycentric[m], corners)
    np.testing.assert_allclose(image[m], expected, rtol=1e-13, atol=1e-15)
    # And one pixel spelled out: c = b0 c0 + b1 c1 + b2 c2.
    b = g.barycentric[m][0]
    np.testing.assert_allclose(image[m][0], b[0] * corners[0, 0] + b[1] * corners[0, 1]
                               + b[2] * corners[0, 2], rtol=1e-13)


def test_gouraud_differs_from_phong_shading():
    """Guard: interpolating colours is not the same as interpolating normals here."""
    g = _hand_gbuffer()
    gouraud = dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, dl.LightingModel(shading="gouraud"))
    phong = dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, dl.LightingModel(shading="phong"))
    assert np.abs(np.asarray(gouraud) - np.asarray(phong))[g.mask].min() > 1e-4


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
def test_uncovered_pixels_get_the_background(shading):
    """Pixels with mask False are exactly the background colour (default black)."""
    g = _hand_gbuffer()
    model = dl.LightingModel(shading=shading, two_sided=True)
    image = np.asarray(dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, model,
                                        background=(0.1, 0.2, 0.3)))
    assert np.all(image[~g.mask] == np.array([0.1, 0.2, 0.3]))
    black = np.asarray(dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, model))
    assert np.all(black[~g.mask] == 0.0)
    np.testing.assert_array_equal(black[g.mask], image[g.mask])


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
@pytest.mark.parametrize("local_viewer", [True, False])
def test_shade_gbuffer_is_finite_with_shape_hw3(shading, local_viewer):
    """The output is (H, W, 3) float64 and finite for every mode (covered or not)."""
    g = _hand_gbuffer()
    model = dl.LightingModel(shading=shading, local_viewer=local_viewer, two_sided=True)
    image = dl.shade_gbuffer(g, CAMERA, MATERIALS, LIGHTS, model)
    assert image.shape == (H, W, 3) and image.dtype == np.float64
    assert np.all(np.isfinite(np.asarray(image)))


def test_empty_gbuffer_is_all_background():
    """No covered pixel at all: the image is the background, still (H, W, 3) and finite."""
    empty = dl.sphere_gbuffer(CAMERA, center=(0.0, 0.0, -100.0), radius=0.1)
    assert not empty.mask.any()
    image = np.asarray(dl.shade_gbuffer(empty, CAMERA, MATERIALS, LIGHTS, dl.LightingModel(),
                                        background=(0.5, 0.5, 0.5)))
    assert image.shape == (H, W, 3) and np.all(image == 0.5)


def test_shade_gbuffer_gradient_is_finite():
    """jax.grad of the image w.r.t. the materials is finite over covered and uncovered pixels."""
    g = _hand_gbuffer()
    model = dl.LightingModel(shading="gouraud", two_sided=True)
    grad = jax.grad(
        lambda m: dl.shade_gbuffer(g, CAMERA, m, LIGHTS, model).sum()
    )(MATERIALS)
    for leaf in jax.tree.leaves(grad):
        assert np.all(np.isfinite(np.asarray(leaf)))


# --------------------------------------------------------------------------------------------
# The analytic sphere
# --------------------------------------------------------------------------------------------

SPHERE_CAMERA = dl.Camera(eye=(0.5, 1.0, 4.0), width=20, height=16, fov_y_deg=45.0)


@pytest.mark.parametrize(
    "center, radius, local_viewer",
    [((0.0, 0.0, 0.0), 1.0, True), ((0.0, 0.0, 0.0), 1.0, False), ((0.3, -0.2, 0.1), 0.7, True)],
)
def test_phong_shading_of_the_analytic_sphere(center, radius, local_viewer):
    """Phong shading of `sphere_gbuffer` is the per-pixel equation with n = (P - c) / r (for
    the unit sphere, n = P), view = toward the eye (local) or the camera axis."""
    g = dl.sphere_gbuffer(SPHERE_CAMERA, center=center, radius=radius)
    m = g.mask
    assert 30 < m.sum() < m.size
    p = g.position[m]
    n = (p - np.asarray(center)) / radius
    np.testing.assert_allclose(np.linalg.norm(p - np.asarray(center), axis=1), radius,
                               rtol=1e-12)
    np.testing.assert_allclose(g.normal[m], n, rtol=0, atol=1e-12)
    model = dl.LightingModel(shading="phong", local_viewer=local_viewer)
    image = np.asarray(dl.shade_gbuffer(g, SPHERE_CAMERA, FIRST, LIGHTS, model))
    if local_viewer:
        view = _unit(np.asarray(SPHERE_CAMERA.eye) - p)
    else:
        view = np.broadcast_to(SPHERE_CAMERA.view_axis, p.shape)
    k = m.sum()
    expected = np.asarray(dl.shade_samples(
        _samples(p, n, view, np.ones(k, bool), np.zeros(k), np.zeros(k)),
        FIRST, LIGHTS, model,
    ))
    np.testing.assert_allclose(image[m], expected, rtol=1e-11, atol=1e-13)
    assert np.all(image[~m] == 0.0)


def test_sphere_gouraud_and_flat_equal_phong():
    """The analytic sphere has no triangles (corners = hit point, face normal = normal), so
    all three modes agree (with vertex colours unclamped, as Phong shading's are)."""
    g = dl.sphere_gbuffer(SPHERE_CAMERA)
    images = [
        np.asarray(dl.shade_gbuffer(g, SPHERE_CAMERA, MATERIALS, LIGHTS, dl.LightingModel(
            shading=s, local_viewer=True, clamp_vertex_color=False)))
        for s in ("phong", "gouraud", "flat")
    ]
    np.testing.assert_allclose(images[1], images[0], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(images[2], images[0], rtol=1e-13, atol=1e-15)


def test_sphere_uses_its_material_index():
    """`sphere_gbuffer(material=k)` shades with `materials[k]`."""
    g = dl.sphere_gbuffer(SPHERE_CAMERA, material=2)
    model = dl.LightingModel()
    stacked = np.asarray(dl.shade_gbuffer(g, SPHERE_CAMERA, MATERIALS, LIGHTS, model))
    g0 = dl.sphere_gbuffer(SPHERE_CAMERA, material=0)
    single = np.asarray(dl.shade_gbuffer(g0, SPHERE_CAMERA, THIRD, LIGHTS, model))
    np.testing.assert_allclose(stacked, single, rtol=1e-14, atol=0)
