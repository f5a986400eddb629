"""Concave contacts (datagen.convex_parts, datagen.physics): a cup collides as CoACD's convex parts
and holds another cup in its hollow, where single hulls stack rim on rim; convex models keep one
hull; decompositions are deterministic and cached on disk; settle leaves no datablock behind."""
from __future__ import annotations

import dataclasses
import hashlib
import os
import subprocess
import sys
from functools import lru_cache

import numpy as np
import pytest

from conftest import REPO, floor_scene
from datagen import convex_parts
from datagen import physics
from datagen.convex_parts import DecompositionParams, file_parts, mesh_parts
from datagen.physics import settle
from datagen.scene import Material, Scene, SceneObject
from datagen.scene.sample import box_mesh, distractor_mesh, pose
from dltpose.bop import load_model
from dltpose.bop.ply import Mesh, write_ply
from dltpose.datasets import open_dataset
from dltpose.datasets.builtin_models import revolve

CUP_ID, CARTON_ID = 1, 2
# A CoACD run of a few seconds, for the cache tests (the defaults take half a minute on the cup).
FAST = DecompositionParams(threshold=0.1, max_parts=-1, resolution=300, mcts_iterations=10, mcts_nodes=5,
                           mcts_max_depth=1)


@lru_cache(maxsize=None)
def _cup() -> tuple[str, float, float]:
    """(model path, half height, height) of IC-BIN's cup, mm: its axis is the model's z, its origin
    the bbox centre, so standing upright its bottom is at z = pose z - half height and its rim at
    the bottom + height."""
    path = str(open_dataset("icbin").model_path(CUP_ID))
    z = load_model(path).vertices[:, 2]
    return path, float(-z.min()), float(z.max() - z.min())


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _upright_cup(name: str, bottom_z_mm: float, deg: float = 0.0) -> SceneObject:
    path, half, _ = _cup()
    return SceneObject(name, "target", pose(_rz(deg), np.array([0.0, 0.0, bottom_z_mm + half])), Material(),
                       obj_id=CUP_ID, mesh_path=path, mass_kg=0.085)


def _two_cups() -> Scene:
    """A cup standing on the floor and a second one upright, its bottom 4.5 mm above the lower one's
    rim, turned 15 degrees about the axis (measured: it nests the same at 0, 7.5, 15 and 40)."""
    _, _, height = _cup()
    return floor_scene([_upright_cup("lower", 0.5), _upright_cup("upper", height + 5.0, 15.0)])


def _digest(scene: Scene) -> str:
    h = hashlib.sha256()
    for o in scene.objects:
        h.update(o.name.encode())
        h.update(np.ascontiguousarray(o.pose, dtype=np.float64).tobytes())
    return h.hexdigest()


def _small_bowl() -> Mesh:
    """A thick-walled 8-sided bowl (mm): 60 mm across, 40 mm tall, 6 mm walls: concave (it encloses
    46 % of its hull) and quick to decompose."""
    v, f = revolve(np.array([(0.0, 0.0), (30.0, 0.0), (30.0, 40.0), (24.0, 40.0), (24.0, 6.0), (0.0, 6.0)]), 8)
    return Mesh(v, f)


# ---------------------------------------------------------------------------------------------
# Nesting and resting

def test_cup_nests_in_a_cup_with_convex_parts_and_rests_on_the_rim_with_hulls():
    _, half, height = _cup()
    results = {}
    for mode in ("decomposition", "hull"):
        scene = _two_cups()
        report = settle(scene, collision=mode)
        assert not report.removed and report.params["collision"] == mode
        lower, upper = scene.objects[0], scene.objects[1]
        assert lower.pose[2, 3] == pytest.approx(half, abs=1.0)         # still standing on the floor
        assert upper.pose[2, 2] > np.cos(np.radians(3.0))                # still upright
        assert np.linalg.norm(upper.pose[:2, 3]) < 5.0                   # on the lower one's axis
        results[mode] = upper.pose[2, 3] - half                          # the upper cup's bottom, mm
    # Single hulls: the upper cup stands on the lower one's rim.
    assert results["hull"] == pytest.approx(height, abs=1.5)
    # Convex parts: it sinks into the hollow, more than half its height below the rim (measured:
    # its bottom 35 mm above the floor, the rim at 94 mm; the strips' chords stop it short of the
    # 6 mm a real cup's taper allows).
    assert results["decomposition"] < height / 2, results


def test_a_cup_on_the_floor_rests_at_the_same_height_with_parts_as_with_its_hull():
    """The parts sit where they belong in the compound (identity transforms relative to the
    parent) and their capped margins add nothing: a 1 mm error of either would show."""
    _, half, _ = _cup()
    z = {}
    for mode in ("decomposition", "hull"):
        scene = floor_scene([_upright_cup("cup", 2.0)])
        settle(scene, collision=mode)
        cup = scene.objects[0]
        assert cup.pose[2, 2] > np.cos(np.radians(1.0))
        z[mode] = cup.pose[2, 3]
    assert z["hull"] == pytest.approx(half, abs=0.3)
    assert z["decomposition"] == pytest.approx(z["hull"], abs=0.3)


def test_a_thin_part_gets_a_margin_that_keeps_it_inside_its_hull():
    """By hand: a 40 x 20 x 0.9 mm slab (a piece of paper wall) cannot be shrunk by the 1 mm
    margin; its margin is capped at half its inscribed radius (0.45 mm / 2), so the collision
    surface (points grown by the margin) stays within the slab: at most 0.45 mm from its middle
    plane. A thick part keeps the full margin."""
    slab = box_mesh((40.0, 20.0, 0.9)).vertices
    pts, m = physics._part_collision(slab, 1.0, physics.HULL_TOLERANCE_MM)
    assert m == pytest.approx(0.225, abs=1e-6)
    assert np.abs(pts[:, 2]).max() + m <= 0.45 + 1e-6
    assert np.abs(pts[:, 0]).max() + m <= 20.0 + 1e-6
    thick = box_mesh((40.0, 20.0, 10.0)).vertices
    pts, m = physics._part_collision(thick, 1.0, physics.HULL_TOLERANCE_MM)
    assert m == 1.0
    np.testing.assert_allclose(np.abs(pts).max(0), [19.0, 9.0, 4.0], atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Which models are decomposed

def test_convex_models_keep_one_part_and_the_cup_is_decomposed():
    source = open_dataset("icbin")
    carton = source.model_path(CARTON_ID)
    parts = file_parts(carton)
    assert len(parts) == 1
    np.testing.assert_array_equal(parts[0], load_model(carton).vertices)    # the model itself: its hull
    rng = np.random.default_rng(3)
    for m in [box_mesh((40.0, 30.0, 20.0))] + [distractor_mesh(rng) for _ in range(8)]:
        assert len(mesh_parts(m.vertices, m.faces)) == 1
    cup = file_parts(source.model_path(CUP_ID))
    assert 1 < len(cup) <= convex_parts.DEFAULT_PARAMS.max_parts
    # The parts cover the cup: every model vertex lies in (or within 0.5 mm of) some part's hull.
    from scipy.spatial import ConvexHull
    v = load_model(source.model_path(CUP_ID)).vertices
    outside = np.min([(v @ e[:, :3].T + e[:, 3]).max(1) for e in (ConvexHull(p).equations for p in cup)], axis=0)
    assert outside.max() < 0.5
    # ... and leave its hollow free: the axis from the inside bottom to the rim is in no part.
    axis = np.column_stack([np.zeros(20), np.zeros(20), np.linspace(v[:, 2].min() + 10, v[:, 2].max(), 20)])
    for p in cup:
        e = ConvexHull(p).equations
        assert not ((axis @ e[:, :3].T + e[:, 3]).max(1) < 0).any()


def test_only_concave_bodies_become_compounds_and_convex_scenes_settle_as_before():
    """A carton and primitives settle bit-identically in both modes: they are the same single hulls."""
    source = open_dataset("icbin")

    def bodies() -> list[SceneObject]:
        carton = SceneObject("carton", "target", pose(_rz(20.0), np.array([0.0, 0.0, 150.0])), Material(),
                             obj_id=CARTON_ID, mesh_path=source.model_path(CARTON_ID), mass_kg=0.1)
        rng = np.random.default_rng(5)
        return [carton] + [SceneObject(f"d{k}", "distractor", pose(_rz(10.0 * k), np.array([60.0 * k - 90.0, 80.0, 60.0])),
                                       Material(), mesh=distractor_mesh(rng), mass_kg=0.1) for k in range(4)]

    for o in bodies():
        assert physics._object_shape(o, 1.0, physics.HULL_TOLERANCE_MM, "decomposition").parts == ()
    cup = _upright_cup("cup", 0.0)
    assert len(physics._object_shape(cup, 1.0, physics.HULL_TOLERANCE_MM, "decomposition").parts) > 1
    digests = {}
    for mode in ("decomposition", "hull"):
        scene = floor_scene(bodies())
        report = settle(scene, collision=mode)
        assert not report.removed
        digests[mode] = _digest(scene)
    assert digests["decomposition"] == digests["hull"]


def test_collision_mode_is_checked():
    with pytest.raises(ValueError, match="collision must be one of 'decomposition', 'hull'"):
        settle(floor_scene([_upright_cup("cup", 0.0)]), collision="parts")


# ---------------------------------------------------------------------------------------------
# Determinism

def test_settle_with_parts_is_deterministic_here_and_in_a_fresh_process():
    first, again = _two_cups(), _two_cups()
    settle(first)
    settle(again)
    assert _digest(first) == _digest(again)
    code = ("import sys; sys.path.insert(0, 'tests')\n"
            "from test_convex_contacts import _two_cups, _digest\n"
            "from datagen.physics import settle\n"
            "s = _two_cups(); settle(s); print('DIGEST', _digest(s))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert [ln.split()[1] for ln in out.stdout.splitlines() if ln.startswith("DIGEST")] == [_digest(first)]


def test_decomposition_is_the_same_bytes_twice_and_in_a_fresh_process():
    bowl = _small_bowl()
    one = convex_parts.decompose(bowl.vertices, bowl.faces, FAST)
    two = convex_parts.decompose(bowl.vertices, bowl.faces, FAST)
    assert len(one) > 1
    digest = hashlib.sha256(b"".join(p.tobytes() for p in one)).hexdigest()
    assert digest == hashlib.sha256(b"".join(p.tobytes() for p in two)).hexdigest()
    # A fresh process with a multi-threaded OpenMP default: decompose() pins CoACD to one thread.
    code = ("import sys, hashlib; sys.path.insert(0, 'tests')\n"
            "from test_convex_contacts import _small_bowl, FAST\n"
            "from datagen.convex_parts import decompose\n"
            "b = _small_bowl(); parts = decompose(b.vertices, b.faces, FAST)\n"
            "print('DIGEST', hashlib.sha256(b''.join(p.tobytes() for p in parts)).hexdigest())\n")
    env = {**os.environ, "OMP_NUM_THREADS": "4"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                         env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert [ln.split()[1] for ln in out.stdout.splitlines() if ln.startswith("DIGEST")] == [digest]


# ---------------------------------------------------------------------------------------------
# Cache

def test_decompositions_are_cached_on_disk_by_content_and_parameters(tmp_path, monkeypatch):
    monkeypatch.setenv("DLTPOSE_CACHE_DIR", str(tmp_path / "cache"))
    assert convex_parts.cache_dir() == tmp_path / "cache" / "convex_parts"
    model = tmp_path / "obj_000001.ply"
    bowl = _small_bowl()
    write_ply(model, bowl)
    convex_parts.clear_memory_cache()
    calls = []
    real = convex_parts.decompose

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(convex_parts, "decompose", counting)
    first = file_parts(model, FAST)
    assert len(calls) == 1 and len(first) > 1
    entries = sorted((tmp_path / "cache" / "convex_parts").glob("*.npz"))
    assert len(entries) == 1 and not list((tmp_path / "cache" / "convex_parts").glob(".*"))   # no temp left

    def refuse(*a, **k):
        raise AssertionError("decomposed again instead of reading the cache")

    # A second decomposition of the same file, in a "new process" (memory cache cleared): from disk.
    monkeypatch.setattr(convex_parts, "decompose", refuse)
    convex_parts.clear_memory_cache()
    second = file_parts(model, FAST)
    assert len(second) == len(first) and all(np.array_equal(a, b) for a, b in zip(first, second))
    # Other parameters, or other file contents, are other entries.
    with pytest.raises(AssertionError, match="decomposed again"):
        file_parts(model, dataclasses.replace(FAST, threshold=0.2))
    moved = Mesh(bowl.vertices + [0.0, 0.0, 1.0], bowl.faces)
    write_ply(model, moved)
    with pytest.raises(AssertionError, match="decomposed again"):
        file_parts(model, FAST)
    # A corrupt entry is recomputed (and rewritten).
    write_ply(model, bowl)
    convex_parts.clear_memory_cache()
    entries[0].write_bytes(entries[0].read_bytes()[:100])
    monkeypatch.setattr(convex_parts, "decompose", counting)
    third = file_parts(model, FAST)
    assert len(calls) == 2 and all(np.array_equal(a, b) for a, b in zip(first, third))
    assert convex_parts._read_entry(entries[0], entries[0].stem) is not None
    convex_parts.clear_memory_cache()


def test_the_built_in_cup_ships_its_parts(tmp_path, monkeypatch):
    """A fresh machine (empty cache) reads the built-in cup's parts from assets/convex_parts/,
    for any copy of the model, without running CoACD or writing to the cache."""
    import shutil

    monkeypatch.setenv("DLTPOSE_CACHE_DIR", str(tmp_path / "cache"))
    copy = tmp_path / "models" / "obj_000001.ply"
    copy.parent.mkdir()
    shutil.copyfile(REPO / "assets" / "icbin" / "models" / "obj_000001.ply", copy)
    convex_parts.clear_memory_cache()
    monkeypatch.setattr(convex_parts, "decompose", lambda *a, **k: pytest.fail("ran CoACD"))
    parts = file_parts(copy)
    assert len(parts) == convex_parts.DEFAULT_PARAMS.max_parts
    assert not (tmp_path / "cache").exists()
    convex_parts.clear_memory_cache()


@pytest.mark.parametrize("rung", ["nocs", "printed"])
def test_rung_cups_ship_the_plain_cups_convex_parts(tmp_path, monkeypatch, rung):
    """The built-in rungs' cups (the plain cup made finer) collide as the plain cup's parts, read
    from assets/convex_parts/ under their own keys: no CoACD run, nothing written to the cache."""
    from dltpose.datasets.builtin_models import ICBIN_PLAIN_MODELS_DIR, RUNG_MODELS_DIRS
    monkeypatch.setenv("DLTPOSE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(convex_parts, "decompose", lambda *a, **k: pytest.fail("ran CoACD"))
    convex_parts.clear_memory_cache()
    try:
        plain = file_parts(ICBIN_PLAIN_MODELS_DIR / "obj_000001.ply")
        parts = file_parts(RUNG_MODELS_DIRS[rung] / "obj_000001.ply")
        assert len(parts) == len(plain) and all(np.array_equal(a, b) for a, b in zip(parts, plain))
        assert not (tmp_path / "cache").exists()
    finally:
        convex_parts.clear_memory_cache()


def test_ship_builtin_writes_the_committed_entries_and_removes_stale_ones(tmp_path, monkeypatch):
    """``python -m datagen.convex_parts --ship-builtin`` writes exactly the committed
    assets/convex_parts/ (the plain cup's parts under its key and the rung cups'), removes an entry
    of no current model, and after a rung's cup is regenerated ships under its new key and removes
    the old one; the other entries keep their bytes."""
    import shutil

    from dltpose.bop.layout import model_path
    from dltpose.datasets.builtin_models import ICBIN_PLAIN_MODELS_DIR, RUNG_MODELS_DIRS
    monkeypatch.setenv("DLTPOSE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(convex_parts, "decompose", lambda *a, **k: pytest.fail("ran CoACD"))
    convex_parts.clear_memory_cache()
    committed = {p.name: p.read_bytes() for p in convex_parts.SHIPPED_DIR.glob("*.npz")}
    assert len(committed) == 3
    shipped = tmp_path / "shipped"
    plain = file_parts(model_path(ICBIN_PLAIN_MODELS_DIR, 1))
    convex_parts._write_entry(shipped / f"{'0' * 64}.npz", "0" * 64, plain)          # stale: no model's key
    assert convex_parts.main(["--ship-builtin", "--into", str(shipped)]) == 0
    assert {p.name: p.read_bytes() for p in shipped.glob("*.npz")} == committed
    # A rung's cup regenerated (other bytes, the same surface): its new key replaces its old one.
    rungs = dict(RUNG_MODELS_DIRS, nocs=tmp_path / "nocs" / "models")
    shutil.copytree(RUNG_MODELS_DIRS["nocs"], rungs["nocs"])
    cup = rungs["nocs"] / "obj_000001.ply"
    write_ply(cup, load_model(cup), comments=["regenerated"])
    old_key, new_key = convex_parts.file_key(model_path(RUNG_MODELS_DIRS["nocs"], 1)), convex_parts.file_key(cup)
    assert old_key != new_key and f"{old_key}.npz" in committed
    paths = convex_parts.ship_builtin(shipped, rungs)
    after = {p.name: p.read_bytes() for p in shipped.glob("*.npz")}
    assert sorted(p.name for p in paths) == sorted(after)
    assert f"{old_key}.npz" not in after and f"{new_key}.npz" in after
    assert {k: v for k, v in after.items() if k != f"{new_key}.npz"} == \
        {k: v for k, v in committed.items() if k != f"{old_key}.npz"}
    monkeypatch.setattr(convex_parts, "SHIPPED_DIR", shipped)
    convex_parts.clear_memory_cache()
    parts = file_parts(cup)
    assert len(parts) == len(plain) and all(np.array_equal(a, b) for a, b in zip(parts, plain))
    assert not (tmp_path / "cache").exists()
    # A model that keeps its own hull has no parts to ship; the command needs its flag.
    with pytest.raises(convex_parts.ConvexPartsError, match="nearly convex"):
        convex_parts.ship_parts_as(model_path(ICBIN_PLAIN_MODELS_DIR, 2), model_path(ICBIN_PLAIN_MODELS_DIR, 2), shipped)
    with pytest.raises(SystemExit):
        convex_parts.main([])
    convex_parts.clear_memory_cache()


def test_cache_folder_follows_xdg_and_home(monkeypatch, tmp_path):
    monkeypatch.delenv("DLTPOSE_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert convex_parts.cache_dir() == tmp_path / "xdg" / "dltpose" / "convex_parts"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert convex_parts.cache_dir() == tmp_path / "home" / ".cache" / "dltpose" / "convex_parts"


# ---------------------------------------------------------------------------------------------
# Datablocks

def test_every_datablock_of_a_compound_is_removed(monkeypatch):
    import bpy
    counts = lambda: {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "scenes", "collections")}
    before = counts()
    seen = {}

    # Look inside while the scene exists: one parent per cup plus one child per part, parented.
    real = physics._max_motion_mm

    def peek(*a, **k):
        if not seen:
            objs = [o for o in bpy.data.objects if o.name.startswith("dltpose_physics_")]
            seen["parents"] = sorted(o.name for o in objs if o.rigid_body and o.rigid_body.collision_shape == "COMPOUND")
            seen["children"] = sum(o.parent is not None and o.parent.name in seen["parents"] for o in objs)
        return real(*a, **k)

    monkeypatch.setattr(physics, "_max_motion_mm", peek)
    settle(_two_cups())
    n_parts = len(file_parts(_cup()[0]))
    assert seen["parents"] == ["dltpose_physics_lower", "dltpose_physics_upper"]
    assert seen["children"] == 2 * n_parts
    assert counts() == before
