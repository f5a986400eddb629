"""The symmetries models_info.json lists, checked against the mesh when a dataset is opened
(dltpose.datasets.symmetry_check): the exact point-to-surface distance by hand, issue 29's square
prism with two wrong half-turns, BOP-style symmetries of real scans and the built-in cup, the
cache, DLTPOSE_TRUST_SYMMETRIES, the preset's symmetric_obj_ids against models_info,
dataset_info's symmetry column, and a model whose texture file is missing."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dltpose import bop
from dltpose.bop.ply import Mesh, read_ply, write_ply
from dltpose.datasets import open_dataset
from dltpose.datasets import symmetry_check as sc
from dltpose.datasets.presets import ConfigError
from dltpose.geometry.shape import SurfaceDistance

PRISM = (60.0, 60.0, 110.0)                      # mm, issue 29's square prism
PRISM_DIAMETER = float(np.sqrt(60.0 ** 2 + 60.0 ** 2 + 110.0 ** 2))      # 138.92 mm


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch):
    """Each test measures afresh, into its own cache, with the check on."""
    monkeypatch.setenv("DLTPOSE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv(sc.TRUST_ENV, raising=False)
    monkeypatch.setattr(sc, "_memo", {})
    monkeypatch.setattr(sc, "_trust_noted", False)


def box_mesh(sx: float, sy: float, sz: float) -> Mesh:
    """A closed box centred on the origin, 12 triangles, counter-clockwise from outside."""
    v = np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (-sz / 2, sz / 2)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(v, f)


def rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


RX180 = np.diag([1.0, -1.0, -1.0, 1.0])


def write_dataset(root, name: str, mesh: Mesh, entry: dict, yaml: str | None = None):
    """ROOT/NAME/models/obj_000001.ply + models_info.json (object 1: ``entry`` on top of the
    mesh's diameter and bounding box)."""
    models = root / name / "models"
    models.mkdir(parents=True)
    write_ply(models / "obj_000001.ply", mesh)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    info = {"diameter": float(np.linalg.norm(hi - lo)),                     # a box's: its diagonal
            **{f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")},
            **{f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")}, **entry}
    (models / "models_info.json").write_text(json.dumps({"1": info}))
    if yaml is not None:
        (root / name / "dataset.yaml").write_text(yaml)
    return models


def flat(Ts) -> list[list[float]]:
    return [np.asarray(T).ravel().tolist() for T in Ts]


QUARTER_TURNS = [rz(90 * k) for k in range(4)]
WRONG_HALF_TURNS = [rz(45 * k) @ RX180 for k in range(4)]        # k = 1, 3: axes at 22.5° and 67.5°
RIGHT_HALF_TURNS = [rz(90 * k) @ RX180 for k in range(4)]        # axes at 0°, 45°, 90°, 135°


def test_surface_distance_is_exact_by_hand():
    """A 20 mm cube: to a face, an edge, a corner, from inside and on the surface."""
    d = SurfaceDistance(box_mesh(20, 20, 20))
    pts = np.array([[0, 0, 30], [15, 15, 0], [13, 14, 12], [0, 0, 9], [10, 3, 4], [2, -25, 1]], dtype=float)
    want = [20.0, np.hypot(5, 5), np.sqrt(3 ** 2 + 4 ** 2 + 2 ** 2), 1.0, 0.0, 15.0]
    np.testing.assert_allclose(d(pts), want, atol=1e-12)


def test_the_issues_wrong_half_turns_are_an_error_naming_file_object_element_and_distance(tmp_path):
    """rz(k 45°) rx(180°) is a half-turn about the axis at k 22.5° in the xy plane: for k = 1, 3 it
    maps the 60 mm square section onto itself turned by 45°, whose corner lies 30 √2 - 30 =
    12.43 mm outside the prism (the tolerance: 5 % of 138.92 mm = 6.95 mm)."""
    root = tmp_path / "bop"
    models = write_dataset(root, "prism", box_mesh(*PRISM),
                           {"symmetries_discrete": flat(QUARTER_TURNS + WRONG_HALF_TURNS)})
    with pytest.raises(sc.SymmetryMismatchError) as ei:
        open_dataset("prism", bop_path=root)
    msg = str(ei.value)
    corner_out = 30 * np.sqrt(2) - 30
    assert f"{models / 'models_info.json'}: object 1, symmetries_discrete[5]:" in msg
    assert "the matrix [[0.7071, 0.7071, 0, 0], [0.7071, -0.7071, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]" in msg
    assert f"{corner_out:.2f} mm from the model's surface" in msg and "12.43" in msg
    assert f"so does symmetries_discrete[7] ({corner_out:.2f} mm)" in msg
    assert f"{0.05 * PRISM_DIAMETER:.2f} mm (5% of the diameter {PRISM_DIAMETER:.2f} mm)" in msg
    assert "DLTPOSE_TRUST_SYMMETRIES=1" in msg and str(models / "obj_000001.ply") in msg
    # the right list (half-turns about the axes at 0°, 45°, 90°, 135°) maps the prism onto itself
    shutil.rmtree(root)
    write_dataset(root, "prism", box_mesh(*PRISM), {"symmetries_discrete": flat(QUARTER_TURNS + RIGHT_HALF_TURNS)})
    src = open_dataset("prism", bop_path=root)
    checks = src.symmetry_checks[1]
    assert [c.field for c in checks] == [f"symmetries_discrete[{j}]" for j in range(8)]
    assert max(c.distance_mm for c in checks) < 1e-9


def test_training_and_inference_data_folders_are_checked_too(tmp_path):
    """load_object_specs (training, the oracle) reads a data folder's models_info: the same check."""
    from dltpose.learn.samples import load_object_specs

    data = tmp_path / "data"
    write_dataset(data, "prism", box_mesh(*PRISM), {"symmetries_discrete": flat(WRONG_HALF_TURNS)})
    with pytest.raises(sc.SymmetryMismatchError, match=r"object 1, symmetries_discrete\[1\]: .* 12\.43 mm"):
        load_object_specs(data / "prism")


def test_a_continuous_axis_is_checked_at_angles_off_its_true_order(tmp_path):
    """The prism listed as round about z: turned by 15° its corner (42.43 mm from the axis) lies
    off the 30 mm faces; by 45°, 42.43 - 30 = 12.43 mm out, the worst of the angles tried."""
    root = tmp_path / "bop"
    write_dataset(root, "prism", box_mesh(*PRISM), {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    with pytest.raises(sc.SymmetryMismatchError) as ei:
        open_dataset("prism", bop_path=root)
    msg = str(ei.value)
    assert "symmetries_continuous[0]: the axis [0, 0, 1] through [0, 0, 0] mm, turned by 45°," in msg
    assert f"{30 * np.sqrt(2) - 30:.2f} mm" in msg


def test_the_builtin_cups_axis_passes(tmp_path):
    src = open_dataset("icbinplain")
    (cup,) = src.symmetry_checks[1]
    assert cup.field == "symmetries_continuous[0]" and cup.distance_mm < 0.001 * src.models_info[1].diameter_mm
    assert src.symmetry_checks[2] == []                                  # the carton lists none


def test_real_scans_pass_with_margin(tmp_path, ycbv_models):
    """YCB-V's master chef can with the symmetries a BOP-style annotation gives it (its axis, z
    through the origin, and its end-over-end half-turn about x) and the cracker box with its three
    geometric half-turns (which the geometric detector accepts; BOP lists none for it, because
    of its print): every one within the tolerance, the can's by a factor of more than 1.5."""
    root = tmp_path / "bop"
    models = root / "scans" / "models"
    models.mkdir(parents=True)
    for i in (1, 2):
        shutil.copy(ycbv_models / f"obj_00000{i}.ply", models)
    info = json.loads((ycbv_models / "models_info.json").read_text())
    info["1"].update(symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}], symmetries_discrete=flat([RX180]))
    info["2"].update(symmetries_discrete=flat([RX180, np.diag([-1.0, 1, -1, 1]), np.diag([-1.0, -1, 1, 1])]))
    (models / "models_info.json").write_text(json.dumps(info))
    src = open_dataset("scans", bop_path=root)
    for obj_id, margin in ((1, 1.5), (2, 1.0)):
        tol = sc.TOLERANCE_FRACTION * src.models_info[obj_id].diameter_mm
        assert max(c.distance_mm for c in src.symmetry_checks[obj_id]) * margin < tol


def test_results_are_cached_by_the_models_and_the_listed_symmetries(tmp_path, monkeypatch):
    root = tmp_path / "bop"
    write_dataset(root, "prism", box_mesh(*PRISM), {"symmetries_discrete": flat(RIGHT_HALF_TURNS)})
    first = open_dataset("prism", bop_path=root).symmetry_checks
    assert len(list((tmp_path / "cache" / "symmetry_checks").glob("*.json"))) == 1
    monkeypatch.setattr(sc, "_memo", {})

    def no_measuring(*_):
        raise AssertionError("measured again")

    monkeypatch.setattr(sc, "measure_symmetries", no_measuring)
    assert open_dataset("prism", bop_path=root).symmetry_checks == first           # read back from disk
    models = root / "prism" / "models"
    write_ply(models / "obj_000001.ply", box_mesh(60, 60, 111))                    # another model: measured
    with pytest.raises(AssertionError, match="measured again"):
        open_dataset("prism", bop_path=root)


def test_trust_symmetries_skips_the_check_with_one_note(tmp_path, monkeypatch, capsys):
    root = tmp_path / "bop"
    write_dataset(root, "prism", box_mesh(*PRISM), {"symmetries_discrete": flat(WRONG_HALF_TURNS)})
    monkeypatch.setenv(sc.TRUST_ENV, "1")
    capsys.readouterr()
    for _ in range(2):
        src = open_dataset("prism", bop_path=root)
    assert src.symmetry_checks == {}
    err = [line for line in capsys.readouterr().err.splitlines() if sc.TRUST_ENV in line]
    assert len(err) == 1 and "not checked" in err[0]


def test_the_presets_symmetric_ids_are_checked_against_models_info(tmp_path, capsys):
    """dataset.yaml naming object 1 symmetric while models_info lists nothing for it is an error
    naming dataset.yaml and the field; models_info listing symmetries it does not name, a note."""
    root = tmp_path / "bop"
    write_dataset(root, "prism", box_mesh(*PRISM), {}, yaml="symmetric_obj_ids: [1]\n")
    with pytest.raises(ConfigError) as ei:
        open_dataset("prism", bop_path=root)
    msg = str(ei.value)
    assert str(root / "prism" / "dataset.yaml") in msg and "symmetric_obj_ids" in msg and "object 1" in msg
    shutil.rmtree(root)
    write_dataset(root, "prism", box_mesh(*PRISM), {"symmetries_discrete": flat(RIGHT_HALF_TURNS)},
                  yaml="symmetric_obj_ids: []\n")
    capsys.readouterr()
    open_dataset("prism", bop_path=root)
    assert "lists symmetries for object(s) [1]" in capsys.readouterr().err
    shutil.rmtree(root)
    write_dataset(root, "prism", box_mesh(*PRISM), {"symmetries_discrete": flat(RIGHT_HALF_TURNS)})
    assert open_dataset("prism", bop_path=root).preset.symmetric_obj_ids is None     # not stated: nothing to compare


def test_dataset_info_shows_the_symmetries_models_info_lists(tmp_path, capsys):
    """A custom dataset's symmetry column comes from models_info (it said "no" for every object
    of a custom dataset: it read the preset's list)."""
    from dltpose.datasets.info import main

    root = tmp_path / "bop"
    write_dataset(root, "prism", box_mesh(*PRISM), {"symmetries_discrete": flat(QUARTER_TURNS + RIGHT_HALF_TURNS)})
    assert main(["--dataset", "prism", "--bop-path", str(root)]) == 0
    row = [line for line in capsys.readouterr().out.splitlines() if "obj_000001" in line]
    assert len(row) == 1 and row[0].endswith("8 discrete (0.00 mm)")
    assert main(["--dataset", "prism", "--bop-path", str(root), "--json"]) == 0
    (o,) = json.loads(capsys.readouterr().out)["objects"]
    assert o["symmetric"] is True and o["symmetries"] == "8 discrete" and o["symmetry_distance_mm"] < 1e-9
    assert main(["--dataset", "icbinplain", "--json"]) == 0
    cup, carton = json.loads(capsys.readouterr().out)["objects"]
    assert cup["symmetries"] == "continuous about [0, 0, 1]" and carton["symmetries"] == "none"
    assert main(["--dataset", "icbin", "--json"]) == 0                 # the printed stand-ins: none
    assert [o["symmetries"] for o in json.loads(capsys.readouterr().out)["objects"]] == ["none", "none"]


def test_a_missing_texture_loads_untextured_with_one_line(tmp_path, capsys):
    m = box_mesh(20, 30, 40)
    m.texture_file = "missing.png"
    path = tmp_path / "obj_000001.ply"
    write_ply(path, m)
    assert b"comment TextureFile missing.png" in path.read_bytes()[:400]
    capsys.readouterr()
    for _ in range(2):
        mesh = bop.load_model(path)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "missing.png" in err[0] and "untextured" in err[0]
    assert mesh.texture_file is None and len(mesh.faces) == 12
    (tmp_path / "missing.png").write_bytes(b"\x89PNG\r\n\x1a\n")         # there: kept, nothing said
    other = tmp_path / "obj_000002.ply"
    write_ply(other, m)
    assert bop.load_model(other).texture_file == "missing.png" and capsys.readouterr().err == ""
    assert read_ply(other).texture_file == "missing.png"
