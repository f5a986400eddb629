"""The BOP files pinned to the format itself, not to our own round trip: what the writers produce
for a rotation that is not symmetric (R != R^T, so row- and column-major storage differ) compared
with hand-written text, and files written the way the official toolkit writes them (keys sorted as
strings, two-space indent, ``json.dumps(..., sort_keys=True)`` per entry, no trailing newline)
read into the right matrices, units and image ids."""
from __future__ import annotations

import numpy as np

from dltpose.bop.camera import SceneCamera, load_scene_camera, save_scene_camera
from dltpose.bop.results import PoseEstimate, load_results, save_results
from dltpose.bop.scene_gt import GtPose, load_scene_gt, save_scene_gt

# Rz(90) Ry(90), by hand: Ry(90) = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], Rz(90) = [[0, -1, 0],
# [1, 0, 0], [0, 0, 1]]; their product maps the model's x axis to -z and its y axis to -x.
R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
T_MM = np.array([12.5, -30.0, 750.25])


def test_r_is_not_symmetric_and_maps_the_axes_as_written():
    assert not np.allclose(R, R.T)
    assert np.allclose(R @ [1, 0, 0], [0, 0, -1]) and np.allclose(R @ [0, 1, 0], [-1, 0, 0])
    assert np.isclose(np.linalg.det(R), 1.0)


def test_scene_gt_json_is_row_major_and_mm(tmp_path):
    p = tmp_path / "scene_gt.json"
    save_scene_gt(p, {0: [GtPose(2, R, T_MM)], 10: [GtPose(1, np.eye(3), np.zeros(3))]})
    assert p.read_text() == (
        '{\n'
        '  "0": [{"cam_R_m2c": [0.0, -1.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0], '
        '"cam_t_m2c": [12.5, -30.0, 750.25], "obj_id": 2}],\n'
        '  "10": [{"cam_R_m2c": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], '
        '"cam_t_m2c": [0.0, 0.0, 0.0], "obj_id": 1}]\n'
        '}\n')


def test_scene_gt_as_the_toolkit_writes_it(tmp_path):
    p = tmp_path / "scene_gt.json"
    # keys sorted as strings ("10" before "2"), sort_keys inside, integers where the value is whole
    p.write_text('{\n'
                 '  "10": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 400], "obj_id": 1}],\n'
                 '  "2": [{"cam_R_m2c": [0, -1, 0, 0, 0, 1, -1, 0, 0], "cam_t_m2c": [12.5, -30, 750.25], '
                 '"obj_id": 2}, {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [1, 2, 3], "obj_id": 1}]\n'
                 '}')
    gt = load_scene_gt(p)
    assert list(gt) == [2, 10]
    assert gt[2][0].obj_id == 2 and np.array_equal(gt[2][0].R, R) and np.array_equal(gt[2][0].t_mm, T_MM)
    assert [g.obj_id for g in gt[2]] == [2, 1]                  # instance order = gt_id order
    # the pose maps model points to camera points in mm: the model's x axis tip, 10 mm out
    assert np.allclose(gt[2][0].R @ [10.0, 0, 0] + gt[2][0].t_mm, [12.5, -30.0, 740.25])


def test_scene_camera_json_as_written_and_as_the_toolkit_writes_it(tmp_path):
    K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
    p = tmp_path / "scene_camera.json"
    save_scene_camera(p, {3: SceneCamera(K, 0.1, R, T_MM)})
    assert p.read_text() == (
        '{\n'
        '  "3": {"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0], '
        '"cam_R_w2c": [0.0, -1.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0], "cam_t_w2c": [12.5, -30.0, 750.25], '
        '"depth_scale": 0.1}\n'
        '}\n')
    q = tmp_path / "tk_scene_camera.json"
    q.write_text('{\n'
                 '  "0": {"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0], '
                 '"cam_R_w2c": [0, -1, 0, 0, 0, 1, -1, 0, 0], "cam_t_w2c": [12.5, -30, 750.25], '
                 '"depth_scale": 0.1, "elev": 45, "mode": 0}\n'
                 '}')
    cam = load_scene_camera(q)[0]
    assert cam.K[0, 2] == 325.2611 and cam.K[1, 2] == 242.04899 and cam.K[0, 1] == 0.0   # cx, cy row-major
    assert np.array_equal(cam.R_w2c, R) and cam.depth_scale == 0.1
    assert cam.extra == {"elev": 45, "mode": 0}


def test_results_csv_as_written_and_as_bop_reads_it(tmp_path):
    p = tmp_path / "m_icbin-test.csv"
    save_results(p, [PoseEstimate(1, 7, 2, 0.875, R, T_MM, 0.25)])
    assert p.read_text() == ("scene_id,im_id,obj_id,score,R,t,time\n"
                             "1,7,2,0.875,0.0 -1.0 0.0 0.0 0.0 1.0 -1.0 0.0 0.0,12.5 -30.0 750.25,0.25\n")
    q = tmp_path / "n_icbin-test.csv"
    # as BOP's sample submissions hold them: R row-wise, t in mm, a time of -1 allowed
    q.write_text("scene_id,im_id,obj_id,score,R,t,time\n"
                 "48,1,1,0.9,0 -1 0 0 0 1 -1 0 0,12.5 -30 750.25,-1\n")
    (e,) = load_results(q)
    assert (e.scene_id, e.im_id, e.obj_id) == (48, 1, 1) and e.time_s == -1.0
    assert np.array_equal(e.R, R) and np.array_equal(e.t_mm, T_MM)
