"""Staged shading, the surface a solver layer builds on (`fitting` uses it): the geometry
terms of the Phong equation computed once (`stage`, `LightTerms`) and combined with the
materials at every solver step (`combine`), the lights' colours as data (`light_colors`,
`incoming_light`, `incoming_specular`), the covered pixels of a G-buffer as fragments
(`fragments`, `Fragments`) and their shading and blending into an image (`shade_fragments`,
`blend`, `vertex_colors`, `to_image`), and a texture's bilinear taps (`texture_taps`).

A user who renders or fits scenes needs none of it: `difflight.shade_gbuffer`,
`difflight.shade_samples` and `Scene.render` shade in one call.
"""

from ._phong import (
    LightTerms as LightTerms,
    combine as combine,
    incoming_light as incoming_light,
    incoming_specular as incoming_specular,
    light_colors as light_colors,
    stage as stage,
)
from ._shade import (
    Fragments as Fragments,
    blend as blend,
    fragments as fragments,
    shade_fragments as shade_fragments,
    to_image as to_image,
    vertex_colors as vertex_colors,
)
from ._texture import texture_taps as texture_taps
