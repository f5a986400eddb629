"""Fast rasterised frames (RGB + exact geometry) with pyrender's OpenGL offscreen context.

    r = PyrenderRenderer(camera)                # options: see the class
    frame = r.render(scene, view)               # FrameImages
    r.close()

A pyrender scene (meshes, materials, lights) is built once per :class:`~datagen.scene.Scene`
(:mod:`.build`, :mod:`.lights`); per frame only the camera moves (:mod:`.projection`). One
OffscreenRenderer (one GL context) per instance, freed by ``close()``: several EGL contexts alive
in one process break EGL (eglMakeCurrent fails). The GL platform is chosen by
:func:`datagen.renderers.gl_platform.select_platform` before pyrender is imported: the renderer's
``platform`` option, else ``$PYOPENGL_PLATFORM``, else egl; the platform in use is the
``platform`` attribute.

Passes per frame (timings keys), in :mod:`.renderer`
----------------------------------------------------
* ``rgb``: the colour pass (:mod:`.shaders`), single-sample by default. Without MSAA it also
  writes every fragment's object index + 1, as an exact 24-bit colour, to a second colour
  attachment and its depth to the depth buffer: the geometry of the frame costs no pass of its own.
* ``seg``: ``object_index`` and ``depth_mm`` read back from that pass (with ``msaa=True`` or
  ``rgb=False``: from a separate single-sample pass of the geometry program,
  :data:`.shaders.GEOM_VS`, into this package's framebuffer). Single-sample, no blending, no
  dithering: every pixel is evaluated at its centre (OpenCV: pixel (u, v) = (column, row) has its
  centre at integer coordinates) and is entirely one object or the background. The 24-bit depth
  buffer only decides which surface is in front; the depth is that fragment's camera z, written
  as float32 to a third attachment (perspective-correct, so exact on a planar triangle up to
  float32 rounding, about 1e-7 relative), and for the targets' pixels the exact float64
  intersection with the triangle drawn there (named on a fourth attachment by its provoking
  vertex, :func:`.build.provoking_layout`; :mod:`.exact_depth`). pyrender's own ``RenderFlags.SEG`` path renders into
  its 4x multisampled framebuffer and linearises depth in float32; it is not used.
* ``masks``: every target alone (``full_masks``). Its crop (its convex hull's vertices projected
  with K, 1 px margin, clipped to the image; the whole image when it reaches behind the near
  plane; none when its box misses the view frustum) is packed into an atlas, and every target
  is drawn once, with the frame's projection, into a full-size viewport placed at an integer
  offset so that its crop lands on its tile, scissored to the tile; one read-back. Window
  coordinates are the full frame's plus integers, so coverage is the full frame's: the mask equals
  the target's silhouette rendered alone (tested), and it contains the target's visible pixels
  (measured: 0 exceptions in 1.0 M visible pixels of 15 IC-BIN frames; they are added anyway so
  that mask_visib is always within mask).
* ``scene``: building the pyrender scene (first frame of a scene) and the per-frame set-up.
* Shadow maps (area lights with ``shadows=True``): ``shadow_map_px``^2, orthographic over the
  dynamic objects' region + 25 %, back faces of closed meshes, 2x2 PCF; made once per scene.

Geometry conventions (verified by ``tests/test_render_pyrender.py``)
--------------------------------------------------------------------
* Pose and principal point: see :mod:`.projection` (OpenGL looks down -z; pyrender's
  ``IntrinsicsCamera`` takes the principal point in the pixel-corner convention, cx + 0.5).
* Exactness is that of the rasteriser: llvmpipe snaps vertices to 1/256 px, so a pixel whose
  centre lies within ~0.004 px of a silhouette edge can go either way.
* Depth: the raw 24-bit depth integers, linearised in float64: z = 2 f n / (f + n - ndc (f - n)).
  znear / zfar are chosen per frame: znear = 0.95 x the nearest point of any object's bounding
  box inside the view frustum (exact: box corners inside, box edges through the frustum's side
  planes, frustum edges through the box), at least ``znear_min_mm``; zfar just beyond the
  farthest box corner. Measured against exact planes at 650-3600 mm: max error 6e-4 mm, relative
  3e-7 (a fixed 10 mm znear: 4e-3 mm at 1 m, relative 3e-5 at 3.6 m). ``last_clip_mm`` holds the
  frame's (znear, zfar).
* Back faces: culled only for closed meshes wound outwards (:mod:`.build`).

Colour: pyrender's scene objects carry it (``MetallicRoughnessMaterial``, ``PointLight``,
``SpotLight``, ``DirectionalLight``, texture uploads; :mod:`.build`, :mod:`.lights`); the shading
program is :mod:`.shaders`' (pyrender's metallic-roughness BRDF, compactly). Output: the exact
sRGB curve, clipped (Blender's "Standard" view transform).

Caching and memory: model meshes are cached across scenes (:mod:`.build`); the pyrender scene of
one Scene is rebuilt when the scene or anything in it (objects, poses, materials, lights,
background) changes; GL buffers of meshes and textures the new scene does not use are freed on
its first frame, so memory stays flat over many scenes.
"""
from datagen.renderers.color import linear_to_srgb, srgb_to_linear
from datagen.renderers.gl_platform import OSMESA_MIN_PYOPENGL, OSMESA_PYOPENGL_DIR, PLATFORMS, select_platform
from datagen.renderers.pyrender.build import crease_normals
from datagen.renderers.pyrender.lights import MAX_DIR, MAX_POINT, MAX_SPOT, MM2_PER_M2
from datagen.renderers.pyrender.projection import GL_FROM_CV, camera_pose_gl, gl_projection
from datagen.renderers.pyrender.renderer import ATLAS_MAX_HEIGHT, PyrenderRenderer

# What ``datagen.render_pyrender`` (this package's old name) offered.
__all__ = ["PyrenderRenderer", "camera_pose_gl", "gl_projection", "GL_FROM_CV", "crease_normals",
           "srgb_to_linear", "linear_to_srgb", "select_platform", "PLATFORMS", "OSMESA_PYOPENGL_DIR",
           "OSMESA_MIN_PYOPENGL", "MM2_PER_M2", "ATLAS_MAX_HEIGHT", "MAX_POINT", "MAX_SPOT", "MAX_DIR"]
