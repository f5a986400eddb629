"""The pyrender renderer: geometry exact at OpenCV pixel centres (depth, object index, full masks),
the principal-point and pose conventions, RGB basics and a whole IC-BIN frame."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from datagen.renderers.color import linear_to_srgb
from datagen.renderers.pyrender import PyrenderRenderer, camera_pose_gl
from datagen.scene import CameraView, Light, Material, Scene, SceneObject, TextureSpec
from datagen.scene.sample import box_mesh, look_at, sample_scene, sample_views
from dltpose.bop.camera import CameraIntrinsics
from dltpose.bop.models import load_model
from dltpose.bop.ply import Mesh
from dltpose.datasets import open_dataset

# A small camera with a non-centred, fractional principal point and fx != fy: a half-pixel error
# in the principal-point convention moves every silhouette and, on a tilted plane, every depth.
CAM = CameraIntrinsics.from_params(210.0, 190.0, 71.3, 66.8, 160, 120)
GREY = Material(base_color=(0.6, 0.6, 0.6), roughness=0.7)

_STATE: dict = {}


def renderer(camera: CameraIntrinsics = CAM, **options) -> PyrenderRenderer:
    """One renderer (one GL context) alive at a time, re-made when the camera or options change."""
    key = (camera.width, camera.height, tuple(camera.K.ravel()), tuple(sorted(options.items())))
    if _STATE.get("key") != key:
        close_renderer()
        _STATE["r"], _STATE["key"] = PyrenderRenderer(camera, **options), key
    return _STATE["r"]


def close_renderer() -> None:
    if _STATE.get("r") is not None:
        _STATE.pop("r").close()
        _STATE.pop("key", None)


@pytest.fixture(scope="module", autouse=True)
def _close_at_end():
    yield
    close_renderer()


def pose(R=None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot(axis, deg) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.radians(deg), axis)[:3, :3]


def scene_of(objects, lights=(), background=(0.05, 0.05, 0.05), camera=CAM) -> Scene:
    return Scene("test", 0, 0, camera, list(objects), list(lights), background=background)


def pixel_rays(cam: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) OpenCV camera-frame rays through the pixel centres (integer u, v), z = 1."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)


def slab(rays_c: np.ndarray, T_m2c: np.ndarray, half: np.ndarray):
    """Ray (from the camera centre, z = 1) against a box [-half, half] in its model frame:
    (hit, entry depth z)."""
    R, t = T_m2c[:3, :3], T_m2c[:3, 3]
    o = -R.T @ t
    d = rays_c @ R                                        # R^T d for each ray
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    return (tmax >= tmin) & (tmax > 0), tmin


def backproject(depth: np.ndarray, mask: np.ndarray, cam: CameraIntrinsics) -> np.ndarray:
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=1)


# --- conventions ---------------------------------------------------------------------------------

def test_opengl_camera_pose_is_the_opencv_view_flipped():
    view = look_at(np.array([300.0, -200.0, 500.0]), np.array([10.0, 20.0, 0.0]), 0.7)
    P = camera_pose_gl(view)
    assert np.allclose(P, np.linalg.inv(view.T_w2c) @ np.diag([1.0, -1.0, -1.0, 1.0]))
    x_w = np.array([40.0, -30.0, 12.0, 1.0])
    x_cv = view.T_w2c @ x_w
    assert np.allclose(np.linalg.inv(P) @ x_w, x_cv * np.array([1, -1, -1, 1]))


# --- depth -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("centre, target, inplane", [
    ((0.0, 0.0, 500.0), (0.0, 0.0, 0.0), 0.0),               # fronto-parallel at 500 mm
    ((150.0, -80.0, 700.0), (40.0, 60.0, 0.0), 0.4),         # tilted, off-centre
    ((-420.0, 300.0, 850.0), (30.0, -20.0, 0.0), -1.1),      # steep, ~1000 mm away
])
def test_depth_of_a_plane_is_exact_at_every_pixel_centre(centre, target, inplane):
    floor = SceneObject("floor", "static", pose(t=(0, 0, -5.0)), GREY, mesh=box_mesh((4000, 4000, 10)))
    view = look_at(np.array(centre), np.array(target), inplane)
    f = renderer().render(scene_of([floor]), view)
    # Analytic: the plane z_world = 0 in camera coordinates, n_c . X = c, X = z * ray.
    n_c = view.R_w2c @ np.array([0.0, 0.0, 1.0])
    c = n_c @ view.t_w2c_mm
    rays = pixel_rays(CAM)
    z = c / (rays @ n_c)
    assert f.depth_mm.dtype == np.float32 and f.depth_mm.shape == (CAM.height, CAM.width)
    assert np.all(f.object_index == 1)
    err = np.abs(f.depth_mm.astype(np.float64) - z)
    assert z.min() > 400 and z.max() < 1700
    assert err.max() < 0.01, f"max depth error {err.max():.4g} mm (relative {np.max(err / z):.3g})"


def test_fixed_near_plane_is_still_within_tolerance():
    floor = SceneObject("floor", "static", pose(t=(0, 0, -5.0)), GREY, mesh=box_mesh((4000, 4000, 10)))
    view = look_at(np.array([150.0, -80.0, 700.0]), np.array([40.0, 60.0, 0.0]), 0.4)
    r = renderer(znear_mm=10.0)
    f = r.render(scene_of([floor]), view)
    assert r.last_clip_mm[0] == 10.0
    n_c = view.R_w2c @ np.array([0.0, 0.0, 1.0])
    z = (n_c @ view.t_w2c_mm) / (pixel_rays(CAM) @ n_c)
    assert np.max(np.abs(f.depth_mm - z) / z) < 1e-4


# --- silhouettes -----------------------------------------------------------------------------------

def test_box_silhouette_and_depth_are_exact_at_pixel_centres():
    half = np.array([45.0, 30.0, 20.0])
    T = pose(rot([1, 2, 0.5], 37.0), (12.0, -9.0, 0.0))
    box = SceneObject("box", "target", T, GREY, obj_id=1, mesh=box_mesh(2 * half))
    view = look_at(np.array([60.0, -110.0, 380.0]), np.array([0.0, 0.0, 0.0]), 0.25)
    f = renderer().render(scene_of([box]), view)
    T_m2c = view.T_w2c @ T
    rays = pixel_rays(CAM)
    hit, z = slab(rays, T_m2c, half)
    # Pixels whose centre ray passes within 1/200 px of the silhouette are ambiguous: rasterisers
    # snap vertices to a sub-pixel grid (llvmpipe: 1/256 px).
    amb = np.zeros_like(hit)
    e = 5e-3
    for du, dv in ((e, 0), (-e, 0), (0, e), (0, -e), (e, e), (-e, -e), (e, -e), (-e, e)):
        h2, _ = slab(rays + np.array([du / CAM.fx, dv / CAM.fy, 0.0]), T_m2c, half)
        amb |= h2 != hit
    seen = f.object_index == 1
    assert hit.sum() > 1500 and amb.sum() < 40
    assert np.count_nonzero((seen != hit) & ~amb) == 0
    assert np.array_equal(f.full_masks[0] & ~amb, hit & ~amb)
    assert np.all(f.depth_mm[~seen] == 0)
    good = hit & ~amb
    assert np.abs(f.depth_mm[good] - z[good]).max() < 0.01


def test_object_index_and_depth_lie_on_each_objects_own_surface():
    src = open_dataset("icbin")
    cup, carton = src.model_path(1), src.model_path(2)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    objects = [
        SceneObject("cup", "target", pose(rot([1, 0, 0], 70), (-40.0, 10.0, 60.0)), GREY, obj_id=1, mesh_path=cup),
        SceneObject("carton", "target", pose(rot([0, 1, 1], 50), (45.0, -5.0, 70.0)), GREY, obj_id=2,
                    mesh_path=carton),
        SceneObject("cup2", "target", pose(rot([0, 1, 0], 90), (10.0, 60.0, 40.0)), GREY, obj_id=1, mesh_path=cup),
        SceneObject("ball", "distractor", pose(t=(5.0, -60.0, 30.0)), GREY,
                    mesh=Mesh(np.asarray(sphere.vertices), np.asarray(sphere.faces))),
        SceneObject("floor", "static", pose(t=(0, 0, -5.0)), GREY, mesh=box_mesh((1500, 1500, 10))),
    ]
    view = look_at(np.array([30.0, -250.0, 420.0]), np.array([0.0, 0.0, 40.0]), 0.1)
    sc = scene_of(objects)
    f = renderer().render(sc, view)
    meshes = [load_model(cup), load_model(carton), load_model(cup), objects[3].mesh, objects[4].mesh]
    rng = np.random.default_rng(0)
    T_c2w = np.linalg.inv(view.T_w2c)
    for k, (obj, m) in enumerate(zip(objects, meshes)):
        mask = f.object_index == k + 1
        assert mask.sum() > 100, f"{obj.name} not visible"
        pts = backproject(f.depth_mm, mask, CAM)
        pts = pts[rng.choice(len(pts), min(len(pts), 200), replace=False)]
        pw = pts @ T_c2w[:3, :3].T + T_c2w[:3, 3]
        Tm = np.linalg.inv(obj.pose)
        pm = pw @ Tm[:3, :3].T + Tm[:3, 3]
        _, dist, _ = trimesh.proximity.closest_point_naive(trimesh.Trimesh(m.vertices, m.faces, process=False), pm)
        assert dist.max() < 0.05, f"{obj.name}: points up to {dist.max():.3g} mm off its surface"
    assert f.object_index.max() == len(objects)


def test_provoking_layout_gives_every_triangle_a_vertex_of_its_own():
    from datagen.renderers.pyrender.build import provoking_layout
    # A tetrahedron: 4 triangles over 4 vertices. Triangle 0 takes vertex 0 (a first use), 1
    # takes vertex 3, 2 and 3 use only vertices seen before and get copies of their last corner.
    F = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    src, G, tri_of = provoking_layout(F, 4)
    assert src.tolist() == [0, 1, 2, 3, 2, 0]
    assert G.tolist() == [[1, 2, 0], [1, 0, 3], [1, 3, 4], [2, 3, 5]]
    assert tri_of.tolist() == [0, 4, 4, 1, 2, 3]          # 4 (the row count): provoking for no one
    # Same triangles (corners of src), same rows, same winding (a cyclic rotation of each row).
    for f, g in zip(F, src[G]):
        assert any(np.array_equal(np.roll(f, -k), g) for k in range(3))
    assert len(np.unique(G[:, 2])) == len(G)


def test_target_depth_is_the_float64_intersection_with_its_mesh():
    """The targets' depth is the ray's intersection with the triangle each pixel sees (exact
    depth, by the triangle the geometry pass names): equal to an independent float64 ray cast to
    within float32 rounding, where interpolating the depth is off by about 1e-4 mm."""
    src = open_dataset("icbin")
    m = load_model(src.model_path(1))
    T = pose(rot([1, 0.3, 0.2], 65), (5.0, -3.0, 420.0))
    cup = SceneObject("cup", "target", T, GREY, obj_id=1, mesh_path=src.model_path(1))
    f = renderer().render(scene_of([cup]), CameraView(np.eye(3), np.zeros(3)))
    v, u = np.nonzero(f.object_index == 1)
    assert len(v) > 1500
    pick = np.random.default_rng(3).choice(len(v), 400, replace=False)
    v, u = v[pick], u[pick]
    d = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(len(u))], 1)
    # Moller-Trumbore against every triangle, in the camera frame, float64.
    W = np.asarray(m.vertices, np.float64) @ T[:3, :3].T + T[:3, 3]
    a, b, c = (W[np.asarray(m.faces)[:, i]] for i in range(3))
    e1, e2 = b - a, c - a
    p = np.cross(d[:, None, :], e2[None])
    det = np.einsum("tk,ptk->pt", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_ = -a[None]
        bu = np.einsum("ptk,ptk->pt", np.broadcast_to(s_, p.shape), p) / det
        q = np.cross(np.broadcast_to(s_, p.shape), e1[None])
        bv = np.einsum("pk,ptk->pt", d, q) / det
        z = np.einsum("tk,ptk->pt", e2, q) / det          # ray parameter = camera z (d_z = 1)
    hit = (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (z > 0)
    z_true = np.where(hit, z, np.inf).min(1)
    got = f.depth_mm[v, u].astype(np.float64)
    ulp = np.spacing(np.float32(z_true)).astype(np.float64)
    # A pixel centre within the rasteriser's snapping (1/256 px) of an edge may be given the
    # triangle beside it: its plane then meets the ray a hair away.
    assert np.mean(np.abs(got - z_true) <= ulp) >= 0.99
    assert np.abs(got - z_true).max() < 0.01


# --- full masks -------------------------------------------------------------------------------------

def test_full_masks_are_unoccluded_silhouettes_equal_to_rendering_alone():
    half = np.array([30.0, 20.0, 15.0])
    objects = [
        SceneObject("front", "target", pose(rot([0, 0, 1], 20), (0.0, 0.0, 120.0)), GREY, obj_id=1,
                    mesh=box_mesh(2 * half)),
        SceneObject("back", "target", pose(rot([1, 1, 0], 30), (25.0, 10.0, 40.0)), GREY, obj_id=1,
                    mesh=box_mesh(2 * half)),
        SceneObject("border", "target", pose(rot([0, 1, 0], 15), (170.0, 40.0, 30.0)), GREY, obj_id=1,
                    mesh=box_mesh((120, 60, 40))),           # crosses the image border
        SceneObject("small", "target", pose(t=(-90.0, -60.0, 20.0)), GREY, obj_id=1, mesh=box_mesh((20, 20, 20))),
        SceneObject("gone", "target", pose(t=(3000.0, 0.0, 0.0)), GREY, obj_id=1, mesh=box_mesh((20, 20, 20))),
        SceneObject("wall", "distractor", pose(t=(-60.0, 0.0, 150.0)), GREY, mesh=box_mesh((40, 200, 10))),
        SceneObject("floor", "static", pose(t=(0, 0, -5.0)), GREY, mesh=box_mesh((1500, 1500, 10))),
    ]
    view = look_at(np.array([0.0, -60.0, 420.0]), np.array([0.0, 0.0, 30.0]), 0.0)
    sc = scene_of(objects)
    r = renderer()
    f = r.render(sc, view)
    assert len(f.full_masks) == 5
    assert not f.full_masks[4].any()                                  # outside the view
    for k in range(4):
        full, visible = f.full_masks[k], f.object_index == k + 1
        assert full.dtype == bool and full.shape == (CAM.height, CAM.width)
        assert np.all(full[visible]), objects[k].name
        alone = r.render(scene_of([objects[k]]), view)
        assert np.array_equal(alone.full_masks[0], full), objects[k].name
        assert np.array_equal(alone.object_index == 1, full), objects[k].name
    assert f.full_masks[1].sum() > (f.object_index == 2).sum() + 200   # "back" is partly hidden
    assert f.full_masks[2][:, -1].any()                               # "border" touches the edge


def test_target_reaching_behind_the_camera():
    # A long bar passing beside the camera: part of it is behind the camera centre, so its
    # projected extent is unbounded (its crop is the whole image).
    bar = SceneObject("bar", "target", pose(t=(60.0, 0.0, 0.0)), GREY, obj_id=1, mesh=box_mesh((20, 20, 1200)))
    view = CameraView(np.eye(3), np.array([0.0, 0.0, 0.0]))         # camera at the world origin, looking +z
    r = renderer()
    f = r.render(scene_of([bar]), view)
    seen = f.object_index == 1
    assert seen.sum() > 100 and np.array_equal(f.full_masks[0], seen)
    # The near plane sits just before the nearest point of the bar inside the view frustum.
    near = f.depth_mm[seen].min()
    assert 0.9 * near < r.last_clip_mm[0] < near


# --- RGB ---------------------------------------------------------------------------------------------

def test_rgb_background_textures_and_vertex_colours():
    tex = Material(texture=TextureSpec("checker", ((0.9, 0.2, 0.1), (0.1, 0.3, 0.9)), scale=4.0, size=128),
                   texture_mm=100.0, roughness=0.8)
    cube = trimesh.creation.box(extents=(40, 40, 40))
    colors = np.tile(np.array([[230, 20, 20]], np.uint8), (len(cube.vertices), 1))
    red = Mesh(np.asarray(cube.vertices), np.asarray(cube.faces), colors=colors)
    objects = [
        SceneObject("redbox", "target", pose(t=(-60.0, 0.0, 20.0)), Material(use_vertex_colors=True), obj_id=1,
                    mesh=red),
        SceneObject("floor", "static", pose(t=(60.0, 0.0, -5.0)), tex, mesh=box_mesh((120, 300, 10))),
    ]
    lights = [Light("point", (0.0, -300.0, 600.0), 2.0), Light("area", (0.0, 0.0, 2000.0), 20.0, size_mm=500.0)]
    bg = (0.02, 0.3, 0.1)
    view = look_at(np.array([0.0, -150.0, 450.0]), np.array([0.0, 0.0, 0.0]), 0.0)
    f = renderer().render(scene_of(objects, lights, background=bg), view)
    assert f.rgb.dtype == np.uint8 and f.rgb.shape == (CAM.height, CAM.width, 3)
    e = np.pad(f.object_index == 0, 1, constant_values=True)
    empty = np.all([e[1 + dv:e.shape[0] - 1 + dv, 1 + du:e.shape[1] - 1 + du]
                    for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=0)   # 1 px off every object: no AA
    assert empty.sum() > 500
    expect = np.rint(linear_to_srgb(bg) * 255)
    assert np.abs(f.rgb[empty].astype(float) - expect).max() <= 1
    floor = f.rgb[f.object_index == 2].astype(float)
    assert floor.std(axis=0).max() > 20                              # the checker shows
    box = f.rgb[f.object_index == 1].astype(float).mean(axis=0)
    assert box[0] > 2 * box[1] and box[0] > 2 * box[2]               # vertex colours: red
    assert set(f.timings) >= {"rgb", "seg", "masks"}


def test_unlit_targets_show_their_vertex_colours_as_they_are():
    """An unlit material (the colour-coded rung's targets) is drawn in its vertex colours, unshaded:
    every pixel of the box's interior is its vertex's sRGB, under any light, on every face; lit,
    the same box's faces are shaded differently."""
    cube = trimesh.creation.box(extents=(40, 40, 40))
    cube.unmerge_vertices()                                          # each triangle its own vertices
    palette = np.array([[200, 40, 90], [30, 170, 220], [240, 200, 20], [90, 90, 90], [10, 120, 40], [250, 250, 250]])
    normal = cube.face_normals
    face_colour = palette[np.argmax(np.abs(normal), axis=1) * 2 + (normal.max(axis=1) > 0.5)]
    colors = np.repeat(face_colour, 3, axis=0).astype(np.uint8)      # one colour per side of the cube
    mesh = Mesh(np.asarray(cube.vertices), np.asarray(cube.faces), colors=colors)
    lights = [Light("point", (200.0, -300.0, 600.0), 3.0)]
    view = look_at(np.array([150.0, -200.0, 380.0]), np.array([0.0, 0.0, 20.0]), 0.0)
    shown = {}
    for unlit in (True, False):
        box = SceneObject("box", "target", pose(t=(0.0, 0.0, 20.0)), Material(use_vertex_colors=True, unlit=unlit),
                          obj_id=1, mesh=mesh)
        shown[unlit] = renderer().render(scene_of([box], lights), view)
    f = shown[True]
    e = np.pad(f.object_index != 1, 1, constant_values=True)
    inner = ~np.any([e[1 + dv:e.shape[0] - 1 + dv, 1 + du:e.shape[1] - 1 + du]
                     for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=0)      # 1 px inside the box
    px = f.rgb[inner].astype(int)
    assert inner.sum() > 300
    nearest = np.abs(px[:, None, :] - palette[None]).max(axis=2)          # to each side's colour
    assert (nearest.min(axis=1) <= 1).mean() > 0.97                       # (the sides' seams blend)
    assert len(np.unique(nearest.argmin(axis=1))) == 3                    # three sides in view
    lit = shown[False].rgb[inner].astype(int)
    assert np.abs(lit - px).max() > 20


def test_geometry_only_mode_and_repeatable_across_scenes():
    a = scene_of([SceneObject("a", "target", pose(t=(0, 0, 20.0)), GREY, obj_id=1, mesh=box_mesh((50, 50, 40)))])
    b = scene_of([SceneObject("b", "target", pose(rot([0, 0, 1], 30), (10, 0, 20.0)), GREY, obj_id=1,
                              mesh_path=open_dataset("icbin").model_path(2))])
    view = look_at(np.array([0.0, -100.0, 300.0]), np.zeros(3), 0.0)
    r = renderer(rgb=False)
    fa = r.render(a, view)
    fb = r.render(b, view)
    fa2 = r.render(a, view)
    assert not fa.rgb.any() and fa.rgb.shape == (CAM.height, CAM.width, 3)
    assert np.array_equal(fa.depth_mm, fa2.depth_mm) and np.array_equal(fa.object_index, fa2.object_index)
    assert not np.array_equal(fa.object_index, fb.object_index)
    # A changed pose of the same scene object is picked up.
    moved = dataclasses.replace(a.objects[0], pose=pose(t=(30, 0, 20.0)))
    a.objects[0] = moved
    assert not np.array_equal(r.render(a, view).object_index, fa.object_index)


def test_geometry_is_the_same_whatever_the_colour_options():
    """Without MSAA the colour pass writes the index and depth too; with MSAA (or no colour) a
    separate single-sample pass does: both give the same geometry."""
    cup = open_dataset("icbin").model_path(1)
    objects = [
        SceneObject("cup", "target", pose(rot([1, 0, 0], 70), (-20.0, 10.0, 60.0)), GREY, obj_id=1, mesh_path=cup),
        SceneObject("box", "target", pose(rot([1, 1, 0], 30), (25.0, 10.0, 40.0)), GREY, obj_id=1,
                    mesh=box_mesh((60, 40, 30))),
        SceneObject("floor", "static", pose(t=(0, 0, -5.0)), GREY, mesh=box_mesh((1500, 1500, 10))),
    ]
    sc = scene_of(objects, [Light("point", (100.0, -200.0, 800.0), 20.0), Light("area", (0, 0, 2000.0), 100.0,
                                                                             size_mm=1000.0)])
    view = look_at(np.array([40.0, -200.0, 380.0]), np.array([0.0, 0.0, 30.0]), 0.3)
    frames = [renderer(**opts).render(sc, view) for opts in ({}, {"msaa": True, "shadows": False}, {"rgb": False})]
    for f in frames[1:]:
        assert np.array_equal(f.object_index, frames[0].object_index)
        assert np.array_equal(f.depth_mm, frames[0].depth_mm)
        assert all(np.array_equal(a, b) for a, b in zip(f.full_masks, frames[0].full_masks))
    assert frames[0].rgb.any() and frames[1].rgb.any() and not frames[2].rgb.any()


def test_gl_resources_and_model_cache_stay_bounded_across_scenes():
    src = open_dataset("icbin")
    view = look_at(np.array([0.0, -100.0, 300.0]), np.zeros(3), 0.0)
    r = renderer(rgb=False, mesh_cache=1)
    for i in range(4):
        obj_id = 1 + i % 2
        objs = [SceneObject("m", "target", pose(t=(0, 0, 20.0)), GREY, obj_id=obj_id, mesh_path=src.model_path(obj_id)),
                SceneObject("d", "distractor", pose(t=(60, 0, 20.0)), GREY, mesh=box_mesh((20, 20, 20)))]
        f = r.render(scene_of(objs), view)
        assert (f.object_index == 1).any()
        assert len(r._cache) <= 1
        # Only the current scene's meshes are in the GL context: the previous scene's are freed.
        assert r._r._meshes == r._built.pscene.meshes


def test_an_empty_scene_is_background():
    sc = scene_of([], [Light("area", (0, 0, 2000.0), 100.0, size_mm=500.0)], background=(0.2, 0.1, 0.0))
    f = renderer().render(sc, look_at(np.array([0, 0, 100.0]), np.zeros(3)))
    assert not f.object_index.any() and not f.depth_mm.any() and f.full_masks == []
    assert np.all(f.rgb == np.rint(linear_to_srgb((0.2, 0.1, 0.0)) * 255))


def test_a_scene_camera_other_than_the_renderers_is_refused():
    other = CameraIntrinsics.from_params(200.0, 190.0, 71.3, 66.8, 160, 120)
    with pytest.raises(ValueError, match="camera"):
        renderer().render(scene_of([], camera=other), look_at(np.array([0, 0, 100.0]), np.zeros(3)))


def test_close_is_final_and_idempotent():
    close_renderer()                    # one GL context at a time
    r = PyrenderRenderer(CAM)
    assert r.platform in ("egl", "osmesa")
    r.close()
    r.close()
    with pytest.raises(RuntimeError):
        r.render(scene_of([]), look_at(np.array([0, 0, 100.0]), np.zeros(3)))


# --- a whole IC-BIN frame ---------------------------------------------------------------------------

def test_icbin_scene_renders_with_every_target_in_view_masked():
    src = open_dataset("icbin")
    scene = sample_scene(src, 0, 0)
    rec = src.preset.recipe
    views = sample_views(scene, 2, 0, rec.camera_radius_m, rec.camera_elevation_deg)
    cam = scene.camera
    assert (cam.width, cam.height) == (640, 480)
    r = renderer(cam)
    for view in views:
        f = r.render(scene, view)
        assert f.rgb.shape == (480, 640, 3) and f.object_index.shape == (480, 640)
        assert len(f.full_masks) == len(scene.targets)
        assert np.all((f.depth_mm > 0) == (f.object_index > 0))
        assert f.object_index.max() <= len(scene.objects)
        for k, obj in enumerate(scene.targets):
            i = scene.objects.index(obj)
            visible = f.object_index == i + 1
            assert np.all(f.full_masks[k][visible])
            R, t = scene.pose_in_view(obj, view)
            info = src.models_info[obj.obj_id]
            c = R @ np.asarray(info.bbox_center_mm) + t
            u, v = cam.fx * c[0] / c[2] + cam.cx, cam.fy * c[1] / c[2] + cam.cy
            if c[2] > 0 and 0 <= u < 640 and 0 <= v < 480:
                assert f.full_masks[k].any(), f"target {k} ({obj.name}) in view but its full mask is empty"
