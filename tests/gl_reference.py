"""Real OpenGL fixed-function lighting, for conformance tests: a difflight scene drawn with
Mesa's OSMesa (software, a float colour buffer) through PyOpenGL, the independent reference
difflight claims to match.

`available()` says why it cannot run (OSMesa or PyOpenGL missing), or `None`. The facts this
relies on (measured with Mesa 22.3, llvmpipe): `OSMesaMakeCurrent(..., GL_FLOAT, ...)` gives a
float colour buffer; Mesa clamps `glReadPixels` of it unless `GL_CLAMP_READ_COLOR` (and the
fragment clamp) is off; PyOpenGL's `glReadPixels` reports `(W, H, 4)` for memory laid out
`(H, W, 4)`, row 0 the bottom; a directional light's `GL_POSITION` is `(-direction, 0)` and
positions are transformed by the modelview matrix when set, so it holds the view matrix then;
GL limits shininess and spot exponents to [0, 128] and has 8 lights; Mesa's specular factor
at shininess exactly 0 under an attenuated light is `(n.l)^(n.l)`, so 0 is sent as 1e-6.
"""

import dataclasses
import math
import os

import numpy as np

import difflight as dl


def _load():
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    from OpenGL import GL, arrays, osmesa  # noqa: PLC0415 (needs the platform set first)

    return GL, arrays, osmesa


def available() -> str | None:
    """`None` if OSMesa and PyOpenGL work here, else a one-line reason."""
    try:
        GL, _, osmesa = _load()
        context = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 0, None)
    except Exception as e:  # ImportError, a missing libOSMesa, ...
        return f"no OSMesa/PyOpenGL ({type(e).__name__}: {str(e).splitlines()[0][:120]})"
    if not context:
        return "OSMesaCreateContextExt failed"
    osmesa.OSMesaDestroyContext(context)
    return None


def _look_at(camera: dl.Camera) -> np.ndarray:
    right, up, forward = camera.basis()
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = right, up, -forward
    view[:3, 3] = -view[:3, :3] @ np.asarray(camera.eye, np.float64)
    return view


def _projection(camera: dl.Camera, near: float, far: float) -> np.ndarray:
    aspect = camera.width / camera.height
    p = np.zeros((4, 4))
    if camera.projection == "perspective":
        f = 1.0 / math.tan(math.radians(float(camera.fov_y_deg)) / 2.0)
        p[0, 0], p[1, 1] = f / aspect, f
        p[2, 2], p[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
        p[3, 2] = -1.0
    else:
        half = 0.5 * float(camera.ortho_height)
        p[0, 0], p[1, 1] = 1.0 / (half * aspect), 1.0 / half
        p[2, 2], p[2, 3], p[3, 3] = -2.0 / (far - near), -(far + near) / (far - near), 1.0
    return p


def _rgba(c) -> list[float]:
    return [float(x) for x in np.asarray(c)] + [1.0]


def _material(GL, face, material: dl.Material):
    GL.glMaterialfv(face, GL.GL_EMISSION, _rgba(material.emission))
    GL.glMaterialfv(face, GL.GL_AMBIENT, _rgba(material.ambient))
    GL.glMaterialfv(face, GL.GL_DIFFUSE, _rgba(material.diffuse))
    GL.glMaterialfv(face, GL.GL_SPECULAR, _rgba(material.specular))
    GL.glMaterialf(face, GL.GL_SHININESS, max(float(np.asarray(material.shininess)), 1e-6))


def _light(GL, index: int, light: dl.AbstractLight):
    gl_light = GL.GL_LIGHT0 + index
    GL.glEnable(gl_light)
    GL.glLightfv(gl_light, GL.GL_AMBIENT, _rgba(light.ambient))
    GL.glLightfv(gl_light, GL.GL_DIFFUSE, _rgba(light.diffuse))
    GL.glLightfv(gl_light, GL.GL_SPECULAR, _rgba(light.specular))
    if isinstance(light, dl.DirectionalLight):
        GL.glLightfv(gl_light, GL.GL_POSITION, [*(-np.asarray(light.direction)).tolist(), 0.0])
        return
    GL.glLightfv(gl_light, GL.GL_POSITION, [*np.asarray(light.position).tolist(), 1.0])
    a = np.asarray(light.attenuation, np.float64)
    GL.glLightf(gl_light, GL.GL_CONSTANT_ATTENUATION, a[0])
    GL.glLightf(gl_light, GL.GL_LINEAR_ATTENUATION, a[1])
    GL.glLightf(gl_light, GL.GL_QUADRATIC_ATTENUATION, a[2])
    if isinstance(light, dl.SpotLight):
        GL.glLightfv(gl_light, GL.GL_SPOT_DIRECTION, np.asarray(light.direction).tolist())
        GL.glLightf(gl_light, GL.GL_SPOT_CUTOFF, float(np.asarray(light.cutoff_deg)))
        GL.glLightf(gl_light, GL.GL_SPOT_EXPONENT, float(np.asarray(light.exponent)))


def _corners(obj) -> tuple[np.ndarray, np.ndarray]:
    """Each face's three corners and their normals, unrolled `(3F, 3)`: the vertex normals
    difflight's rasterizer uses (the object's own, trimesh's, welded across UV seams), or the
    face normal for a flat-normal object."""
    mesh = obj.mesh
    faces = np.asarray(mesh.faces)
    position = np.asarray(mesh.vertices, np.float64)[faces].reshape(-1, 3)
    if obj.normals == "flat":
        normal = np.repeat(np.asarray(mesh.face_normals, np.float64), 3, axis=0)
    elif obj.vertex_normals is not None:
        normal = np.asarray(obj.vertex_normals, np.float64)[faces].reshape(-1, 3)
        none = ~normal.any(axis=1)  # a zero row: the face normal
        normal[none] = np.repeat(np.asarray(mesh.face_normals, np.float64), 3, axis=0)[none]
    elif dl.mesh_uv(mesh) is not None:  # welded across UV seams, as difflight's
        normal = dl.welded_vertex_normals(np.asarray(mesh.vertices, np.float64),
                                          faces)[faces].reshape(-1, 3)
    else:
        normal = np.asarray(mesh.vertex_normals, np.float64)[faces].reshape(-1, 3)
    return position, normal


def _texture(GL, texture: dl.Texture) -> None:
    """Bind `texture` as GL_TEXTURE_2D in float texels (no 8-bit rounding), GL's row 0 the
    bottom (t = 0), modulating the lit colour (`GL_MODULATE`)."""
    texels = np.ascontiguousarray(np.asarray(texture.texels, np.float32)[::-1])
    h, w, _ = texels.shape
    GL.glBindTexture(GL.GL_TEXTURE_2D, GL.glGenTextures(1))
    GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
    GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_RGB32F, w, h, 0, GL.GL_RGB, GL.GL_FLOAT, texels)
    wrap = GL.GL_REPEAT if texture.wrap == "repeat" else GL.GL_CLAMP_TO_EDGE
    filter = GL.GL_LINEAR if texture.filter == "linear" else GL.GL_NEAREST
    for name, value in ((GL.GL_TEXTURE_WRAP_S, wrap), (GL.GL_TEXTURE_WRAP_T, wrap),
                        (GL.GL_TEXTURE_MIN_FILTER, filter), (GL.GL_TEXTURE_MAG_FILTER, filter)):
        GL.glTexParameteri(GL.GL_TEXTURE_2D, name, value)
    GL.glTexEnvi(GL.GL_TEXTURE_ENV, GL.GL_TEXTURE_ENV_MODE, GL.GL_MODULATE)
    GL.glEnable(GL.GL_TEXTURE_2D)


def render(scene: dl.Scene, view_index: int = 0, *, corners=None
           ) -> tuple[np.ndarray, np.ndarray]:
    """One view drawn by GL's fixed-function pipeline, into a float buffer with vertex
    clamping as the view's model says and no fragment or read clamping (what difflight's HDR
    render computes). An object whose material has a diffuse texture is drawn with it
    modulating the lit colour (`GL_MODULATE`, the material's diffuse at 1): difflight's
    textured diffuse where the material has no other colour. `corners`: per object, the
    `(positions, normals)` `(3F, 3)` of its triangles' corners in its own space and its
    `(4, 4)` model matrix, to draw instead of the scene's world-space corners (a test's own
    reading of a mesh file, placed by GL's modelview matrix: normals by its inverse
    transpose). **Returns:** `(rgb (H, W, 3), covered (H, W))`, top row first."""
    GL, arrays, osmesa = _load()
    view = scene.views[view_index]
    camera, model = view.camera, view.model
    w, h = camera.width, camera.height
    context = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 0, None)
    buffer = arrays.GLfloatArray.zeros((h, w, 4))
    assert osmesa.OSMesaMakeCurrent(context, buffer, GL.GL_FLOAT, w, h)
    try:
        GL.glViewport(0, 0, w, h)
        GL.glClampColor(GL.GL_CLAMP_VERTEX_COLOR,
                        GL.GL_TRUE if model.clamp_vertex_color else GL.GL_FALSE)
        GL.glClampColor(GL.GL_CLAMP_FRAGMENT_COLOR, GL.GL_FALSE)
        GL.glClampColor(GL.GL_CLAMP_READ_COLOR, GL.GL_FALSE)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glEnable(GL.GL_LIGHTING)
        GL.glEnable(GL.GL_NORMALIZE)
        GL.glShadeModel(GL.GL_FLAT if model.shading == "flat" else GL.GL_SMOOTH)
        GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, _rgba(model.global_ambient))
        GL.glLightModeli(GL.GL_LIGHT_MODEL_LOCAL_VIEWER, int(model.local_viewer))
        GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, int(model.two_sided))
        GL.glLightModeli(GL.GL_LIGHT_MODEL_COLOR_CONTROL, GL.GL_SEPARATE_SPECULAR_COLOR
                         if model.separate_specular else GL.GL_SINGLE_COLOR)
        if corners is None:
            corners = [(*_corners(obj), np.eye(4)) for obj in scene.objects]
        points = np.concatenate([p @ m[:3, :3].T + m[:3, 3] for p, _, m in corners])
        distance = np.linalg.norm(points - np.asarray(camera.eye), axis=1)
        near, far = max(distance.min() * 0.5, 1e-3), distance.max() * 2.0
        GL.glMatrixMode(GL.GL_PROJECTION)
        GL.glLoadMatrixd(_projection(camera, near, far).T.ravel())
        GL.glMatrixMode(GL.GL_MODELVIEW)
        GL.glLoadMatrixd(_look_at(camera).T.ravel())  # lights are set in world space
        for i, light in enumerate(view.lights):
            _light(GL, i, light)
        materials = dl.unstack_materials(scene.materials)
        GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
        GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
        for obj, (position, normal, model) in zip(scene.objects, corners):
            front = materials[scene.material_index(obj.material)]
            back = front if obj.back_material is None else materials[
                scene.material_index(obj.back_material)]
            texture = scene.textures.get(scene.material_index(obj.material), "diffuse")
            if texture is not None:
                front = dataclasses.replace(front, diffuse=np.ones(3))
                _texture(GL, texture)
                uv = np.asarray(obj.mesh.visual.uv, np.float64)[np.asarray(obj.mesh.faces)]
                GL.glEnableClientState(GL.GL_TEXTURE_COORD_ARRAY)
                GL.glTexCoordPointer(2, GL.GL_DOUBLE, 0, np.ascontiguousarray(uv.reshape(-1, 2)))
            else:
                GL.glDisable(GL.GL_TEXTURE_2D)
                GL.glDisableClientState(GL.GL_TEXTURE_COORD_ARRAY)
            _material(GL, GL.GL_FRONT, front)
            _material(GL, GL.GL_BACK, back)
            position, normal = (np.ascontiguousarray(x, np.float64) for x in (position, normal))
            GL.glVertexPointer(3, GL.GL_DOUBLE, 0, position)
            GL.glNormalPointer(GL.GL_DOUBLE, 0, normal)
            GL.glPushMatrix()
            GL.glMultMatrixd(np.asarray(model, np.float64).T.ravel())
            GL.glDrawArrays(GL.GL_TRIANGLES, 0, len(position))
            GL.glPopMatrix()
        GL.glFinish()
        pixels = np.asarray(GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_FLOAT), np.float64)
        depth = np.asarray(GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT))
    finally:
        osmesa.OSMesaDestroyContext(context)
    pixels = pixels.reshape(h, w, 4)[::-1]
    covered = depth.reshape(h, w)[::-1] < 1.0
    return pixels[..., :3], covered
