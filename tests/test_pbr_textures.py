"""Photographed PBR texture sets (``--textures DIR``): the folder scan, the box mapping in both
renderers (the same texel at the same world point, no streaks on walls), roughness and normal
maps (OpenGL and DirectX conventions), the command's input check and determinism.

The texture sets are written by the tests themselves (32 x 32 PNG and JPG files). Blender runs
in-process here (Cycles at 4-8 samples on tiny images), so this file is one of conftest's
LAST_FILES."""
from __future__ import annotations

import shutil
from pathlib import Path

import bpy  # noqa: F401  (before pymeshlab: see conftest)
import cv2
import numpy as np
import pytest

from conftest import run_module
from datagen.renderers.color import srgb_to_linear
from datagen.scene import CameraView, Light, Material, Scene, SceneObject
from datagen.scene.pbr_textures import box_projection, load_map, scan_texture_sets
from datagen.scene.sample import box_mesh, look_at
from dltpose.bop.camera import CameraIntrinsics
from dltpose.errors import DltposeError

N = 32                                              # texels a side
CELL = 8                                            # checker cell, texels
RED, BLUE = (200, 40, 30), (30, 60, 210)            # sRGB bytes of the checker's two colours
CAM = CameraIntrinsics.from_params(210.0, 190.0, 71.3, 66.8, 160, 120)
TEX_MM = 100.0


def checker() -> np.ndarray:
    """(N, N, 3) uint8 RGB, file row 0 at the top: RED where (row // CELL + col // CELL) is even."""
    r, c = np.mgrid[0:N, 0:N]
    red = ((r // CELL + c // CELL) % 2 == 0)[..., None]
    return np.where(red, np.array(RED, np.uint8), np.array(BLUE, np.uint8))


def normal_rgb(n) -> np.ndarray:
    """(N, N, 3) uint8 of a constant tangent-space normal (x, y, z), encoded as (n + 1) / 2."""
    n = np.asarray(n, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return np.tile(np.clip(np.rint((n + 1) / 2 * 255), 0, 255).astype(np.uint8), (N, N, 1))


def write(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 100])


def flip_green(rgb: np.ndarray) -> np.ndarray:
    out = rgb.copy()
    out[..., 1] = 255 - out[..., 1]
    return out


TILT_U = normal_rgb((0.5, 0.0, 0.866))              # leans toward +u (the tangent)
TILT_V = normal_rgb((0.0, 0.5, 0.866))              # leans toward +v in the OpenGL convention
FLAT = normal_rgb((0.0, 0.0, 1.0))


@pytest.fixture(scope="module")
def texdir(tmp_path_factory) -> Path:
    """A folder in the ambientCG / cc_textures layout, with what real ones hold besides the maps."""
    d = tmp_path_factory.mktemp("textures")
    write(d / "Checker01/Checker01_2K_Color.png", checker())
    write(d / "Checker01/Checker01_2K_Roughness.png", np.full((N, N), 255, np.uint8))
    write(d / "Checker01/Checker01_2K_Displacement.png", np.random.default_rng(0).integers(0, 255, (N, N), np.uint8))
    write(d / "Checker01/Checker01.png", np.zeros((8, 8, 3), np.uint8))              # a preview: no map
    (d / "Checker01/Checker01_2K.usdc").write_text("not an image")
    write(d / "Bumps02/Bumps02_2K-JPG_Color.jpg", np.full((N, N, 3), 128, np.uint8))
    write(d / "Bumps02/Bumps02_2K-JPG_NormalDX.jpg", TILT_V)
    write(d / "Bumps02/Bumps02_2K-JPG_Roughness.jpg", np.full((N, N), 128, np.uint8))
    write(d / "Old03/Old03_2K_Color.jpg", np.full((N, N, 3), 90, np.uint8))
    write(d / "Old03/Old03_2K_Normal.jpg", FLAT)
    write(d / "Both04/Both04_NormalGL.png", TILT_U)
    write(d / "Both04/Both04_NormalDX.png", flip_green(TILT_U))
    write(d / "Both04/Both04_Color.png", checker())
    write(d / "Res05/Res05_1K_Color.png", checker())
    write(d / "Res05/Res05_2K_Color.png", checker())
    write(d / "NoColor/NoColor_2K_Roughness.jpg", np.full((N, N), 10, np.uint8))
    (d / "empty").mkdir()
    (d / "README.txt").write_text("a stray file")
    return d


def one_set(root: Path, name: str, maps: dict[str, np.ndarray]) -> Path:
    """A folder holding one set ``name`` with ``maps`` (map word -> image, PNG)."""
    for word, img in maps.items():
        write(root / name / f"{name}_2K_{word}.png", img)
    return root


def material(tset, **kw) -> Material:
    return Material(pbr=tset, texture_mm=TEX_MM, **{"roughness": 0.9, "specular": 0.2, **kw})


def pose(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


FLOOR_TOP, WALL_FRONT_Y = 0.0, 145.0


def floor_and_wall(mat: Material, camera=CAM) -> Scene:
    """A floor (top face z = 0) and a wall behind it (front face y = 145 mm, facing -y), both in
    ``mat``, a point light and a ceiling panel."""
    objs = [SceneObject("floor", "static", pose((0.0, 0.0, -5.0)), mat, mesh=box_mesh((400.0, 400.0, 10.0))),
            SceneObject("wall", "static", pose((0.0, 150.0, 100.0)), mat, mesh=box_mesh((400.0, 10.0, 200.0)))]
    lights = [Light("point", (0.0, -300.0, 600.0), 2.0), Light("area", (0.0, 0.0, 2000.0), 20.0, size_mm=500.0)]
    return Scene("test", 0, 0, camera, objs, lights, background=(0.05, 0.05, 0.05))


VIEW = look_at(np.array([20.0, -250.0, 230.0]), np.array([0.0, 60.0, 60.0]), 0.1)


def world_points(depth: np.ndarray, cam: CameraIntrinsics, view: CameraView) -> np.ndarray:
    """(H, W, 3) world points (mm) of the pixel centres at ``depth`` (mm)."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    Xc = np.stack([(u - cam.cx) / cam.fx * depth, (v - cam.cy) / cam.fy * depth, depth], axis=-1)
    return (Xc - view.t_w2c_mm) @ view.R_w2c


def predicted_red(points: np.ndarray, normal) -> np.ndarray:
    """Whether the checker texel at each world point (N_p, 3) on a face of outward ``normal``
    is RED, by the box projection (uv (0, 0) at the image's bottom-left, repeated)."""
    uv, _ = box_projection(points, np.tile(np.asarray(normal, dtype=np.float64), (len(points), 1)), TEX_MM)
    col = np.floor((uv[:, 0] % 1.0) * N).astype(int) % N
    row = np.floor((1.0 - uv[:, 1] % 1.0) * N).astype(int) % N
    return checker()[row, col, 0] == RED[0]


def red_agreement(rgb: np.ndarray, index: np.ndarray, depth: np.ndarray, cam, view) -> dict[str, float]:
    """Per face (floor top, wall front): the fraction of its pixels whose colour (red vs blue)
    is the texel the box projection puts at the pixel's world point."""
    X = world_points(depth, cam, view)
    out = {}
    for name, k, normal in (("floor", 1, (0, 0, 1)), ("wall", 2, (0, -1, 0))):
        m = index == k
        assert m.sum() > 200, f"{name}: only {m.sum()} px in view"
        got = rgb[m][:, 0].astype(int) > rgb[m][:, 2].astype(int)
        out[name] = float(np.mean(got == predicted_red(X[m], normal)))
    return out


# --- the folder scan ----------------------------------------------------------------------------

def test_scan_finds_the_sets_their_maps_and_normal_conventions(texdir):
    scan = scan_texture_sets(texdir)
    sets = {s.name: s for s in scan.sets}
    assert [s.name for s in scan.sets] == ["Both04", "Bumps02", "Checker01", "Old03", "Res05/Res05_1K",
                                           "Res05/Res05_2K"]
    c = sets["Checker01"]
    assert c.color.endswith("Checker01/Checker01_2K_Color.png") and Path(c.color).is_absolute()
    assert c.roughness.endswith("_2K_Roughness.png") and c.normal is None
    assert c.displacement.endswith("_2K_Displacement.png")        # recorded; neither renderer uses it
    b = sets["Bumps02"]                                              # NAME_2K-JPG_MAP.jpg
    assert b.color.endswith("Bumps02_2K-JPG_Color.jpg") and b.roughness.endswith("_2K-JPG_Roughness.jpg")
    assert b.normal.endswith("_NormalDX.jpg") and b.normal_convention == "dx"
    assert sets["Old03"].normal.endswith("_2K_Normal.jpg") and sets["Old03"].normal_convention == "dx"
    assert sets["Both04"].normal.endswith("_NormalGL.png") and sets["Both04"].normal_convention == "gl"
    assert sets["Res05/Res05_2K"].color.endswith("Res05_2K_Color.png")
    assert any(s.startswith("NoColor/NoColor_2K_*: no Color map") for s in scan.skipped), scan.skipped
    assert any(s.startswith("empty/") for s in scan.skipped) and len(scan.skipped) == 2
    assert scan_texture_sets(texdir) == scan                       # the same list, in the same order


def test_a_folder_without_usable_sets_is_one_error_naming_it(texdir, tmp_path):
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "missing", texdir / "README.txt"):
        with pytest.raises(DltposeError, match="expected sub-folders NAME/") as e:
            scan_texture_sets(bad)
        assert str(bad) in str(e.value) and str(e.value).count("\n") == 0
    only_rough = tmp_path / "rough"
    shutil.copytree(texdir / "NoColor", only_rough / "NoColor")
    with pytest.raises(DltposeError, match=r"no usable texture set \(skipped: NoColor/NoColor_2K_\*: no Color map"):
        scan_texture_sets(only_rough)
    with pytest.raises(DltposeError, match="itself holds the maps of Checker01_2K: pass the folder above it"):
        scan_texture_sets(texdir / "Checker01")                     # a set, not a folder of sets


def test_the_command_refuses_a_bad_folder_before_writing_anything(tmp_path):
    (tmp_path / "bad").mkdir()
    out = tmp_path / "out"
    r = run_module("datagen.render", "--renderer", "pyrender", "--scenes", "1", "--frames-per-scene", "1",
                   "--image-scale", "0.25", "--out", str(out), "--textures", str(tmp_path / "bad"))
    assert r.returncode != 0
    assert f"--textures {tmp_path / 'bad'}: no usable texture set" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()


def test_maps_load_as_the_rasteriser_samples_them(texdir):
    s = {t.name: t for t in scan_texture_sets(texdir).sets}
    c = load_map(s["Checker01"].color, "color")
    assert c.shape == (N, N, 3) and c.dtype == np.uint8 and np.array_equal(c, checker()) and not c.flags.writeable
    assert load_map(s["Checker01"].roughness, "roughness").shape == (N, N)
    raw = cv2.imread(s["Bumps02"].normal)[..., ::-1]
    assert np.array_equal(load_map(s["Bumps02"].normal, "normal_dx"), flip_green(raw))   # DX -> GL
    assert np.array_equal(load_map(s["Both04"].normal, "normal_gl"), TILT_U)
    small = load_map(s["Checker01"].color, "color", 16)
    assert small.shape == (16, 16, 3) and tuple(small[0, 0]) == RED


def test_box_projection_is_cycles_box_mapping_with_right_handed_tangents():
    P = np.array([[10.0, 20.0, 30.0]] * 6)
    normals = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    uv, tan = box_projection(P, normals, 100.0)
    assert np.allclose(uv, [[0.2, 0.3], [0.8, 0.3], [0.9, 0.3], [0.1, 0.3], [0.8, 0.1], [0.2, 0.1]])
    # the tangent is the direction of growing u, the bitangent (normal x tangent) that of v
    for p_uv, n, t in zip(uv, normals, tan):
        for d, axis in ((t[:3], 0), (np.cross(n, t[:3]), 1)):
            moved, _ = box_projection(P[:1] + d, n[None], 100.0)
            assert np.isclose(moved[0, axis] - p_uv[axis], 0.01) and np.isclose(moved[0, 1 - axis], p_uv[1 - axis])
    assert np.all(tan[:, 3] == 1)


# --- pyrender -----------------------------------------------------------------------------------

_R: dict = {}


def pyrender_renderer():
    if "r" not in _R:
        from datagen.renderers.pyrender import PyrenderRenderer
        _R["r"] = PyrenderRenderer(CAM)
    return _R["r"]


@pytest.fixture(scope="module", autouse=True)
def _close_at_end():
    yield
    if "r" in _R:
        _R.pop("r").close()


def test_pyrender_maps_the_texture_onto_floor_and_wall_without_streaks(texdir):
    s = {t.name: t for t in scan_texture_sets(texdir).sets}
    f = pyrender_renderer().render(floor_and_wall(material(s["Checker01"])), VIEW)
    agree = red_agreement(f.rgb, f.object_index, f.depth_mm, CAM, VIEW)
    assert agree["floor"] > 0.95 and agree["wall"] > 0.95, agree
    # the wall's colour changes going up it (a planar xy mapping is constant along its columns)
    wall = f.object_index == 2
    cols = [c for c in range(CAM.width) if wall[:, c].sum() > 20]
    red = f.rgb[..., 0].astype(int) > f.rgb[..., 2].astype(int)
    changes = [np.count_nonzero(np.diff(red[wall[:, c], c].astype(int))) for c in cols]
    assert np.median(changes) >= 2, changes
    # the texel colours, decoded to linear RGB: the ratio to a white wall's under the same light
    # (up to the specular highlight, which is white: a few 0.01)
    grey = pyrender_renderer().render(floor_and_wall(Material(base_color=(1.0, 1.0, 1.0), roughness=0.9,
                                                               specular=0.2)), VIEW)
    X = world_points(f.depth_mm, CAM, VIEW)
    m = (f.object_index == 2) & (grey.object_index == 2)
    pred = np.zeros_like(m)
    pred[m] = predicted_red(X[m], (0, -1, 0))
    for sel, texel in ((m & pred, RED), (m & ~pred, BLUE)):
        ratio = srgb_to_linear(f.rgb[sel] / 255.0) / srgb_to_linear(grey.rgb[sel] / 255.0)
        want = srgb_to_linear(np.array(texel) / 255.0)
        assert np.allclose(np.median(ratio, axis=0), want, atol=0.03), (np.median(ratio, axis=0), want)


def test_pyrender_ignores_displacement_and_roughness_maps_multiply_roughness(texdir, tmp_path):
    s = {t.name: t for t in scan_texture_sets(texdir).sets}
    r = pyrender_renderer()
    base = r.render(floor_and_wall(material(s["Checker01"], roughness=0.8)), VIEW).rgb
    shutil.copytree(texdir / "Checker01", tmp_path / "c" / "Checker01")
    (tmp_path / "c/Checker01/Checker01_2K_Displacement.png").unlink()
    no_disp = scan_texture_sets(tmp_path / "c").sets[0]
    assert np.array_equal(r.render(floor_and_wall(material(no_disp, roughness=0.8)), VIEW).rgb, base)
    (tmp_path / "c/Checker01/Checker01_2K_Roughness.png").unlink()  # a white roughness map is x 1
    no_rough = scan_texture_sets(tmp_path / "c").sets[0]
    assert np.array_equal(r.render(floor_and_wall(material(no_rough, roughness=0.8)), VIEW).rgb, base)
    write(tmp_path / "c/Checker01/Checker01_2K_Roughness.png", np.full((N, N), 96, np.uint8))
    darker = scan_texture_sets(tmp_path / "c").sets[0]
    glossy = r.render(floor_and_wall(material(darker, roughness=0.8)), VIEW).rgb
    ref = r.render(floor_and_wall(material(no_rough, roughness=0.8 * 96 / 255)), VIEW).rgb
    assert np.abs(glossy.astype(int) - base).max() > 10 and np.abs(glossy.astype(int) - ref).max() <= 1


LOW_SIDE = look_at(np.array([0.0, 0.0, 400.0]), np.array([0.0, 1.0, 0.0]), 0.0)   # looking down at the floor


def floor_lit_from(mat: Material, light_mm, camera=CAM) -> Scene:
    """The floor alone, lit by a point light low on one side (where a tilted normal turns to)."""
    objs = [SceneObject("floor", "static", pose((0.0, 0.0, -5.0)), mat, mesh=box_mesh((1200.0, 1200.0, 10.0)))]
    return Scene("test", 0, 0, camera, objs, [Light("point", tuple(light_mm), 3.0)], background=(0.0, 0.0, 0.0))


def normal_sets(root: Path) -> dict:
    """Sets of one grey colour with: no normal map, a flat one, TILT_U, TILT_V (GL), TILT_V as
    DX (the same bytes, read flipped) and TILT_V converted to DX (green flipped: the same normal)."""
    grey = np.full((N, N, 3), 160, np.uint8)
    for name, maps in (("none", {}), ("flat", {"NormalGL": FLAT}), ("tiltu", {"NormalGL": TILT_U}),
                       ("gl", {"NormalGL": TILT_V}), ("dxsame", {"NormalDX": TILT_V}),
                       ("dxflip", {"NormalDX": flip_green(TILT_V)})):
        one_set(root, name, {"Color": grey, **maps})
    return {s.name: s for s in scan_texture_sets(root).sets}


def test_pyrender_normal_maps_tilt_the_normal_in_the_box_projections_frame(tmp_path):
    s = normal_sets(tmp_path)
    r = pyrender_renderer()

    def mean(name, light):
        f = r.render(floor_lit_from(material(s[name], roughness=1.0, specular=0.0), light), LOW_SIDE)
        return f.rgb.astype(float).mean(), f.rgb

    # On the floor's top face the tangent (+u) is world -y and the bitangent (+v) world +x.
    flat, flat_img = mean("flat", (0.0, -600.0, 150.0))
    none, none_img = mean("none", (0.0, -600.0, 150.0))
    assert np.abs(flat_img.astype(int) - none_img).max() <= 2          # a flat map is no map
    assert mean("tiltu", (0.0, -600.0, 150.0))[0] > 1.3 * flat          # leaning toward the light
    assert mean("tiltu", (0.0, 600.0, 150.0))[0] < 0.7 * mean("flat", (0.0, 600.0, 150.0))[0]
    gl, gl_img = mean("gl", (600.0, 0.0, 150.0))
    assert gl > 1.3 * mean("flat", (600.0, 0.0, 150.0))[0]
    dx_same, _ = mean("dxsame", (600.0, 0.0, 150.0))
    assert dx_same < 0.8 * gl                                          # DX reads the green the other way
    assert np.array_equal(mean("dxflip", (600.0, 0.0, 150.0))[1], gl_img)   # and its flipped twin is GL


def test_pyrender_programs_without_textures_are_unchanged():
    from pyrender.constants import BufFlags

    from datagen.renderers.pyrender.shaders import pbr_defines
    plain = pbr_defines(BufFlags.POSITION | BufFlags.NORMAL, (1, 0, 1), True)
    assert "UV_LOC" not in plain and "TANGENT_LOC" not in plain and plain["INST_M_LOC"] == 2
    textured = pbr_defines(BufFlags.POSITION | BufFlags.NORMAL | BufFlags.TANGENT | BufFlags.TEXCOORD_0, (1, 0, 1),
                           True)
    assert (textured["TANGENT_LOC"], textured["UV_LOC"], textured["INST_M_LOC"]) == (2, 3, 4)


# --- the command and the pipeline ---------------------------------------------------------------

def test_same_seed_same_textures_same_bytes_and_the_same_scene_as_without(texdir, tmp_path):
    from datagen.render import main
    from dltpose.bop.layout import keypoints_path
    from dltpose.bop.models import load_model
    from dltpose.datasets import open_dataset
    from dltpose.geometry.keypoints import make_keypoints, save_keypoints

    src = open_dataset("icbin")
    for obj_id in src.obj_ids:                 # given: computing them ("auto") would cost most of the test
        save_keypoints(keypoints_path(tmp_path / "kp", obj_id), make_keypoints(load_model(src.model_path(obj_id)),
                                                                              "bbox"))
    common = ["--dataset", "icbin", "--renderer", "pyrender", "--scenes", "1", "--frames-per-scene", "1", "--image-scale", "0.25",
              "--seed", "3", "--keypoints", str(tmp_path / "kp")]
    for name, extra in (("a", ["--textures", str(texdir)]), ("b", ["--textures", str(texdir)]), ("plain", [])):
        assert main([*common, "--out", str(tmp_path / name), *extra]) == 0
    scene = Path("icbin/train_pbr/000000")
    rgb = {k: (tmp_path / k / scene / "rgb/000000.jpg").read_bytes() for k in ("a", "b", "plain")}
    assert rgb["a"] == rgb["b"] and rgb["a"] != rgb["plain"]
    for f in ("scene_gt.json", "scene_camera.json", "depth/000000.png"):
        assert (tmp_path / "a" / scene / f).read_bytes() == (tmp_path / "plain" / scene / f).read_bytes(), f


def test_the_pipeline_passes_its_textures_key_to_the_render_stages(texdir, tmp_path, monkeypatch):
    import pipelines.config as C
    from pipelines.engine.graph import Context
    from pipelines.stages import STAGES

    monkeypatch.chdir(texdir.parent)
    cfg = C.resolve(C.apply_overrides(C.load_preset("tiny"), [f"render_train.textures={texdir.name}"]))
    assert cfg["render_train"]["textures"] == str(texdir.resolve()) and cfg["render_test"]["textures"] is None
    plans = {s.name: s.plan(Context(tmp_path, cfg)) for s in STAGES if s.name in ("render_train", "render_test")}
    args = plans["render_train"].steps[0].args
    assert args[args.index("--textures") + 1] == str(texdir.resolve())
    assert "--textures" not in plans["render_test"].steps[0].args
    settings = {s.name: s.settings for s in STAGES}
    assert settings["render_train"](cfg)["textures"] == str(texdir.resolve())     # in the stage's input hash
    assert "textures" not in settings["render_test"](cfg)      # unset: the hash of runs made before the key


# --- Blender ------------------------------------------------------------------------------------

BCAM = CameraIntrinsics.from_params(105.0, 95.0, 40.3, 33.8, 80, 60)


@pytest.fixture(scope="module")
def blender():
    from datagen.renderers.blender import BlenderRenderer
    r = BlenderRenderer(BCAM, samples=8)
    yield r
    r.close()


def test_blender_material_uses_the_maps_with_box_projection_and_colour_spaces(blender, texdir):
    import bpy

    from datagen.renderers.blender import BOX_UV
    s = {t.name: t for t in scan_texture_sets(texdir).sets}
    blender.render_rgb(floor_and_wall(material(s["Bumps02"]), BCAM), VIEW)
    (name,) = blender._built["materials"]
    nodes = bpy.data.materials[name].node_tree.nodes
    images = {Path(n.image.filepath).name: n for n in nodes if n.bl_idname == "ShaderNodeTexImage"}
    assert set(images) == {"Bumps02_2K-JPG_Color.jpg", "Bumps02_2K-JPG_Roughness.jpg", "Bumps02_2K-JPG_NormalDX.jpg"}
    assert all(n.projection == "BOX" and n.projection_blend == 0.0 and n.extension == "REPEAT"
               for n in images.values())
    spaces = {k: n.image.colorspace_settings.name for k, n in images.items()}
    assert spaces == {"Bumps02_2K-JPG_Color.jpg": "sRGB", "Bumps02_2K-JPG_Roughness.jpg": "Non-Color",
                      "Bumps02_2K-JPG_NormalDX.jpg": "Non-Color"}
    (nm,) = [n for n in nodes if n.bl_idname == "ShaderNodeNormalMap"]
    assert nm.space == "TANGENT" and nm.uv_map == BOX_UV
    assert any(n.bl_idname == "ShaderNodeMath" and n.operation == "SUBTRACT" for n in nodes)   # DX: 1 - green
    mapping = next(n for n in nodes if n.bl_idname == "ShaderNodeMapping")
    assert np.allclose(mapping.inputs["Scale"].default_value, [1000.0 / TEX_MM] * 3)
    for obj in blender._built["objects"]:
        assert BOX_UV in bpy.data.objects[obj].data.uv_layers


def test_blender_puts_the_same_texel_at_the_same_world_point_as_pyrender(blender, texdir):
    s = {t.name: t for t in scan_texture_sets(texdir).sets}
    scene = floor_and_wall(material(s["Checker01"]), BCAM)
    f = blender.render(scene, VIEW)                         # Cycles RGB, pyrender geometry
    agree = red_agreement(f.rgb, f.object_index, f.depth_mm, BCAM, VIEW)
    assert agree["floor"] > 0.9 and agree["wall"] > 0.9, agree
    from datagen.renderers.pyrender import PyrenderRenderer
    with PyrenderRenderer(BCAM) as pr:
        g = pr.render(scene, VIEW)
    on = f.object_index > 0
    same = (f.rgb[on][:, 0].astype(int) > f.rgb[on][:, 2]) == (g.rgb[on][:, 0].astype(int) > g.rgb[on][:, 2])
    assert same.mean() > 0.9, same.mean()


def test_blender_normal_maps_tilt_like_pyrenders(blender, tmp_path):
    s = normal_sets(tmp_path)

    def mean(name, light):
        rgb, _ = blender.render_rgb(floor_lit_from(material(s[name], roughness=1.0, specular=0.0), light, BCAM),
                                    LOW_SIDE)
        return rgb.astype(float).mean(), rgb

    flat, _ = mean("flat", (0.0, -600.0, 150.0))
    assert mean("tiltu", (0.0, -600.0, 150.0))[0] > 1.3 * flat              # the tangent is world -y
    gl, gl_img = mean("gl", (600.0, 0.0, 150.0))
    assert gl > 1.3 * mean("flat", (600.0, 0.0, 150.0))[0]                 # the bitangent world +x
    assert mean("dxsame", (600.0, 0.0, 150.0))[0] < 0.8 * gl
    assert np.abs(mean("dxflip", (600.0, 0.0, 150.0))[1].astype(float) - gl_img).mean() < 2
