"""The Blender (Cycles) renderer: camera mapping and pixel alignment of the RGB with OpenCV pixel
centres, colours, geometry (delegated to pyrender), a sampled IC-BIN scene end to end, and its
Blender state (scene switches free their datablocks, an outside reset is survived).

Tiny images and few samples: the whole file takes seconds of Cycles time on a shared CPU.

``bpy`` is imported when this file is collected, i.e. before any test runs: pymeshlab (used by
dltpose.datasets.builtin_models and test_symmetry) bundles an older Embree, and once it is loaded
``import bpy`` fails with "undefined symbol: rtcGetSceneTraversable"; loaded the other way round
both work."""
from __future__ import annotations

import bpy  # noqa: F401  (at collection: pymeshlab, when loaded first, breaks `import bpy`; see below)
import numpy as np
import pytest
import trimesh

from datagen.renderers.blender import BlenderRenderer, blender_camera_matrix, blender_camera_params
from datagen.renderers.color import linear_to_srgb, srgb_to_linear
from datagen.scene import CameraView, Light, Material, Scene, SceneObject
from datagen.scene.sample import box_mesh, look_at, sample_scene, sample_views
from dltpose.bop.camera import CameraIntrinsics
from dltpose.bop.ply import Mesh

EMISSIVE = Material(base_color=(0.0, 0.0, 0.0), roughness=1.0, specular=0.0, emission=(1.0, 1.0, 1.0),
                    emission_strength=1.0)
IDENTITY_VIEW = CameraView(np.eye(3), np.zeros(3))      # camera frame = world frame


def pose(t, R=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def sphere_mesh(radius_mm: float, subdivisions: int = 5) -> Mesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius_mm)
    return Mesh(np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64))


def one_object_scene(cam, obj: SceneObject, background=(0.0, 0.0, 0.0), lights=()) -> Scene:
    return Scene("test", 0, 0, cam, [obj], list(lights), background=background)


def pixel_rays(cam: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions (z = 1) through the OpenCV pixel centres."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)


def sphere_silhouette(cam: CameraIntrinsics, centre_cam_mm: np.ndarray, radius_mm: float) -> np.ndarray:
    """Exact silhouette of a sphere: the pixel-centre rays that hit it."""
    d = pixel_rays(cam)
    c = np.asarray(centre_cam_mm, dtype=np.float64)
    a = (d * d).sum(-1)
    b = d @ c
    return b * b - a * (c @ c - radius_mm ** 2) > 0


def linear_red(rgb: np.ndarray) -> np.ndarray:
    return srgb_to_linear(rgb[..., 0] / 255.0)


@pytest.fixture(scope="module")
def cam():
    # fx != fy and a principal point well off the image centre, at 96 x 72.
    return CameraIntrinsics.from_params(112.0, 96.0, 41.3, 38.6, 96, 72)


@pytest.fixture(scope="module")
def renderer(cam):
    r = BlenderRenderer(cam, samples=16)
    yield r
    r.close()


def test_camera_parameters_follow_the_derivation(cam):
    p = blender_camera_params(cam)
    assert p["lens"] == pytest.approx(cam.fx * p["sensor_width"] / cam.width)
    assert p["pixel_aspect_y"] / p["pixel_aspect_x"] == pytest.approx(cam.fx / cam.fy)
    assert min(p["pixel_aspect_x"], p["pixel_aspect_y"]) == 1.0
    # A centred principal point (cx = (W - 1) / 2 in OpenCV's convention) needs no shift.
    centred = CameraIntrinsics.from_params(100.0, 100.0, 47.5, 35.5, 96, 72)
    q = blender_camera_params(centred)
    assert q["shift_x"] == pytest.approx(0.0, abs=1e-12) and q["shift_y"] == pytest.approx(0.0, abs=1e-12)
    # The Blender camera looks down its local -z: that axis is the OpenCV optical axis (+z).
    view = look_at(np.array([300.0, -200.0, 400.0]), np.zeros(3), 0.3)
    M = blender_camera_matrix(view)
    assert np.allclose(M[:3, :3] @ [0, 0, -1], view.R_w2c[2])
    assert np.allclose(M[:3, :3] @ [0, -1, 0], view.R_w2c[1])       # OpenCV y (down) = Blender -y
    assert np.allclose(M[:3, 3] * 1000.0, view.center_mm)


def test_rgb_silhouette_is_aligned_with_opencv_pixel_centres(renderer, cam):
    """A bright sphere on black: the Cycles image thresholded at half the object's radiance is
    the exact pixel-centre silhouette up to a few boundary pixels, and their centroids agree."""
    radius = 30.0
    for centre in (np.array([14.0, -9.0, 420.0]), np.array([-31.0, 22.0, 520.0])):
        scene = one_object_scene(cam, SceneObject("ball", "target", pose(centre), EMISSIVE, obj_id=1,
                                                  mesh=sphere_mesh(radius)))
        rgb, timings = renderer.render_rgb(scene, IDENTITY_VIEW)
        assert rgb.shape == (cam.height, cam.width, 3) and rgb.dtype == np.uint8
        assert {"build", "rgb"} <= set(timings)
        exact = sphere_silhouette(cam, centre, radius)
        sil = linear_red(rgb) > 0.5
        iou = (sil & exact).sum() / (sil | exact).sum()
        assert iou > 0.97, iou
        v, u = np.nonzero(exact)
        vs, us = np.nonzero(sil)
        assert abs(us.mean() - u.mean()) < 0.1 and abs(vs.mean() - v.mean()) < 0.1, \
            (us.mean() - u.mean(), vs.mean() - v.mean())


def test_rgb_edges_are_at_the_projected_positions_to_a_twentieth_of_a_pixel(cam):
    """A face-on emissive rectangle: per row (column), the radiance-weighted centre and the
    summed coverage give its edges' mean position to sub-pixel precision (the pixel filter is
    symmetric about the ray through the pixel centre); an error of the pixel-centre convention
    would show as 0.5 px, a wrong principal point or aspect as more."""
    r = BlenderRenderer(cam, samples=64)
    try:
        ext, c = np.array([150.0, 110.0, 2.0]), np.array([13.0, -9.0, 500.0])
        scene = one_object_scene(cam, SceneObject("card", "target", pose(c), EMISSIVE, obj_id=1, mesh=box_mesh(ext)))
        lin = linear_red(r.render_rgb(scene, IDENTITY_VIEW)[0])
    finally:
        r.close()
    z = c[2] - ext[2] / 2
    u0, u1 = cam.cx + cam.fx * (c[0] - ext[0] / 2) / z, cam.cx + cam.fx * (c[0] + ext[0] / 2) / z
    v0, v1 = cam.cy + cam.fy * (c[1] - ext[1] / 2) / z, cam.cy + cam.fy * (c[1] + ext[1] / 2) / z
    rows = lin[int(np.ceil(v0)) + 2:int(v1) - 1]
    cols = lin[:, int(np.ceil(u0)) + 2:int(u1) - 1]
    u_centre = ((rows * np.arange(cam.width)).sum(1) / rows.sum(1)).mean()
    v_centre = ((cols * np.arange(cam.height)[:, None]).sum(0) / cols.sum(0)).mean()
    assert u_centre == pytest.approx((u0 + u1) / 2, abs=0.05)
    assert v_centre == pytest.approx((v0 + v1) / 2, abs=0.05)
    assert rows.sum(1).mean() == pytest.approx(u1 - u0, abs=0.1)
    assert cols.sum(0).mean() == pytest.approx(v1 - v0, abs=0.1)


def test_base_colour_is_srgb_and_comes_out_right(renderer, cam):
    """A convex Lambertian ball under a uniform world of linear radiance L reflects albedo * L
    everywhere, so its pixels are srgb(linear(base_color) * L) and the background srgb(L)."""
    L, base = 0.6, (0.8, 0.45, 0.2)
    mat = Material(base_color=base, roughness=1.0, specular=0.0)
    centre = np.array([0.0, 0.0, 450.0])
    scene = one_object_scene(cam, SceneObject("ball", "target", pose(centre), mat, obj_id=1, mesh=sphere_mesh(60.0)),
                             background=(L, L, L))
    rgb = renderer.render_rgb(scene, IDENTITY_VIEW)[0].astype(np.float64)
    exact = sphere_silhouette(cam, centre, 60.0)
    inner = exact & ~np.roll(exact, 2, 0) | exact & ~np.roll(exact, -2, 0) | exact & ~np.roll(exact, 2, 1) \
        | exact & ~np.roll(exact, -2, 1)
    inside = exact & ~inner
    expected = 255 * linear_to_srgb(srgb_to_linear(base) * L)
    got = np.median(rgb[inside], axis=0)
    assert np.all(np.abs(got - expected) < 10), (got, expected)
    assert np.all(np.abs(np.median(rgb[~exact], axis=0) - 255 * linear_to_srgb(L)) < 2)


def test_vertex_colours_replace_the_base_colour(renderer, cam):
    L, vc = 0.8, (40, 170, 90)
    ball = sphere_mesh(60.0, 4)
    ball.colors = np.tile(np.array(vc, dtype=np.uint8), (len(ball.vertices), 1))
    mat = Material(base_color=(0.9, 0.1, 0.1), roughness=1.0, specular=0.0, use_vertex_colors=True)
    centre = np.array([0.0, 0.0, 450.0])
    scene = one_object_scene(cam, SceneObject("ball", "target", pose(centre), mat, obj_id=1, mesh=ball),
                             background=(L, L, L))
    rgb = renderer.render_rgb(scene, IDENTITY_VIEW)[0].astype(np.float64)
    inside = sphere_silhouette(cam, centre, 50.0)
    expected = 255 * linear_to_srgb(srgb_to_linear(np.array(vc) / 255.0) * L)
    assert np.all(np.abs(np.median(rgb[inside], axis=0) - expected) < 10)


def test_unlit_vertex_colours_come_out_as_they_are(renderer, cam):
    """An unlit material (the colour-coded rung's targets) shows its vertex colour unshaded: in a
    dark world with one point light the ball's pixels are the vertex colour's sRGB on its lit and
    its unlit side alike."""
    vc = (40, 170, 90)
    ball = sphere_mesh(60.0, 4)
    ball.colors = np.tile(np.array(vc, dtype=np.uint8), (len(ball.vertices), 1))
    mat = Material(base_color=(0.9, 0.1, 0.1), roughness=1.0, specular=0.0, use_vertex_colors=True, unlit=True)
    centre = np.array([0.0, 0.0, 450.0])
    lights = [Light("point", (300.0, 0.0, 300.0), 50.0)]
    scene = one_object_scene(cam, SceneObject("ball", "target", pose(centre), mat, obj_id=1, mesh=ball),
                             background=(0.0, 0.0, 0.0), lights=lights)
    rgb = renderer.render_rgb(scene, IDENTITY_VIEW)[0].astype(np.float64)
    inside = sphere_silhouette(cam, centre, 50.0)
    assert inside.sum() > 200
    assert np.abs(rgb[inside] - np.array(vc)).max() <= 2


def test_texture_is_box_mapped_at_world_position_over_texture_mm(renderer, cam):
    """A noise-textured floor seen from above at an angle: each pixel shows the texel that the
    box projection puts at its pixel centre's world point (on a face up: u = 1 - y / texture_mm,
    v = x / texture_mm; image row 0 at v = 1, repeated), as the pyrender renderer maps it."""
    from datagen.scene import TextureSpec
    from datagen.scene.textures import make_texture

    spec = TextureSpec("noise", ((0.9, 0.9, 0.9), (0.05, 0.05, 0.05)), scale=3.0, seed=4, size=128)
    tex_mm = 300.0
    floor = SceneObject("floor", "static", pose([0.0, 0.0, -5.0]),
                        Material(texture=spec, texture_mm=tex_mm, roughness=1.0, specular=0.0),
                        mesh=box_mesh((800.0, 800.0, 10.0)))
    view = look_at(np.array([60.0, -80.0, 600.0]), np.array([30.0, 20.0, 0.0]), 0.4)
    got = renderer.render_rgb(one_object_scene(cam, floor, background=(1.0, 1.0, 1.0)), view)[0].mean(-1)
    d = pixel_rays(cam) @ view.R_w2c                     # world directions of the pixel rays
    C = view.center_mm
    X = C + (-C[2] / d[..., 2])[..., None] * d            # hits on z = 0
    tex = make_texture(spec).astype(np.float64).mean(-1)
    n = tex.shape[0]
    col = np.floor(((1 - X[..., 1] / tex_mm) % 1) * n).astype(int) % n
    row = np.floor(((1 - X[..., 0] / tex_mm) % 1) * n).astype(int) % n
    assert np.corrcoef(tex[row, col].ravel(), got.ravel())[0, 1] > 0.95


def test_area_light_faces_down_and_lights_what_is_below(renderer, cam):
    floor = SceneObject("floor", "static", pose([0.0, 0.0, -5.0]), Material(base_color=(0.7, 0.7, 0.7), roughness=1.0),
                        mesh=box_mesh((2000.0, 2000.0, 10.0)))
    view = look_at(np.array([0.0, -300.0, 600.0]), np.zeros(3))
    above = one_object_scene(cam, floor, lights=[Light("area", (0.0, 0.0, 1000.0), 200.0, size_mm=500.0)])
    lit = renderer.render_rgb(above, view)[0]
    below = one_object_scene(cam, floor, lights=[Light("area", (0.0, 0.0, -1000.0), 200.0, size_mm=500.0)])
    dark = renderer.render_rgb(below, view)[0]
    point = one_object_scene(cam, floor, lights=[Light("point", (0.0, 0.0, 800.0), 100.0)])
    spot = renderer.render_rgb(point, view)[0]
    assert lit.mean() > 40 and dark.max() < 3 and spot.mean() > 20


def test_rendering_is_deterministic(renderer, cam):
    scene = one_object_scene(cam, SceneObject("ball", "target", pose([5.0, 5.0, 400.0]),
                                              Material(base_color=(0.5, 0.6, 0.7)), obj_id=1,
                                              mesh=sphere_mesh(40.0, 3)),
                             lights=[Light("point", (100.0, -100.0, 0.0), 20.0)], background=(0.1, 0.1, 0.1))
    a = renderer.render_rgb(scene, IDENTITY_VIEW)[0]
    b = renderer.render_rgb(scene, IDENTITY_VIEW)[0]
    assert np.array_equal(a, b)


def test_scene_switches_free_their_datablocks_and_outside_resets_are_survived(renderer, cam):
    def counts():
        return (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.materials), len(bpy.data.images),
                len(bpy.data.lights))

    def scene_k(k):
        objs = [SceneObject(f"o{i}", "distractor", pose([20.0 * i - 40, 0.0, 500.0]),
                            Material(base_color=(0.1 * i, 0.5, 0.5)), mesh=sphere_mesh(8.0, 2)) for i in range(5)]
        return Scene("test", k, 0, cam, objs, [Light("point", (0.0, 0.0, 0.0), 10.0)], background=(0.2, 0.2, 0.2))

    renderer.render_rgb(scene_k(0), IDENTITY_VIEW)
    first = counts()
    for k in range(1, 4):
        renderer.render_rgb(scene_k(k), IDENTITY_VIEW)
        assert counts() == first
    # Someone (another module in the process) wipes Blender: the next frame rebuilds everything.
    scene = scene_k(9)
    ref = renderer.render_rgb(scene, IDENTITY_VIEW)[0]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    again, timings = renderer.render_rgb(scene, IDENTITY_VIEW)
    assert timings["build"] > 0 and np.array_equal(ref, again)
    # ... and so does removing only some of its objects.
    for o in list(bpy.data.objects)[:2]:
        bpy.data.objects.remove(o, do_unlink=True)
    assert np.array_equal(renderer.render_rgb(scene, IDENTITY_VIEW)[0], ref)


def _pyrender():
    try:
        from datagen.renderers.pyrender import PyrenderRenderer
    except ImportError as e:            # the pyrender renderer or its OpenGL is missing
        pytest.fail(f"datagen.renderers.pyrender is required for the Blender renderer's geometry: {e}")
    return PyrenderRenderer


@pytest.fixture(scope="module")
def icbin_frame():
    """A sampled IC-BIN scene (drop poses, the textured bin), camera scaled to 160 x 120."""
    from datagen.job import scaled_camera
    from dltpose.datasets import open_dataset

    source = open_dataset("icbin")
    cam = scaled_camera(source.preset.camera, 0.25)
    scene = sample_scene(source, 3, 7)
    scene.camera = cam
    recipe = source.preset.recipe
    view = sample_views(scene, 1, 7, recipe.camera_radius_m, recipe.camera_elevation_deg)[0]
    r = BlenderRenderer(cam, samples=4)
    try:
        frame = r.render(scene, view)
    finally:
        r.close()
    return cam, scene, view, frame


def test_icbin_scene_end_to_end(icbin_frame):
    cam, scene, view, frame = icbin_frame
    H, W = cam.height, cam.width
    assert frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth_mm.shape == (H, W) and frame.depth_mm.dtype == np.float32
    assert frame.object_index.shape == (H, W) and frame.object_index.dtype == np.int32
    assert len(frame.full_masks) == len(scene.targets)
    assert {"build", "rgb", "geometry", "total"} <= set(frame.timings)
    idx = frame.object_index
    assert idx.max() <= len(scene.objects) and (idx > 0).mean() > 0.3
    # The bin is textured: its pixels vary in colour much more than Cycles' noise would make them.
    bin_ids = [k + 1 for k, o in enumerate(scene.objects) if o.role == "static"]
    on_bin = np.isin(idx, bin_ids)
    assert on_bin.sum() > 200
    assert frame.rgb[on_bin].std(axis=0).max() > 10
    # Targets are grey and lit: brighter than the dark world where nothing is hit.
    on_target = (idx > 0) & (idx <= len(scene.targets))
    assert frame.rgb[on_target].mean() > frame.rgb[idx == 0].mean() + 20 if (idx == 0).any() else True


def test_geometry_is_the_pyrender_renderers(icbin_frame):
    """Geometry comes from datagen.renderers.pyrender: identical arrays, so both renderers write the
    same ground truth; and the Cycles RGB agrees with it (targets' silhouettes in the image)."""
    cam, scene, view, frame = icbin_frame
    ref = _pyrender()(cam)
    try:
        g = ref.render(scene, view)
    finally:
        ref.close()
    assert np.array_equal(frame.depth_mm, g.depth_mm)
    assert np.array_equal(frame.object_index, g.object_index)
    assert len(frame.full_masks) == len(g.full_masks)
    assert all(np.array_equal(a, b) for a, b in zip(frame.full_masks, g.full_masks))


def test_geometry_and_rgb_agree_on_an_emissive_object(cam):
    """The geometry's object mask and the Cycles silhouette of the same emissive ball coincide
    (both at the OpenCV pixel centres), and its depth is the sphere's."""
    centre, radius = np.array([-12.0, 7.0, 450.0]), 35.0
    scene = one_object_scene(cam, SceneObject("ball", "target", pose(centre), EMISSIVE, obj_id=1,
                                              mesh=sphere_mesh(radius)))
    r = BlenderRenderer(cam, samples=16)
    try:
        frame = r.render(scene, IDENTITY_VIEW)
    finally:
        r.close()
    geo = frame.object_index == 1
    assert np.array_equal(geo, frame.full_masks[0])
    sil = linear_red(frame.rgb) > 0.5
    assert (sil & geo).sum() / (sil | geo).sum() > 0.97
    exact = sphere_silhouette(cam, centre, radius)
    assert (geo != exact).sum() <= 0.05 * exact.sum()
    d = pixel_rays(cam)[geo]
    t = (d @ centre - np.sqrt((d @ centre) ** 2 - (d * d).sum(-1) * (centre @ centre - radius ** 2))) / (d * d).sum(-1)
    assert np.median(np.abs(frame.depth_mm[geo] - t)) < 0.5     # the icosphere's facets: < 0.5 mm


def test_named_cycles_settings_reach_cycles(cam):
    """``datagen.render --cycles fast`` (and its overrides) set Cycles' samples and denoiser."""
    from datagen.render import cycles_options
    from datagen.renderers.blender import CYCLES_SETTINGS

    assert cycles_options("default", None, None) == {"samples": 16, "denoise": None, "max_bounces": 4}
    fast = cycles_options("fast", None, None)
    assert fast == CYCLES_SETTINGS["fast"] and fast["samples"] < 16 and fast["denoise"] == "accurate"
    assert cycles_options("fast", 2, "none") == {"samples": 2, "denoise": None, "max_bounces": 4}
    with BlenderRenderer(cam, device="cpu", **fast) as r:
        cy = r._root().cycles
        assert (cy.samples, cy.use_denoising, cy.denoiser, cy.denoising_prefilter, cy.max_bounces) == \
            (4, True, "OPENIMAGEDENOISE", "ACCURATE", 4)
        assert cy.use_light_tree and not cy.use_adaptive_sampling
