"""difflight: the OpenGL fixed-function (Phong) lighting equation in JAX, differentiable."""

import importlib.metadata

from . import limits as limits, staging as staging
from ._camera import Camera as Camera
from ._color import (
    apply_exposure as apply_exposure,
    clamp_unit as clamp_unit,
    srgb_decode as srgb_decode,
    srgb_encode as srgb_encode,
)
from ._errors import InputError as InputError, InputNote as InputNote
from ._gbuffer import GBuffer as GBuffer
from ._gltf import GltfScene as GltfScene, read_gltf as read_gltf
from ._implicit import sphere_gbuffer as sphere_gbuffer
from ._io import (
    SUPPORTED_EXTENSIONS as SUPPORTED_EXTENSIONS,
    Image as Image,
    read_image as read_image,
    write_image as write_image,
)
from ._light import (
    AbstractLight as AbstractLight,
    DirectionalLight as DirectionalLight,
    PointLight as PointLight,
    SpotLight as SpotLight,
)
from ._material import (
    Material as Material,
    stack_materials as stack_materials,
    unstack_materials as unstack_materials,
)
from ._model import LightingModel as LightingModel
from ._mtl import (
    MtlMaterial as MtlMaterial,
    read_mtl as read_mtl,
    write_mtl as write_mtl,
    write_obj as write_obj,
)
from ._normals import (
    face_normals as face_normals,
    implicit_normal as implicit_normal,
    vertex_normals as vertex_normals,
)
from ._phong import (
    Samples as Samples,
    shade_components as shade_components,
    shade_samples as shade_samples,
)
from ._raster import (
    LoadedMesh as LoadedMesh,
    MeshGroups as MeshGroups,
    RasterObject as RasterObject,
    load_mesh as load_mesh,
    load_mesh_groups as load_mesh_groups,
    mesh_uv as mesh_uv,
    primitive_mesh as primitive_mesh,
    rasterize as rasterize,
    transform_mesh as transform_mesh,
    transform_normals as transform_normals,
    welded_vertex_normals as welded_vertex_normals,
)
from ._safe import safe_normalize as safe_normalize
from ._scene import (
    Scene as Scene,
    SceneObject as SceneObject,
    View as View,
    load_scene as load_scene,
    material_to_dict as material_to_dict,
    parse_material_textures as parse_material_textures,
    parse_materials as parse_materials,
    parse_scene as parse_scene,
)
from ._shade import shade_gbuffer as shade_gbuffer
from ._texture import (
    FILTERS as FILTERS,
    TEXTURE_FIELDS as TEXTURE_FIELDS,
    WRAP_MODES as WRAP_MODES,
    MaterialTextures as MaterialTextures,
    Texture as Texture,
    sample_texture as sample_texture,
)


__version__ = importlib.metadata.version("difflight")
