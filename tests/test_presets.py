"""Dataset presets, custom datasets and finding models under a BOP root."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dltpose import bop
from dltpose.datasets import open_dataset
from dltpose.errors import BopFormatError, DatasetNotFoundError
from dltpose.datasets.presets import available_presets, load_preset

N_OBJECTS = {"icbin": 2, "lm": 15, "lmo": 8, "tless": 30, "tudl": 3, "itodd": 28, "hb": 33, "ycbv": 21}


def test_all_core_presets_load():
    assert set(N_OBJECTS) <= set(available_presets())
    for name, n in N_OBJECTS.items():
        p = load_preset(name)
        assert p.name == name and len(p.obj_ids) == n
        assert set(p.symmetric_obj_ids) <= set(p.obj_ids)
        lo, hi = p.recipe.camera_radius_m
        dlo, dhi = p.test_depth_range_mm
        assert lo <= dlo / 1000 and hi >= dhi / 1000, "camera radius must cover the test depth range"
    assert load_preset("lmo").obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    assert load_preset("tless").models_dir == "models_cad"
    assert load_preset("ycbv").symmetric_obj_ids == (1, 13, 14, 16, 18, 19, 20, 21)


def test_icbin_preset_is_bin_picking_with_the_published_camera():
    p = load_preset("icbin")
    c = p.camera
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (550.0, 540.0, 316.0, 244.0, 640, 480)
    assert p.symmetric_obj_ids == (1,) and p.objects == {1: "coffee_cup", 2: "juice_carton"}
    r = p.recipe
    assert r.scene == "bin" and r.duplicates and r.instances[0] <= 20 <= r.instances[1]
    assert r.camera_radius_m == (0.45, 1.08) and r.camera_elevation_deg == (5.0, 89.0)


def test_unknown_dataset_lists_presets():
    with pytest.raises(DatasetNotFoundError, match="presets: hb, icbin"):
        load_preset("nosuch")
    with pytest.raises(DatasetNotFoundError, match="unknown dataset 'nosuch'.*--bop-path"):
        open_dataset("nosuch")


def _custom_root(tmp_path, ycbv_models, name="mybin"):
    models = tmp_path / name / "models"
    models.mkdir(parents=True)
    for i in (1, 2):
        shutil.copy(ycbv_models / f"obj_00000{i}.ply", models / f"obj_00000{i}.ply")
    return tmp_path


def test_custom_dataset_with_yaml_and_camera(tmp_path, ycbv_models, capsys):
    root = _custom_root(tmp_path, ycbv_models)
    (root / "mybin" / "dataset.yaml").write_text("title: My bin\nrecipe: {scene: bin, instances: [10, 30]}\n")
    bop.save_camera(root / "mybin" / "camera.json", bop.CameraIntrinsics.from_params(600, 601, 320, 240, 640, 480, 0.1))
    src = open_dataset("mybin", bop_path=root)
    p = src.preset
    assert p.custom and p.title == "My bin" and p.obj_ids == [1, 2]
    assert p.symmetric_obj_ids is None           # not stated (checked against models_info when it is)
    assert p.recipe.scene == "bin" and p.recipe.instances == (10, 30)
    assert p.recipe.frames_per_scene == 25                           # from generic.yaml
    assert (p.camera.fx, p.camera.fy, p.camera.depth_scale) == (600.0, 601.0, 0.1)
    assert abs(src.models_info[1].diameter_mm - 172.063) < 5e-4       # computed: no models_info.json
    assert "models_info.json not found" in capsys.readouterr().err


def test_custom_dataset_config_errors_name_file_and_field(tmp_path, ycbv_models):
    root = _custom_root(tmp_path, ycbv_models)
    cfg = root / "mybin" / "dataset.yaml"
    cfg.write_text("recipe: {scene: bin, camera_radius_m: [450, 1080]}\n")
    with pytest.raises(BopFormatError, match=r"dataset.yaml: recipe.camera_radius_m: .*metres"):
        open_dataset("mybin", bop_path=root)
    cfg.write_text("recipe: {scene: shelf}\n")
    with pytest.raises(BopFormatError, match=r"recipe.scene: expected one of bin, tabletop"):
        open_dataset("mybin", bop_path=root)
    cfg.write_text("recipe: {scene: bin, instanses: [1, 2]}\n")
    with pytest.raises(BopFormatError, match=r"recipe.instanses: unknown field"):
        open_dataset("mybin", bop_path=root)
    cfg.write_text("recipe: {scene: bin\n")
    with pytest.raises(BopFormatError, match=r"dataset.yaml: line \d+, column \d+: not valid YAML"):
        open_dataset("mybin", bop_path=root)
    cfg.write_text("symmetric_obj_ids: [5]\n")
    with pytest.raises(BopFormatError, match="object 5 is not among"):
        open_dataset("mybin", bop_path=root)


def test_known_dataset_under_a_bop_root_uses_its_files(tmp_path):
    models = load_preset("icbinplain").builtin_models          # a symmetric cup, as the real IC-BIN's
    shutil.copytree(models, tmp_path / "icbin" / "models")
    bop.save_camera(tmp_path / "icbin" / "camera.json",
                    bop.CameraIntrinsics.from_params(551.5, 540.0, 316.0, 244.0, 640, 480, 0.1))
    src = open_dataset("icbin", bop_path=tmp_path)
    assert not src.builtin and src.models_dir == tmp_path / "icbin" / "models"
    assert src.preset.camera.fx == 551.5 and src.preset.camera.depth_scale == 0.1
    assert src.split_dir("test") == tmp_path / "icbin" / "test"


def test_bop_path_env_and_missing_dataset_under_root(tmp_path, monkeypatch):
    monkeypatch.setenv("BOP_PATH", str(tmp_path))
    with pytest.raises(DatasetNotFoundError) as ei:
        open_dataset("ycbv")
    msg = str(ei.value)
    assert str(tmp_path / "ycbv" / "models") in msg and "ycbv_models.zip" in msg
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        open_dataset("icbin", bop_path=tmp_path / "missing")


def test_root_with_a_model_missing(tmp_path, ycbv_models):
    models = tmp_path / "ycbv" / "models"
    models.mkdir(parents=True)
    shutil.copy(ycbv_models / "obj_000001.ply", models)
    (models / "models_info.json").write_text(json.dumps({"1": json.loads(
        (ycbv_models / "models_info.json").read_text())["1"]}))
    with pytest.raises(DatasetNotFoundError, match=r"object 2 of dataset 'ycbv' has no model: .*obj_000002.ply"):
        open_dataset("ycbv", bop_path=tmp_path)
    assert np.isfinite(bop.load_models_info(models / "models_info.json")[1].diameter_mm)
