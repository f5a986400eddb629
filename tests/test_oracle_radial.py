"""``dltpose.infer --oracle-radial``: the training targets as the network's output. With oracle masks
the pose stage must then recover the ground truth (AR >= 0.99 without ICP on every built-in IC-BIN
object), which checks that the targets (channel order, canonical pose, units) and the pose stage
(DLT, RANSAC-Umeyama) agree."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dltpose.eval.__main__ import main as eval_main
from dltpose.infer.command import main as infer_main


@pytest.fixture(scope="module")
def oracle_scores(tiny_split, tmp_path_factory):
    out = tmp_path_factory.mktemp("oracle")
    csv = out / "oracle_icbin-test.csv"
    assert infer_main(["--oracle-radial", "--data", str(tiny_split), "--dataset", "icbin", "--split", "test",
                       "--no-icp", "--out", str(csv)]) == 0
    assert eval_main(["--results", str(csv), "--bop-path", str(tiny_split), "--out", str(out / "eval")]) == 0
    return json.loads((out / "eval" / "scores.json").read_text()), csv


def test_oracle_radial_maps_give_the_ground_truth_pose_without_icp(oracle_scores):
    scores, _ = oracle_scores
    per_obj = scores["per_object"]
    assert sorted(int(o) for o in per_obj) == [1, 2]            # the cup (continuous symmetry) and the carton
    for obj, s in per_obj.items():
        assert s["AR"] >= 0.99, (obj, s["AR"])
    assert scores["AR"] >= 0.99


def test_oracle_radial_needs_no_run_but_refuses_a_missing_split(tiny_split, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        infer_main(["--data", str(tiny_split), "--dataset", "icbin", "--out", str(tmp_path / "x_icbin-test.csv")])
    assert e.value.code == 2 and "--run is required" in capsys.readouterr().err
    from dltpose.errors import DatasetNotFoundError
    with pytest.raises(DatasetNotFoundError, match="nosuch"):
        infer_main(["--oracle-radial", "--data", str(tiny_split), "--dataset", "icbin", "--split", "nosuch",
                    "--out", str(tmp_path / "x_icbin-nosuch.csv")])


def test_oracle_targets_are_the_training_targets(tiny_split):
    """radial_target on the sample's own crop equals the sample's radial channels."""
    from dltpose.learn.crop import crop_box, crop_indices
    from dltpose.learn.samples import InstanceDataset
    ds = InstanceDataset(tiny_split / "icbin", "test", crop_size=64, augment=None)
    for i in (0, len(ds) - 1):
        s = ds[i]
        f = ds.frame(int(s["scene_id"]), int(s["im_id"]))
        visib = f.gt.instance == int(s["gt_id"]) + 1
        info = crop_indices(crop_box(visib, ds.pad), 64, *visib.shape, s["K"].numpy().astype(np.float64))
        got = ds.radial_target(int(s["scene_id"]), int(s["im_id"]), int(s["gt_id"]), info)
        assert np.array_equal(got, s["radial"].numpy())


def test_oracle_csv_poses_are_the_truth_to_1mm_and_half_a_degree(oracle_scores, tiny_split):
    """Known answers end to end: every pose of the oracle CSV, read back through the BOP reader,
    lies within 1 mm and 0.5 degrees of its instance's ground truth (for the cup, of the truth's
    canonical pose, which the targets are computed in), so crop -> image mapping, units and the
    R orientation of the CSV are right."""
    from dltpose.bop import layout
    from dltpose.bop.models_info import load_models_info
    from dltpose.bop.results import load_results
    from dltpose.bop.scene_gt import load_scene_gt
    from dltpose.geometry.canonical_pose import target_pose
    from dltpose.geometry.rotations import rotation_angle_deg
    _, csv = oracle_scores
    data = tiny_split / "icbin"
    infos = load_models_info(data / "models" / "models_info.json")
    ests = load_results(csv)
    assert len(ests) >= 4
    worst_t = worst_r = 0.0
    for e in ests:
        gt = load_scene_gt(layout.scene_gt_path(layout.scene_dir(data / "test", e.scene_id)))[e.im_id]
        g = min((g for g in gt if g.obj_id == e.obj_id), key=lambda g: float(np.linalg.norm(g.t_mm - e.t_mm)))
        R_g, t_g = target_pose(infos[e.obj_id], g.R, g.t_mm)
        worst_t = max(worst_t, float(np.linalg.norm(e.t_mm - t_g)))
        worst_r = max(worst_r, rotation_angle_deg(e.R, R_g))
    assert worst_t < 1.0 and worst_r < 0.5, (worst_t, worst_r)
