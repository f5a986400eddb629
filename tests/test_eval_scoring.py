"""BOP'19 scoring (dltpose.eval.scoring) on tiny hand-computed cases."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dltpose.bop.results import PoseEstimate
from dltpose.bop.scene_gt import GtInfo, GtPose
from dltpose.bop.targets import Target
from dltpose.eval.scoring import (MSPD_THS, MSSD_THS, VSD_TAUS, VSD_THS, EstimateErrors, GtEntry, format_table,
                                  greedy_match, gt_entries, score_all, select_estimates, targets_from_gt,
                                  vocap_auc)

INF = np.inf
DIAM = {1: 100.0, 2: 200.0}  # mm


def est(obj_id, gt_ids, *, score=1.0, est_id=0, im_id=0, vsd=None, mssd=None, mspd=None, add=None, adi=None):
    """EstimateErrors in scene 1; errors default to 0 (perfect) for every GT."""
    G = len(gt_ids)

    def arr(v, shape):
        return np.zeros(shape) if v is None else np.broadcast_to(np.asarray(v, dtype=float), shape).copy()

    return EstimateErrors(1, im_id, obj_id, est_id, score, np.asarray(gt_ids), arr(vsd, (G, 10)), arr(mssd, (G,)),
                          arr(mspd, (G,)), arr(add, (G,)), arr(adi, (G,)))


def gt(gt_id, obj_id=1, valid=True, im_id=0):
    return GtEntry(1, im_id, gt_id, obj_id, valid)


def score(gts, ests, width=640, sym=()):
    return score_all(gts, ests, DIAM, width, sym)


def info(visib):
    return GtInfo([0, 0, 1, 1], [0, 0, 1, 1], 10, 10, int(round(10 * visib)), visib)


def pose(obj_id):
    return GtPose(obj_id, np.eye(3), np.array([0.0, 0.0, 500.0]))


def test_thresholds_are_np_arange_values():
    assert len(VSD_TAUS) == len(VSD_THS) == len(MSSD_THS) == len(MSPD_THS) == 10
    assert VSD_THS[2] == 0.15000000000000002 and VSD_THS[6] == 0.35000000000000003  # arange, not 0.15 / 0.35
    assert MSSD_THS[0] == 0.05 and MSSD_THS[-1] == 0.5
    assert MSPD_THS == (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0)


def test_perfect_estimates_score_one_everywhere():
    gts = [gt(0, 1), gt(1, 2), gt(2, 1), gt(0, 1, im_id=5)]
    ests = [est(1, [0, 2], est_id=0, mssd=[0, 500]), est(1, [0, 2], est_id=1, mssd=[500, 0]),
            est(2, [1], est_id=2), est(1, [0], est_id=3, im_id=5)]
    s = score(gts, ests)
    assert s["AR"] == s["AR_VSD"] == s["AR_MSSD"] == s["AR_MSPD"] == 1.0
    assert s["ADD(-S)"] == s["ADD-S"] == 1.0
    assert s["AUC_ADD-S"] == pytest.approx(1.0) and s["AUC_ADD(-S)"] == pytest.approx(1.0)
    assert s["recalls"]["vsd"] == [[1.0] * 10] * 10
    assert s["recalls"]["mssd"] == [1.0] * 10 and s["recalls"]["mspd"] == [1.0] * 10
    assert s["n_targets"] == 4 and s["n_estimates"] == 4
    assert set(s["per_object"]) == {"1", "2"}
    assert s["per_object"]["1"]["n_targets"] == 3 and s["per_object"]["2"]["AR"] == 1.0
    json.dumps(s)  # JSON-ready


def test_one_of_two_gts_matched_gives_half():
    s = score([gt(0), gt(1)], [est(1, [0, 1], mssd=[0, INF], mspd=[0, INF], vsd=[[0], [1]], add=[0, INF],
                                   adi=[0, INF])])
    for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "ADD(-S)", "ADD-S"):
        assert s[k] == 0.5, k
    # AUC: errors [0, inf], n = 2: mrec [0, 0, 0.1], mpre [0, 0.5, 0.5] -> 10 * 0.1 * 0.5
    assert s["AUC_ADD-S"] == pytest.approx(0.5)


def test_error_equal_to_threshold_is_not_correct():
    # MSSD 5 mm / 100 mm = 0.05 = first threshold: wrong there, right at the 9 others.
    # MSPD 10 px at width 640: wrong at 5 and 10 px. VSD 0.05: wrong at th 0.05 for every tau.
    # ADD 10 mm = 0.1 x diameter: not below 0.1 x diameter.
    s = score([gt(0)], [est(1, [0], mssd=5.0, mspd=10.0, vsd=0.05, add=10.0, adi=10.0)])
    assert s["recalls"]["mssd"] == [0.0] + [1.0] * 9
    assert s["recalls"]["mspd"] == [0.0, 0.0] + [1.0] * 8
    assert s["recalls"]["vsd"] == [[0.0] + [1.0] * 9] * 10
    assert s["AR_MSSD"] == pytest.approx(0.9) and s["AR_MSPD"] == pytest.approx(0.8)
    assert s["AR_VSD"] == pytest.approx(0.9)
    assert s["AR"] == pytest.approx((0.9 + 0.9 + 0.8) / 3)
    assert s["ADD(-S)"] == 0.0 and s["ADD-S"] == 0.0
    assert score([gt(0)], [est(1, [0], add=9.99, adi=9.99)])["ADD(-S)"] == 1.0


def test_greedy_order_by_score_not_by_error():
    # A (score 0.9): GT0 0.08, GT1 0.32 (x diameter); B (0.5): GT0 0.02, GT1 never.
    # By score: at th 0.05 A matches nothing and B takes GT0; from th 0.1 on A takes GT0 (its lowest
    # error) although B is closer, and B is left without a GT -> recall 0.5 at every threshold.
    A = dict(mssd=[8.0, 32.0])
    B = dict(mssd=[2.0, INF])
    s = score([gt(0), gt(1)], [est(1, [0, 1], score=0.9, est_id=0, **A), est(1, [0, 1], score=0.5, est_id=1, **B)])
    assert s["recalls"]["mssd"] == [0.5] * 10
    # Swapped scores: B takes GT0 first, A then gets GT1 where 0.32 < th (0.35 .. 0.5): 6 x 0.5 + 4 x 1.
    s = score([gt(0), gt(1)], [est(1, [0, 1], score=0.5, est_id=0, **A), est(1, [0, 1], score=0.9, est_id=1, **B)])
    assert s["recalls"]["mssd"] == [0.5] * 6 + [1.0] * 4
    assert s["AR_MSSD"] == pytest.approx(0.7)


def test_equal_scores_keep_est_id_order_and_equal_errors_take_first_gt():
    # Both estimates equally close to both GTs: est_id 0 goes first and takes GT0 (first on ties).
    m = greedy_match(np.array([[1.0, 1.0], [1.0, 1.0]]), 2.0)
    assert m.tolist() == [0, 1]
    m = greedy_match(np.array([[1.0, 1.0], [0.5, 3.0]]), 2.0)
    assert m.tolist() == [0, -1]          # the second (closer to GT0) is left without a GT
    assert greedy_match(np.array([[2.0, np.nan]]), 2.0).tolist() == [-1]
    assert greedy_match(np.array([[5.0, INF]]), INF).tolist() == [0]
    assert greedy_match(np.array([[0.0, 0.0]]), 1.0, allowed=np.array([False, True])).tolist() == [1]
    # Score ties in score_all: est_id 0 wins GT0 even though it comes second in the list.
    first = est(1, [0], score=0.7, est_id=0, mssd=1.0)
    second = est(1, [0], score=0.7, est_id=1, mssd=INF)
    assert score([gt(0)], [second, first])["AR_MSSD"] == 1.0
    # est_id 0 (GT0 0.04, GT1 0.4) goes before est_id 1 (GT0 0.01) whatever the list order, takes GT0,
    # and est_id 1 is left out: 0.5 at every threshold (est_id 1 first would give 1.0 at 0.45 and 0.5).
    a = est(1, [0, 1], score=0.7, est_id=0, mssd=[4.0, 40.0])
    b = est(1, [0, 1], score=0.7, est_id=1, mssd=[1.0, INF])
    assert score([gt(0), gt(1)], [a, b])["recalls"]["mssd"] == [0.5] * 10
    assert score([gt(0), gt(1)], [b, a])["recalls"]["mssd"] == [0.5] * 10


def test_invalid_gt_is_not_counted_and_blocks_nothing():
    # GT0 invalid (e.g. visib < 0.1), GT1 valid. The estimate is far closer to GT0, but invalid GTs are
    # no candidates (pose_matching gets the validity mask), so it matches GT1 (6 mm < 0.1 x 100 mm).
    e = est(1, [0, 1], mssd=[1.0, 6.0], mspd=[1.0, 6.0], vsd=[[0.01], [0.1]], add=[1.0, 6.0], adi=[1.0, 6.0])
    s = score([gt(0, valid=False), gt(1)], [e])
    assert s["n_targets"] == 1
    assert s["ADD(-S)"] == 1.0
    assert s["recalls"]["mssd"] == [0.0] + [1.0] * 9       # 0.06 x diameter
    assert s["recalls"]["mspd"] == [0.0] + [1.0] * 9       # 6 px
    # Matching only the invalid GT gives nothing and counts nothing.
    s = score([gt(0, valid=False), gt(1)], [est(1, [0, 1], mssd=[0.0, INF], mspd=[0.0, INF], vsd=[[0], [1]],
                                                 add=[0.0, INF], adi=[0.0, INF])])
    assert s["AR"] == 0.0 and s["n_targets"] == 1 and s["AUC_ADD-S"] == 0.0


def test_select_estimates_keeps_top_inst_count_of_targets_only():
    R, t = np.eye(3), np.zeros(3)
    ests = [PoseEstimate(1, 0, 1, 0.5, R, t), PoseEstimate(1, 0, 1, 0.9, R, t), PoseEstimate(1, 0, 1, 0.7, R, t),
            PoseEstimate(1, 0, 2, 0.99, R, t),   # object 2 is no target of image 0
            PoseEstimate(1, 3, 1, 0.99, R, t),   # image 3 has no targets
            PoseEstimate(1, 1, 1, 0.8, R, t), PoseEstimate(1, 1, 1, 0.8, R, t), PoseEstimate(1, 1, 1, 0.8, R, t)]
    targets = [Target(1, 0, 1, 2), Target(1, 1, 1, 2), Target(1, 2, 1, 1)]
    sel = select_estimates(ests, targets)
    assert [i for i, _ in sel] == [1, 2, 5, 6]  # top 2 by score; ties in input order
    assert sel[0][1] is ests[1]
    with pytest.raises(ValueError):
        select_estimates(ests, [Target(1, 0, 1, 1), Target(1, 0, 1, 2)])


def test_mspd_rescaled_to_width_640():
    gts = [gt(0)]
    e = [est(1, [0], mspd=10.0)]
    assert score(gts, e, width=640)["recalls"]["mspd"] == [0.0, 0.0] + [1.0] * 8      # 10 px
    assert score(gts, e, width=1280)["recalls"]["mspd"] == [0.0] + [1.0] * 9         # 10 px x 0.5 = 5 px
    assert score(gts, e, width=320)["recalls"]["mspd"] == [0.0] * 4 + [1.0] * 6       # 20 px, not < 20
    assert score(gts, e, width={(1, 0): 1280})["AR_MSPD"] == pytest.approx(0.9)
    with pytest.raises(ValueError):
        score(gts, e, width={(1, 7): 640})


def test_vsd_recall_over_tau_and_threshold_grid():
    # One GT; VSD error 0.32 for the first 5 taus, 0.12 for the last 5. 0.32 is below 4 thresholds
    # (0.35 .. 0.5), 0.12 below 8 (0.15 .. 0.5): AR_VSD = (5 x 4 + 5 x 8) / 100 = 0.6.
    vsd = np.array([[0.32] * 5 + [0.12] * 5])
    s = score([gt(0)], [est(1, [0], vsd=vsd)])
    assert s["recalls"]["vsd"][0] == [0.0] * 6 + [1.0] * 4
    assert s["recalls"]["vsd"][9] == [0.0] * 2 + [1.0] * 8
    assert s["AR_VSD"] == pytest.approx(0.6)
    # Two GTs, the second missed: every cell halves.
    s = score([gt(0), gt(1)], [est(1, [0, 1], vsd=np.vstack([vsd, np.ones((1, 10))]))])
    assert s["AR_VSD"] == pytest.approx(0.3)
    assert s["AR"] == pytest.approx((0.3 + 0.5 + 0.5) / 3)


def test_add_or_adds_by_symmetry_and_per_object():
    # Object 1 (100 mm): ADD 30 mm, ADI 5 mm; object 2 (200 mm): ADD 15 mm, ADI 15 mm.
    gts = [gt(0, 1), gt(1, 2)]
    ests = [est(1, [0], est_id=0, add=30.0, adi=5.0), est(2, [1], est_id=1, add=15.0, adi=15.0)]
    s = score(gts, ests, sym=())
    assert s["ADD(-S)"] == 0.5 and s["ADD-S"] == 1.0
    s = score(gts, ests, sym={1})
    assert s["ADD(-S)"] == 1.0
    assert s["per_object"]["1"]["ADD(-S)"] == 1.0 and s["per_object"]["2"]["ADD(-S)"] == 1.0
    # AUC (m): object 1 ADD-S 0.005 -> n = 1, mrec [0, 0.005, 0.1], mpre [0, 1, 1] -> 1.0.
    assert s["per_object"]["1"]["AUC_ADD-S"] == pytest.approx(1.0)


def test_recall_pools_instances_and_per_object_recall():
    # Object 1: 3 valid GTs, 1 found; object 2: 1 valid GT, found. Dataset recall 2/4 (pooled), not
    # the mean of 1/3 and 1.
    gts = [gt(0, 1), gt(1, 1), gt(2, 1), gt(3, 2)]
    inf3 = [0.0, INF, INF]
    ests = [est(1, [0, 1, 2], est_id=0, mssd=inf3, mspd=inf3, vsd=np.array([[0.0], [1], [1]]), add=inf3, adi=inf3),
            est(2, [3], est_id=1)]
    s = score(gts, ests)
    assert s["AR"] == pytest.approx(0.5)
    assert s["per_object"]["1"]["AR_MSSD"] == pytest.approx(1 / 3)
    assert s["per_object"]["2"]["AR_MSSD"] == 1.0
    assert s["per_object"]["1"]["n_targets"] == 3 and s["per_object"]["1"]["n_estimates"] == 1
    # AUC: pooled errors [0, inf, inf, 0] (n = 4) -> 0.5; per object 1/3 and 1, mean 2/3.
    assert s["AUC_ADD-S"] == pytest.approx(0.5)
    assert s["AUC_ADD-S_mean_obj"] == pytest.approx((1 / 3 + 1) / 2)


def test_vocap_auc_hand_computed():
    # d = [0.01, 0.03], n = 3: mrec [0, .01, .03, .1], mpre [0, 1/3, 2/3, 2/3]
    # -> 10 x (0.01 / 3 + 0.02 x 2/3 + 0.07 x 2/3) = 10 x 0.19 / 3
    assert vocap_auc([0.03, INF, 0.01]) == pytest.approx(10 * 0.19 / 3)
    # One error of 0.05 m: mrec [0, .05, .1], mpre [0, 1, 1] -> 10 x 0.1 = 1 (the interval ending at
    # d_j takes acc_j, as in PoseCNN's VOCap).
    assert vocap_auc([0.05]) == pytest.approx(1.0)
    assert vocap_auc([0.05, INF]) == pytest.approx(0.5)
    assert vocap_auc([0.2, INF]) == 0.0       # > 0.1 m counts as missed
    assert vocap_auc([]) == 0.0
    assert vocap_auc([np.nan, 0.05]) == pytest.approx(0.5)


def test_targets_from_gt_counts_visible_instances():
    scene_gt = {3: {0: [pose(5), pose(2), pose(5), pose(7)], 1: [pose(2)]}}
    scene_gt_info = {3: {0: [info(0.5), info(0.1), info(0.09), info(0.0)], 1: [info(0.05)]}}
    t = targets_from_gt(scene_gt, scene_gt_info)
    # visib 0.1 counts (>=), 0.09 does not; object 7 and image 1 have no visible instance.
    assert t == [Target(3, 0, 5, 1), Target(3, 0, 2, 1)]
    assert targets_from_gt(scene_gt, scene_gt_info, min_visib=0.0) == [
        Target(3, 0, 5, 2), Target(3, 0, 2, 1), Target(3, 0, 7, 1), Target(3, 1, 2, 1)]


def test_gt_entries_validity():
    scene_gt = {1: {0: [pose(1), pose(1), pose(1), pose(4)], 2: [pose(1)]}}
    scene_gt_info = {1: {0: [info(0.3), info(0.05), info(0.8), info(0.9)], 2: [info(1.0)]}}
    targets = [Target(1, 0, 1, 2)]                    # image 2 has no targets: not included
    # BOP'19 (visib_gt_min = -1): the 2 most visible instances of object 1 (GT 2 and GT 0); GT 3 is
    # no target object.
    e = gt_entries(scene_gt, scene_gt_info, targets)
    assert [(g.im_id, g.gt_id, g.obj_id, g.valid) for g in e] == [
        (0, 0, 1, True), (0, 1, 1, False), (0, 2, 1, True), (0, 3, 4, False)]
    # inst_count 1 with equal visibility: the lower gt_id wins.
    eq = {1: {0: [pose(1), pose(1)]}}
    eqi = {1: {0: [info(0.5), info(0.5)]}}
    assert [g.valid for g in gt_entries(eq, eqi, [Target(1, 0, 1, 1)])] == [True, False]
    # visib_gt_min >= 0: target object and visib_fract >= it.
    e = gt_entries(scene_gt, scene_gt_info, [Target(1, 0, 1, 1)], visib_gt_min=0.1)
    assert [g.valid for g in e] == [True, False, True, False]
    # With targets from targets_from_gt both rules agree.
    t = targets_from_gt(scene_gt, scene_gt_info)
    assert [g.valid for g in gt_entries(scene_gt, scene_gt_info, t)] == \
           [g.valid for g in gt_entries(scene_gt, scene_gt_info, t, visib_gt_min=0.1)]


def test_estimate_referring_to_unknown_gt_is_an_error():
    with pytest.raises(ValueError, match="no GtEntry"):
        score([gt(0)], [est(1, [0, 1])])
    with pytest.raises(ValueError, match="shape"):
        score([gt(0)], [EstimateErrors(1, 0, 1, 0, 1.0, np.array([0]), np.zeros((1, 3)), np.zeros(1), np.zeros(1),
                                       np.zeros(1), np.zeros(1))])


def test_format_table_contains_the_numbers():
    gts = [gt(0, 1), gt(1, 1), gt(2, 2)]
    inf2 = [0.0, INF]
    ests = [est(1, [0, 1], est_id=0, mssd=inf2, mspd=inf2, vsd=np.array([[0.0], [1]]), add=inf2, adi=inf2),
            est(2, [2], est_id=1)]
    s = score(gts, ests)
    table = format_table(s)
    lines = table.splitlines()
    row1 = next(line for line in lines if line.split()[0] == "1")
    row_all = next(line for line in lines if line.split()[0] == "all")
    assert row1.split() == ["1"] + ["0.500"] * 7 + ["2"]
    assert row_all.split()[1] == f"{2 / 3:.3f}" and row_all.split()[-1] == "3"
    assert "AUC ADD-S" in lines[0] and "targets" in lines[0]
    assert "mean over objects" in table
