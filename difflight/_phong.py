"""The full GL fixed-function lighting equation, split into a geometry stage and a combine.

For each sample (pixel or vertex) `P` with unit normal `n`, unit view vector `v` and material
`m`, over lights `i` (OpenGL 2.1, section 2.14.1):

    c = e_m + a_m * a_global
        + sum_i att_i * spot_i * [ a_m * a_i + (n . l_i)+ d_m * d_i + f_i (n . h_i)+^s s_m * s_i ]

with `f_i = [n . l_i > 0]` and `h_i = normalize(l_i + v)` (Blinn, GL's rule) or the reflection
lobe `(r_i . v)+^s`, `r_i = 2 (n . l_i) n - l_i` (Phong). Products of colours are per channel.

`stage` computes everything that depends only on geometry and light placement (`LightTerms`);
`combine` applies materials and light colours, which enter linearly, plus one `exp` per
sample-light for the shininess. `shade_samples = combine . stage` is the whole equation; a fitter
calls `stage` once and `combine` per iteration. Both paths are the same code.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._light import AbstractLight
from ._material import Material
from ._model import LightingModel
from ._safe import safe_normalize


class Samples(eqx.Module):
    """Points to shade, `(N, ...)`: positions, normals (any length), unit view vectors toward the
    viewer, front-facing flags and front/back material indices into a material stack."""

    position: Float[Array, "N 3"]
    normal: Float[Array, "N 3"]
    view: Float[Array, "N 3"]
    front_facing: Bool[Array, " N"]
    material: Int[Array, " N"]
    back_material: Int[Array, " N"]


class LightTerms(eqx.Module):
    """The equation's geometry, `(N, L)` per sample and light: no material, no light colour.

    - `material`: the index of the material that shades each sample (two-sided lighting picks
      the back material on back faces).
    - `factor`: `att_i * spot_i`.
    - `diffuse`: `factor * max(n . l, 0)`.
    - `specular`: `factor * f_i`, the gated weight of the specular lobe.
    - `log_cos`: `log` of the lobe's cosine where it is positive, else 0.
    - `lobe_visible`: the lobe's cosine is positive (where it is not, `cos^s` is 0 for `s > 0`
      and GL's `0^0 = 1` for `s = 0`).
    """

    material: Int[Array, " N"]
    factor: Float[Array, "N L"]
    diffuse: Float[Array, "N L"]
    specular: Float[Array, "N L"]
    log_cos: Float[Array, "N L"]
    lobe_visible: Bool[Array, "N L"]


def _dot(a: Float[Array, "N 3"], b: Float[Array, "N 3"]) -> Float[Array, " N"]:
    return jnp.sum(a * b, axis=-1)


def _light_terms(normal, view, position, light: AbstractLight, specular_model: str):
    to_light, factor = light.incidence(position)
    n_dot_l = _dot(normal, to_light)
    lit = n_dot_l > 0
    if specular_model == "blinn":
        # The sum of two unit vectors shorter than their rounding (the view exactly opposite the
        # light) has no direction; counting it as zero also bounds the Jacobian by 1 / eps,
        # where the default floor (1 / tiny) overflows in the chain rule.
        lobe_axis = safe_normalize(to_light + view, min_length=float(jnp.finfo(view.dtype).eps))
        cos = _dot(normal, lobe_axis)
        # 1 - cos computed as |n - h|^2 / 2: accurate near the highlight, where the naive
        # 1 - n.h loses all digits in float32 (error ~ s * 6e-8 relative).
        one_minus_cos = 0.5 * jnp.sum((normal - lobe_axis) ** 2, axis=-1)
    else:
        reflected = 2.0 * n_dot_l[:, None] * normal - to_light
        cos = _dot(reflected, view)
        one_minus_cos = 0.5 * jnp.sum((reflected - view) ** 2, axis=-1)
    visible = lit & (cos > 0)
    # Where the cosine is positive it is at least ~eps, so log1p stays finite after this floor.
    limit = 1.0 - jnp.finfo(one_minus_cos.dtype).eps
    one_minus_cos = jnp.where(visible, jnp.minimum(one_minus_cos, limit), 0.0)
    diffuse = factor * jnp.where(lit, n_dot_l, 0.0)
    specular = jnp.where(lit, factor, 0.0)
    return factor, diffuse, specular, jnp.log1p(-one_minus_cos), visible


def stage(samples: Samples, lights: tuple[AbstractLight, ...], model: LightingModel) -> LightTerms:
    """The material-independent part of the equation, for `combine`.

    **Arguments:**

    - `samples`: the points to shade.
    - `lights`: any number of lights of mixed types.
    - `model`: the lighting switches (`two_sided` and `specular_model` act here).

    **Returns:** a `LightTerms` with one column per light.
    """
    normal = safe_normalize(samples.normal)
    view = safe_normalize(samples.view)
    material = samples.material
    if model.two_sided:
        back = ~samples.front_facing
        normal = jnp.where(back[:, None], -normal, normal)
        material = jnp.where(back, samples.back_material, samples.material)
    n = samples.position.shape[0]
    columns = [
        _light_terms(normal, view, samples.position, light, model.specular_model)
        for light in lights
    ]
    if not columns:
        empty = jnp.zeros((n, 0), samples.position.dtype)
        return LightTerms(material, empty, empty, empty, empty, jnp.zeros((n, 0), bool))
    factor, diffuse, specular, log_cos, visible = (jnp.stack(c, axis=1) for c in zip(*columns))
    return LightTerms(material, factor, diffuse, specular, log_cos, visible)


def light_colors(
    lights: tuple[AbstractLight, ...], dtype
) -> tuple[Float[Array, "L 3"], Float[Array, "L 3"], Float[Array, "L 3"]]:
    """The lights' `(ambient, diffuse, specular)` colours stacked to `(L, 3)` each."""
    if not lights:
        empty = jnp.zeros((0, 3), dtype)
        return empty, empty, empty
    return tuple(
        jnp.stack([jnp.asarray(getattr(light, name), dtype) for light in lights])
        for name in ("ambient", "diffuse", "specular")
    )


def specular_lobe(terms: LightTerms, shininess: Float[Array, " N"]) -> Float[Array, "N L"]:
    """`cos^s` per sample-light from the staged logarithm: one `exp` each."""
    power = jnp.exp(jnp.where(terms.lobe_visible, shininess[:, None] * terms.log_cos, 0.0))
    zero_exponent = (shininess == 0)[:, None]
    return jnp.where(terms.lobe_visible, power, jnp.where(zero_exponent, 1.0, 0.0))


def incoming_light(
    terms: LightTerms,
    colors: tuple[Float[Array, "L 3"], Float[Array, "L 3"], Float[Array, "L 3"]],
    global_ambient: Float[Array, "3"],
) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"]]:
    """Ambient and diffuse light reaching each sample, summed over lights, before the material:
    `a_global + sum_i att_i spot_i a_i` and `sum_i att_i spot_i (n . l_i)+ d_i`, `(N, 3)` each.

    Neither depends on the material, so a fitter with fixed light colours computes them once.
    """
    ambient, diffuse, _ = colors
    return global_ambient[None, :] + terms.factor @ ambient, terms.diffuse @ diffuse


def incoming_specular(
    terms: LightTerms, shininess: Float[Array, " N"], specular: Float[Array, "L 3"]
) -> Float[Array, "N 3"]:
    """Specular light reaching each sample through its lobe: `sum_i att_i spot_i f_i cos^s s_i`."""
    return (terms.specular * specular_lobe(terms, shininess)) @ specular


def combine(
    terms: LightTerms,
    materials: Material,
    colors: tuple[Float[Array, "L 3"], Float[Array, "L 3"], Float[Array, "L 3"]],
    global_ambient: Float[Array, "3"],
) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"]]:
    """Apply materials and light colours to staged geometry.

    **Arguments:**

    - `terms`: from `stage`.
    - `materials`: a stack of materials, `(M, 3)` colours; `terms.material` indexes it.
    - `colors`: the lights' `(ambient, diffuse, specular)` colours, `(L, 3)` each, in the order
      the lights were given to `stage` (see `light_colors`).
    - `global_ambient`: `(3,)`.

    **Returns:** `(primary, secondary)`, `(N, 3)` linear RGB each: emission, ambient and diffuse,
    and the specular sum (GL's separate specular colour). Their sum is the lit colour.
    """
    m = terms.material
    ambient_in, diffuse_in = incoming_light(terms, colors, global_ambient)
    primary = (
        materials.emission[m]
        + materials.ambient[m] * ambient_in
        + materials.diffuse[m] * diffuse_in
    )
    secondary = materials.specular[m] * incoming_specular(
        terms, materials.shininess[m], colors[2]
    )
    return primary, secondary


def as_stack(materials: Material) -> Material:
    """A single material as a stack of one; a stack as it is."""
    return materials if materials.shininess.ndim == 1 else Material(
        materials.ambient[None],
        materials.diffuse[None],
        materials.specular[None],
        materials.emission[None],
        materials.shininess[None],
    )


def shade_components(
    samples: Samples,
    materials: Material,
    lights: tuple[AbstractLight, ...],
    model: LightingModel,
) -> tuple[Float[Array, "N 3"], Float[Array, "N 3"]]:
    """The GL lighting equation at each sample, as `(primary, secondary)` linear RGB `(N, 3)`."""
    lights = tuple(lights)
    terms = stage(samples, lights, model)
    colors = light_colors(lights, terms.factor.dtype)
    return combine(terms, as_stack(materials), colors, model.global_ambient)


def shade_samples(
    samples: Samples,
    materials: Material,
    lights: tuple[AbstractLight, ...],
    model: LightingModel,
) -> Float[Array, "N 3"]:
    """The full GL lighting equation at each sample: linear RGB `(N, 3)`, HDR, unclamped.

    **Arguments:**

    - `samples`: positions, normals, view vectors, facing flags and material indices.
    - `materials`: a single `Material` or a stack of them (`stack_materials`).
    - `lights`: any number of `DirectionalLight`, `PointLight` and `SpotLight`, mixed.
    - `model`: the lighting switches.

    !!! Example

        ```python
        color = dl.shade_samples(samples, dl.Material(diffuse=(0.7, 0.2, 0.2)),
                                 (dl.DirectionalLight(direction=(0, 0, -1)),), dl.LightingModel())
        ```
    """
    primary, secondary = shade_components(samples, materials, lights, model)
    return primary + secondary
