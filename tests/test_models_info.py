"""models_info.json from meshes: diameters of the real YCB-V scans and hand-checkable shapes."""
from __future__ import annotations

import json

import numpy as np
from scipy.spatial.distance import pdist

from conftest import run_module
from dltpose import bop
from dltpose.bop.ply import Mesh
from dltpose.datasets.models_info import compute_model_info, compute_models_info
from dltpose.geometry.shape import max_pairwise_distance


def test_real_ycbv_scans_give_bops_published_diameters(ycbv_models):
    infos = compute_models_info(ycbv_models)
    assert abs(infos[1].diameter_mm - 172.063) < 5e-4      # BOP: 172.063 mm (002_master_chef_can)
    assert abs(infos[2].diameter_mm - 269.573) < 5e-4      # BOP: 269.573 mm (003_cracker_box)
    ref = bop.load_models_info(ycbv_models / "models_info.json")
    for i in (1, 2):
        assert np.allclose(infos[i].min_mm, ref[i].min_mm, atol=1e-3)
        assert np.allclose(infos[i].size_mm, ref[i].size_mm, atol=1e-3)


def test_cube_diameter_is_side_times_sqrt3():
    s = 50.0
    corners = np.array([[x, y, z] for x in (-s / 2, s / 2) for y in (-s / 2, s / 2) for z in (-s / 2, s / 2)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    info = compute_model_info(Mesh(corners, faces))
    assert np.isclose(info.diameter_mm, s * np.sqrt(3), rtol=0, atol=1e-12)
    assert np.allclose(info.min_mm, -s / 2) and np.allclose(info.size_mm, s)


def test_diameter_equals_brute_force(rng):
    for pts in (rng.normal(size=(700, 3)) * [30, 60, 90], rng.normal(size=(200, 3)) * [30, 60, 0]):  # also flat
        assert np.isclose(max_pairwise_distance(pts), pdist(pts).max(), rtol=0, atol=1e-9)


def test_cli_writes_file_and_keeps_existing_symmetries(tmp_path, ycbv_models):
    models = tmp_path / "models"
    models.mkdir()
    for i in (1, 2):
        (models / f"obj_00000{i}.ply").write_bytes((ycbv_models / f"obj_00000{i}.ply").read_bytes())
    (models / "models_info.json").write_text(json.dumps({"1": {
        "diameter": 1.0, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 0, "size_y": 0, "size_z": 0,
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}))
    r = run_module("dltpose.models_info", "--models", str(models))
    assert r.returncode == 0, r.stderr
    assert "172.063" in r.stdout and "269.573" in r.stdout
    out = bop.load_models_info(models / "models_info.json")
    assert abs(out[1].diameter_mm - 172.063) < 5e-4 and out[1].symmetries_continuous and not out[2].is_symmetric
    r = run_module("dltpose.models_info", "--models", str(models), "--out", str(tmp_path / "x" / "info.json"))
    assert r.returncode == 0 and (tmp_path / "x" / "info.json").is_file()
