"""The ladder of built-in IC-BIN objects: the plain stand-ins, the colour-coded (NOCS) rung and the
printed rung: same surfaces, their colours, determinism, and the presets that use them."""
from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dltpose import bop
from dltpose.bop import layout
from dltpose.datasets import builtin_models as bm
from dltpose.datasets import open_dataset
from dltpose.datasets import presets
from dltpose.datasets import source as datasets
from dltpose.datasets.builtin_models import ICBIN_PLAIN_MODELS_DIR, RUNG_MODELS_DIRS
from dltpose.datasets.models_eval import models_eval_dir
from dltpose.datasets.presets import ConfigError, load_preset

COLOURED = ("nocs", "printed")


def _model(rung: str, obj_id: int) -> bop.Mesh:
    return bop.load_model(layout.model_path(RUNG_MODELS_DIRS[rung], obj_id))


@pytest.mark.parametrize("rung", COLOURED)
def test_committed_rungs_are_what_the_generator_writes(tmp_path, rung):
    out = bm.write_icbin_models(tmp_path / rung / "models", rung)
    for name in ("obj_000001.ply", "obj_000002.ply", "models_info.json"):
        assert (out / name).read_bytes() == (RUNG_MODELS_DIRS[rung] / name).read_bytes(), name
    ev = bm.write_rung_models_eval(out, models_eval_dir(ICBIN_PLAIN_MODELS_DIR.parent))
    shipped = models_eval_dir(RUNG_MODELS_DIRS[rung].parent)
    for name in ("obj_000001.ply", "obj_000002.ply", "models_info.json"):
        assert (ev / name).read_bytes() == (shipped / name).read_bytes(), name
    # the evaluation models are the plain ones (the same surface), the models_info the rung's
    plain_ev = models_eval_dir(ICBIN_PLAIN_MODELS_DIR.parent)
    assert (shipped / "obj_000001.ply").read_bytes() == (plain_ev / "obj_000001.ply").read_bytes()
    assert (shipped / "models_info.json").read_bytes() == (out / "models_info.json").read_bytes()


def _hausdorff_to(target: bop.Mesh, points: np.ndarray) -> float:
    """The largest distance (mm) from ``points`` to ``target``'s surface."""
    try:
        import bpy  # noqa: F401  -- before pymeshlab in a process that uses both (Embree)
    except ImportError:
        pass
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(target.vertices, target.faces.astype(np.int32)))
    ms.add_mesh(pymeshlab.Mesh(np.asarray(points, dtype=np.float64)))
    return float(ms.get_hausdorff_distance(sampledmesh=1, targetmesh=0, samplevert=True,
                                           samplenum=len(points))["max"])


def _area(mesh: bop.Mesh) -> float:
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


@pytest.mark.parametrize("rung", COLOURED)
@pytest.mark.parametrize("obj_id", [1, 2])
def test_rung_meshes_are_the_plain_surface_finer(rung, obj_id):
    from test_builtin_models import closed_and_oriented
    plain, m = bop.load_model(layout.model_path(ICBIN_PLAIN_MODELS_DIR, obj_id)), _model(rung, obj_id)
    assert len(m.vertices) > 4 * len(plain.vertices) and m.colors is not None
    V, F = m.vertices, m.faces
    assert np.array_equal(V.min(0), plain.vertices.min(0)) and np.array_equal(V.max(0), plain.vertices.max(0))
    assert all(closed_and_oriented(F))
    # every vertex and every triangle's centroid on the plain surface, and the same area: the same surface
    assert _hausdorff_to(plain, np.vstack([V, V[F].mean(1)])) < 1e-4
    assert np.isclose(_area(m), _area(plain), rtol=1e-6)
    edges = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    assert edges.max() <= bm.MAX_EDGE_MM + 1e-6                      # every vertex colour spans a few mm
    # the plain vertices are kept (the features: rim, cap, corners)
    assert cKDTree(V).query(plain.vertices)[0].max() < 1e-5
    info = bop.load_models_info(RUNG_MODELS_DIRS[rung] / "models_info.json")[obj_id]
    plain_info = bop.load_models_info(ICBIN_PLAIN_MODELS_DIR / "models_info.json")[obj_id]
    assert not info.is_symmetric and info.diameter_mm == plain_info.diameter_mm
    assert np.array_equal(info.min_mm, plain_info.min_mm) and np.array_equal(info.size_mm, plain_info.size_mm)


def test_nocs_colours_are_255_times_the_nocs_coordinate():
    info = bop.load_models_info(RUNG_MODELS_DIRS["nocs"] / "models_info.json")
    picks = {  # model point (mm, bbox-centred) -> sRGB by hand: 255 * (p - min) / size
        1: {(0.0, 0.0, -46.8 + 6.0): (128, 128, 16),     # underside of the recessed base: x, y at the middle
            (0.0, 0.0, -46.8 + 7.0): (128, 128, 19)},    # inside bottom: 7 / 93.6 * 255 = 19.07
        2: {(-30.0, -30.0, -68.0): (0, 0, 0),              # the bbox's min corner: black
            (30.0, 30.0, 42.0): (255, 255, 206),           # a top corner of the body: 110 / 136 * 255 = 206.25
            (30.0, -30.0, -68.0): (255, 0, 0)},
    }
    for obj_id, table in picks.items():
        m = _model("nocs", obj_id)
        tree = cKDTree(m.vertices)
        for p, rgb in table.items():
            d, j = tree.query(p)
            assert d < 1e-4, (obj_id, p)
            assert tuple(int(c) for c in m.colors[j]) == rgb, (obj_id, p)
        # each axis's extreme vertices are 0 and 255 in that channel
        for axis in range(3):
            assert m.colors[np.argmin(m.vertices[:, axis]), axis] == 0
            assert m.colors[np.argmax(m.vertices[:, axis]), axis] == 255
        # and every vertex: an independent formula from models_info.json (either neighbour at a tie:
        # the carton's cap centre, x = 12 mm, is 255 * 42 / 60 = 178.5)
        mn, size = info[obj_id].min_mm, info[obj_id].size_mm
        x = 255.0 * (m.vertices - mn) / size
        tie = np.abs(x - np.floor(x) - 0.5) < 1e-6
        assert np.array_equal(np.floor(x + 0.5)[~tie], m.colors[~tie])
        assert np.all((m.colors[tie] == np.floor(x[tie])) | (m.colors[tie] == np.ceil(x[tie])))


def _colour_change(mesh: bop.Mesh, R: np.ndarray) -> np.ndarray:
    """Per vertex, the L1 sRGB difference to the colour of the nearest vertex after turning by R."""
    d, j = cKDTree(mesh.vertices).query(mesh.vertices @ R.T)
    assert np.median(d) < 2.0                          # the turned mesh lies on itself (shape-symmetric)
    return np.abs(mesh.colors.astype(int) - mesh.colors[j].astype(int)).sum(1)


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_print_breaks_the_plain_objects_symmetries():
    plain_cup = bop.load_model(layout.model_path(ICBIN_PLAIN_MODELS_DIR, 1))
    assert _colour_change(plain_cup, _rz(90)).max() == 0              # the plain cup: one colour all round
    cup, carton = _model("printed", 1), _model("printed", 2)
    for deg in (30, 90, 180, 270):                                     # multiples of the cup's segment angle
        change = _colour_change(cup, _rz(deg))
        assert np.mean(change > 60) > 0.5 and change.mean() > 100, deg
    assert np.mean(_colour_change(cup, _rz(11.25)) > 60) > 0.25       # 4 segments: 8 mm at the rim, 10-30 mm features
    # the carton's body is shape-symmetric under the half turn about z: the print is not
    change = _colour_change(carton, _rz(180))
    assert np.mean(change > 60) > 0.5
    for m in (cup, carton):                                            # several distinct palette colours show
        counts = {tuple(c): n for c, n in zip(*np.unique(m.colors, axis=0, return_counts=True))}
        assert sum(1 for c in bm.PRINT_PALETTE if counts.get(c, 0) > 0.02 * len(m.colors)) >= 4


def test_print_is_a_seeded_solid_field():
    info = bop.load_models_info(RUNG_MODELS_DIRS["printed"] / "models_info.json")[1]
    p = np.random.default_rng(0).uniform(-40, 40, (500, 3))
    a = bm.print_colors(p, 1, info)
    assert np.array_equal(a, bm.print_colors(p, 1, info))                       # deterministic
    assert np.array_equal(a[123:140], bm.print_colors(p[123:140], 1, info))     # a field of the point alone
    assert (a != bm.print_colors(p, 2, info)).any(axis=1).mean() > 0.5           # its own print per object
    assert (a != bm.print_colors(p, 1, info, seed=bm.PRINT_SEED + 1)).any(axis=1).mean() > 0.5
    m = _model("printed", 1)                                                     # the committed colours
    assert np.array_equal(m.colors, bm.print_colors(m.vertices, 1, info))


def test_presets_of_the_rungs():
    icbin = load_preset("icbin")
    for name, rung, sym in (("icbinplain", "plain", (1,)), ("icbinnocs", "nocs", ()),
                            ("icbinprinted", "printed", ())):
        datasets._noticed.clear()
        src = open_dataset(name)
        p = src.preset
        assert p.name == name and p.extends == "icbin" and src.builtin
        assert src.models_dir == RUNG_MODELS_DIRS[rung] and src.obj_ids == [1, 2]
        assert p.symmetric_obj_ids == sym
        assert [o for o in (1, 2) if src.models_info[o].is_symmetric] == list(sym)
        assert (replace(p.recipe, unlit_targets=False), p.objects, p.test_depth_range_mm) == \
            (icbin.recipe, icbin.objects, icbin.test_depth_range_mm)
        assert np.array_equal(p.camera.K, icbin.camera.K) and p.camera.width == 640
        assert p.recipe.unlit_targets == (rung == "nocs")          # the colour-coded rung is drawn unshaded
    # icbin itself: the printed stand-ins without a root, its symmetric ids the real cup's
    src = open_dataset("icbin")
    assert src.models_dir == RUNG_MODELS_DIRS["printed"] and src.builtin and load_preset("icbin").extends is None
    assert load_preset("icbin").symmetric_obj_ids == (1,) and src.preset.symmetric_obj_ids == ()
    assert RUNG_MODELS_DIRS["plain"] == ICBIN_PLAIN_MODELS_DIR


def test_icbin_under_a_bop_root(tmp_path):
    """ROOT/icbin/models holding a copy of the printed stand-ins (generated data) opens with their
    symmetries (none); the plain models there (a symmetric cup, as the real IC-BIN's) with the
    preset's; a printed cup whose models_info is not the stand-ins' must list the cup's symmetry."""
    models = tmp_path / "icbin" / "models"
    shutil.copytree(RUNG_MODELS_DIRS["printed"], models)
    src = open_dataset("icbin", bop_path=tmp_path)
    assert src.builtin and src.models_dir == models and src.preset.symmetric_obj_ids == ()
    assert src.dataset_dir == tmp_path / "icbin"
    shutil.rmtree(models)
    shutil.copytree(RUNG_MODELS_DIRS["plain"], models)
    src = open_dataset("icbin", bop_path=tmp_path)
    assert not src.builtin and src.preset.symmetric_obj_ids == (1,) and src.models_info[1].is_symmetric
    shutil.rmtree(models)
    shutil.copytree(RUNG_MODELS_DIRS["printed"], models)
    info = models / "models_info.json"
    info.write_text(info.read_text() + "\n")                 # the same entries, other bytes: not the stand-ins
    with pytest.raises(ConfigError, match="symmetric_obj_ids.*object 1"):
        open_dataset("icbin", bop_path=tmp_path)


def test_a_variant_under_a_bop_root(tmp_path, capsys):
    """BOP_PATH set for the real datasets does not hide a variant's built-in models; generated data
    (ROOT/NAME/models) is read as it is for any dataset."""
    datasets._noticed.clear()
    src = open_dataset("icbinnocs", bop_path=tmp_path)
    assert src.builtin and src.models_dir == RUNG_MODELS_DIRS["nocs"]
    err = capsys.readouterr().err
    assert "variant of icbin" in err and "--dataset icbin" in err and "icbinnocs_base.zip" not in err
    shutil.copytree(RUNG_MODELS_DIRS["nocs"], tmp_path / "icbinnocs" / "models")
    src = open_dataset("icbinnocs", bop_path=tmp_path)
    assert src.builtin and src.models_dir == tmp_path / "icbinnocs" / "models"       # a copy of the stand-ins
    assert src.preset.symmetric_obj_ids == ()


def test_extends(tmp_path, monkeypatch):
    monkeypatch.setattr(presets, "PRESETS_DIR", tmp_path)
    shutil.copyfile(presets.ASSETS_DIR / "presets" / "icbin.yaml", tmp_path / "base.yaml")
    (tmp_path / "child.yaml").write_text("extends: base\nname: child\nrecipe: {instances: [2, 3]}\n")
    c = load_preset("child")
    assert c.name == "child" and c.extends == "base" and c.recipe.instances == (2, 3)
    assert c.recipe.scene == "bin" and c.symmetric_obj_ids == (1,)            # nested mappings merge
    (tmp_path / "grandchild.yaml").write_text("extends: child\nname: grandchild\nsymmetric_obj_ids: []\n")
    g = load_preset("grandchild")
    assert g.recipe.instances == (2, 3) and g.symmetric_obj_ids == () and g.extends == "child"
    for text, msg in (("extends: child\n", "needs its own name"), ("extends: nosuch\nname: x\n", "name of a preset"),
                      ("extends: loop\nname: loop\n", "cycle")):
        (tmp_path / "loop.yaml").write_text(text)
        with pytest.raises(ConfigError, match=msg):
            load_preset("loop")
    (tmp_path / "a.yaml").write_text("extends: b\nname: a\n")
    (tmp_path / "b.yaml").write_text("extends: a\nname: b\n")
    with pytest.raises(ConfigError, match="cycle: a -> b -> a"):
        load_preset("a")


def test_command_rungs_and_out(tmp_path, capsys):
    before = sorted(p.name for p in (presets.ASSETS_DIR / "convex_parts").iterdir())
    assert bm.main(["--rung", "printed", "--out", str(tmp_path / "p" / "models")]) == 0
    assert (tmp_path / "p" / "models" / "obj_000002.ply").read_bytes() == \
        (RUNG_MODELS_DIRS["printed"] / "obj_000002.ply").read_bytes()
    assert (tmp_path / "p" / "models_eval" / "obj_000001.ply").is_file()
    assert sorted(p.name for p in (presets.ASSETS_DIR / "convex_parts").iterdir()) == before   # models only (datagen ships the parts)
    with pytest.raises(SystemExit):
        bm.main(["--rung", "all", "--out", str(tmp_path / "x")])
    assert "--out takes one rung" in capsys.readouterr().err
