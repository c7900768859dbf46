"""Assets made, and results read back, by real Blender: run under a Python with `bpy`.

`python blender_assets.py COMMAND OUT_FOLDER_OR_FILE`, with COMMAND one of:

- `obj OUT`: a hard-edged (flat-shaded) cube, a smooth UV sphere and a plane whose base
  colour is a 2x2 image texture, exported with Blender's own OBJ exporter as a user does.
- `gltf OUT`: the same objects with a camera and a sun, a point and a spot light, exported as
  one GLB (camera and lights included, unitless light strengths).
- `read-obj FILE`: imports an OBJ + MTL with Blender's importer and prints, as JSON, each
  material's Principled base colour and, when an image feeds it, the image's pixels.

`bpy` pins numpy below 2 and so cannot share the environment of jax 0.10: the tests run this
script in Blender's own environment (`.ci/run` makes it as `.venv-blender`).
"""

import json
import math
import sys
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector


# The quadrants of the floor's texture, seen with its top row up (linear values).
QUADRANTS = {"top_left": (1, 0, 0), "top_right": (0, 1, 0),
             "bottom_left": (0, 0, 1), "bottom_right": (1, 1, 1)}


def _material(name: str, color=None, image=None):
    material = bpy.data.materials.new(name)
    material.use_nodes = True
    bsdf = material.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.4
    if image is None:
        bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    else:
        node = material.node_tree.nodes.new("ShaderNodeTexImage")
        node.image = image
        node.interpolation = "Closest"
        material.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def _quadrant_image(folder: Path):
    """A 16x16 texture, one colour an 8x8 quadrant (`QUADRANTS`)."""
    q = QUADRANTS
    pixels = np.ones((16, 16, 4))
    # Blender's pixels run from the bottom row up; 8-bit values are stored sRGB-encoded,
    # and 0 and 1 encode to themselves.
    pixels[8:, :8, :3], pixels[8:, 8:, :3] = q["top_left"], q["top_right"]
    pixels[:8, :8, :3], pixels[:8, 8:, :3] = q["bottom_left"], q["bottom_right"]
    image = bpy.data.images.new("quadrants", 16, 16, float_buffer=False)
    image.pixels = pixels.ravel()
    image.filepath_raw = str(folder / "quadrants.png")
    image.file_format = "PNG"
    image.save()
    return image


def _objects(folder: Path) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(1.3, 0.0, 0.0),
                                    rotation=(math.radians(20), math.radians(-30), 0.4))
    cube = bpy.context.active_object
    cube.name = "Cube"
    bpy.ops.object.shade_flat()
    cube.data.materials.append(_material("jade", color=(0.1, 0.5, 0.3)))
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.7, location=(-1.2, 0.0, 0.0))
    sphere = bpy.context.active_object
    sphere.name = "Ball"
    bpy.ops.object.shade_smooth()
    sphere.data.materials.append(_material("clay", color=(0.6, 0.3, 0.2)))
    bpy.ops.mesh.primitive_plane_add(size=2.0, location=(0.0, 0.0, -1.0))
    plane = bpy.context.active_object
    plane.name = "Floor"
    plane.data.materials.append(_material("tiles", image=_quadrant_image(folder)))


def export_obj(folder: Path) -> None:
    _objects(folder)
    bpy.ops.wm.obj_export(filepath=str(folder / "scene.obj"), export_materials=True,
                          path_mode="COPY")


def export_gltf(folder: Path) -> None:
    _objects(folder)
    scene = bpy.context.scene
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.0, -7.0, 3.0)
    camera.rotation_euler = (math.radians(68), 0.0, 0.0)
    camera.data.lens = 40.0
    scene.camera = camera
    scene.render.resolution_x, scene.render.resolution_y = 160, 120
    lights = {}
    for kind, location, rotation in (("SUN", (0, 0, 5), (0.3, 0.2, 0)),
                                     ("POINT", (2, -2, 3), (0, 0, 0)),
                                     ("SPOT", (-2, -2, 4), (math.radians(30), 0, -0.5))):
        light = bpy.data.objects.new(kind, bpy.data.lights.new(kind, kind))
        scene.collection.objects.link(light)
        light.location, light.rotation_euler = location, rotation
        light.data.color = (1.0, 0.9, 0.8)
        light.data.energy = 2.0
        lights[kind] = light
    lights["SPOT"].data.spot_size = math.radians(50)
    lights["SPOT"].data.spot_blend = 0.2
    bpy.ops.export_scene.gltf(filepath=str(folder / "scene.glb"), export_cameras=True,
                              export_lights=True,
                              export_import_convert_lighting_mode="COMPAT")
    # What Blender itself says of the scene, for the test to compare with.
    bpy.context.view_layer.update()
    facts = {"pixels": {}, "lights": {}}
    for name in ("Cube", "Ball", "Floor"):
        center = bpy.data.objects[name].matrix_world.translation
        x, y, _ = world_to_camera_view(scene, camera, center)
        facts["pixels"][name] = [x * 160, (1 - y) * 120]  # from the top-left corner
    for kind, light in lights.items():
        facts["lights"][kind] = {
            "location": list(light.matrix_world.translation),
            "direction": list((light.matrix_world.to_3x3() @ Vector((0, 0, -1))).normalized()),
            "color": list(light.data.color), "energy": light.data.energy,
            "spot_size": getattr(light.data, "spot_size", None),
        }
    (folder / "blender.json").write_text(json.dumps(facts))


def read_obj(path: Path) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=str(path))
    out = {}
    for material in bpy.data.materials:
        bsdf = material.node_tree.nodes.get("Principled BSDF") if material.node_tree else None
        if bsdf is None:
            continue
        entry = {"base_color": list(bsdf.inputs["Base Color"].default_value)[:3]}
        links = bsdf.inputs["Base Color"].links
        if links and links[0].from_node.type == "TEX_IMAGE":
            image = links[0].from_node.image
            w, h = image.size
            pixels = np.asarray(image.pixels[:], np.float64).reshape(h, w, 4)[::-1, :, :3]
            entry["image"] = pixels.tolist()  # rows from the top
            entry["image_float"] = bool(image.is_float)
        out[material.name] = entry
    print("JSON" + json.dumps(out))


if __name__ == "__main__":
    command, where = sys.argv[-2], Path(sys.argv[-1])
    {"obj": export_obj, "gltf": export_gltf, "read-obj": read_obj}[command](where)
