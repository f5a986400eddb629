"""Malformed input gets one clear error naming the file and the field, never a numpy traceback."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import run_module
from dltpose import bop
from dltpose.bop.ply import Mesh
from dltpose.errors import BopFormatError

R_ID = [1, 0, 0, 0, 1, 0, 0, 0, 1]


def write(tmp_path, name, obj) -> Path:
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


def raises(fn, *match: str) -> str:
    with pytest.raises(BopFormatError) as ei:
        fn()
    msg = str(ei.value)
    for m in match:
        assert m in msg, f"{m!r} not in {msg!r}"
    assert "\n" not in msg
    return msg


def test_truncated_json_names_file_and_position(tmp_path):
    p = write(tmp_path, "scene_gt.json", '{"0": [{"cam_R_m2c": [1, 0, 0, 0, 1')
    raises(lambda: bop.load_scene_gt(p), "scene_gt.json", "not valid JSON", "line 1", "truncated")


def test_missing_file(tmp_path):
    raises(lambda: bop.load_camera(tmp_path / "camera.json"), "camera.json", "file not found")


def test_missing_field(tmp_path):
    p = write(tmp_path, "scene_gt.json", {"0": [{"cam_R_m2c": R_ID, "cam_t_m2c": [0, 0, 1], "obj_id": 1},
                                                {"cam_R_m2c": R_ID, "obj_id": 2}]})
    raises(lambda: bop.load_scene_gt(p), "scene_gt.json", "image 0, instance 1", "'cam_t_m2c'", "missing field")


def test_wrong_shape(tmp_path):
    p = write(tmp_path, "scene_gt.json", {"4": [{"cam_R_m2c": R_ID[:8], "cam_t_m2c": [0, 0, 1], "obj_id": 1}]})
    raises(lambda: bop.load_scene_gt(p), "image 4, instance 0", "'cam_R_m2c'", "expected 9 numbers, got 8")
    p = write(tmp_path, "scene_camera.json", {"0": {"cam_K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}})
    raises(lambda: bop.load_scene_camera(p), "image 0", "'cam_K'", "expected 9 numbers, got 3")


def test_not_a_rotation_and_bad_types(tmp_path):
    p = write(tmp_path, "scene_gt.json", {"0": [{"cam_R_m2c": [2, 0, 0, 0, 2, 0, 0, 0, 2], "cam_t_m2c": [0, 0, 1],
                                                 "obj_id": 1}]})
    raises(lambda: bop.load_scene_gt(p), "'cam_R_m2c'", "not a rotation matrix")
    p = write(tmp_path, "scene_gt.json", {"0": [{"cam_R_m2c": R_ID, "cam_t_m2c": [0, 0, 1], "obj_id": "one"}]})
    raises(lambda: bop.load_scene_gt(p), "'obj_id'", "expected an integer")
    p = write(tmp_path, "scene_gt.json", {"x": []})
    raises(lambda: bop.load_scene_gt(p), "key 'x'", "image id")


def test_camera_and_models_info_fields(tmp_path):
    p = write(tmp_path, "camera.json", {"cx": 1, "cy": 2, "fy": 3, "width": 640, "height": 480})
    raises(lambda: bop.load_camera(p), "camera.json", "'fx'", "missing field")
    p = write(tmp_path, "camera.json", {"cx": 1, "cy": 2, "fx": -3, "fy": 3, "width": 640, "height": 480})
    raises(lambda: bop.load_camera(p), "'fx'", "positive")
    info = {"diameter": 100, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1}
    p = write(tmp_path, "models_info.json", {"1": {k: v for k, v in info.items() if k != "diameter"}})
    raises(lambda: bop.load_models_info(p), "models_info.json", "object 1", "'diameter'", "missing")
    p = write(tmp_path, "models_info.json", {"1": {**info, "symmetries_discrete": [[1] * 15]}})
    raises(lambda: bop.load_models_info(p), "symmetries_discrete[0]", "expected 16 numbers, got 15")


def test_object_without_model(tmp_path):
    m = Mesh(np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0], [0, 0, 50.0]]), np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    bop.write_ply(tmp_path / "obj_000001.ply", m)
    assert list(bop.load_models(tmp_path)) == [1]
    raises(lambda: bop.load_models(tmp_path, [1, 3]), "obj_000003.ply", "object 3 has no model")


def test_model_in_metres_is_refused(tmp_path):
    m = Mesh(np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]),
             np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    bop.write_ply(tmp_path / "obj_000001.ply", m)
    raises(lambda: bop.load_model(tmp_path / "obj_000001.ply"), "obj_000001.ply", "millimetres", "metres",
           "scale it by 1000")


def test_truncated_and_foreign_ply(tmp_path, ycbv_models):
    data = (ycbv_models / "obj_000002.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    raises(lambda: bop.read_ply(tmp_path / "cut.ply"), "cut.ply", "truncated")
    (tmp_path / "x.ply").write_text("solid cube\nfacet normal 0 0 1\n")
    raises(lambda: bop.read_ply(tmp_path / "x.ply"), "x.ply", "not a PLY file")


def _csv(tmp_path, lines: list[str]) -> Path:
    p = tmp_path / "dltpose_icbin-test.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "\n".join(lines) + "\n")
    return p


R_TXT = "1 0 0 0 1 0 0 0 1"


def test_results_csv_checks_like_the_bop_checker(tmp_path):
    ok = f"1,0,1,0.9,{R_TXT},0 0 500,0.3"
    raises(lambda: bop.load_results(_csv(tmp_path, [ok, f"1,0,2,0.9,{R_TXT},0 0 500"])), "line 3",
           "expected 7 comma-separated fields")
    raises(lambda: bop.load_results(_csv(tmp_path, [ok, f"1,0,2,0.5,{R_TXT},0 0 500,0.4"])), "line 3", "'time'",
           "one time per image")
    raises(lambda: bop.load_results(_csv(tmp_path, [ok, f"1,1,7,0.5,{R_TXT},0 0 500,0.4"]), known_obj_ids=[1, 2]),
           "line 3", "'obj_id'", "object 7 is not in this dataset")
    raises(lambda: bop.load_results(_csv(tmp_path, ["1,0,1,0.9,1 0 0 0 1 0 0 0 -1,0 0 500,0.3"])), "line 2", "'R'",
           "reflection")
    raises(lambda: bop.load_results(_csv(tmp_path, [f"1,0,1,0.9,{R_TXT},0 500,0.3"])), "line 2", "'t'",
           "expected 3 space-separated numbers")
    raises(lambda: bop.load_results(_csv(tmp_path, [f"1,0,1,high,{R_TXT},0 0 500,0.3"])), "'score'", "expected a number")
    p = tmp_path / "bad.csv"
    p.write_text("scene,im\n")
    raises(lambda: bop.load_results(p), "line 1", "expected the header")
    raises(lambda: bop.parse_results_filename("my_method_icbin-test.csv"), "METHOD_DATASET-SPLIT.csv")
    assert len(bop.load_results(_csv(tmp_path, [ok, f"1,0,2,0.5,{R_TXT},0 0 600,0.3"]))) == 2


def test_depth_png_must_be_16_bit(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((4, 4), np.uint8))
    raises(lambda: bop.read_depth(tmp_path / "d.png", 1.0), "d.png", "16-bit")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    raises(lambda: bop.read_mask(tmp_path / "junk.png"), "junk.png", "not a readable image")


def test_cli_error_is_one_line_and_exit_2(tmp_path):
    r = run_module("dltpose.models_info", "--models", str(tmp_path / "nowhere"))
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error:") and "nowhere" in r.stderr and "models folder not found" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    (tmp_path / "models").mkdir()
    bop.write_ply(tmp_path / "models" / "obj_000001.ply",
                  Mesh(np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]),
                       np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])))
    r = run_module("dltpose.models_info", "--models", str(tmp_path / "models"))
    assert r.returncode == 2 and "metres" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "models" / "models_info.json").exists()
