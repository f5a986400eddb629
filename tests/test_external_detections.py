"""Detections in the BOP challenge's format: COCO's compressed RLE, the file reader, and
``dltpose.infer --detections``, which must give the poses of ``--oracle-masks`` when the file
holds the ground-truth masks."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dltpose.bop import layout
from dltpose.bop.coco import counts_from_string, counts_to_string, rle_decode, rle_encode
from dltpose.bop.detections import ExternalDetection, load_detections, save_detections
from dltpose.bop.images import read_mask
from dltpose.bop.results import load_results
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.errors import BopFormatError
from dltpose.infer.command import main as infer_main


@pytest.mark.parametrize("counts, text", [
    ([3, 5], "35"),                    # one 5-bit group each, '0' + value
    ([100], "T3"),                     # 100 = 4 + 3 * 32: '0' + 4 + 32 (more follows), then '0' + 3
    ([10, 1, 2, 3], ":122"),           # from the fourth count on, the difference to two before: 3 - 1
    ([5, 10, 2, 1, 2], "5:2G0"),       # 1 - 10 = -9: group 23 with its sign bit, no more; 2 - 2 = 0
])
def test_compressed_rle_counts_by_hand(counts, text):
    assert counts_to_string(counts) == text
    assert counts_from_string(text) == counts


def test_compressed_rle_round_trips_random_masks(rng):
    for _ in range(20):
        m = rng.random((17, 23)) < rng.uniform(0.05, 0.95)
        rle = rle_encode(m)
        packed = {"counts": counts_to_string(rle["counts"]), "size": rle["size"]}
        assert np.array_equal(rle_decode(packed), m)
    with pytest.raises(ValueError, match="sum to"):
        rle_decode({"counts": "35", "size": [3, 3]})


def _gt_detections(split_dir, min_visib=0.1, time_s=0.05) -> list[ExternalDetection]:
    """The ground truth of a split as detections (the oracle's rule: visib_fract >= 0.1, score =
    visib_fract), masks as compressed RLE, boxes from scene_gt_info."""
    out = []
    for sid in layout.complete_scene_ids(split_dir):
        sdir = layout.scene_dir(split_dir, sid)
        gts, infos = load_scene_gt(layout.scene_gt_path(sdir)), load_scene_gt_info(layout.scene_gt_info_path(sdir))
        for im, poses in gts.items():
            for k, (p, inf) in enumerate(zip(poses, infos[im])):
                if inf.visib_fract < min_visib or inf.px_count_visib <= 0:
                    continue
                rle = rle_encode(read_mask(layout.mask_path(sdir, im, k, visib=True)))
                out.append(ExternalDetection(sid, im, p.obj_id, inf.visib_fract,
                                             {"counts": counts_to_string(rle["counts"]), "size": rle["size"]},
                                             list(inf.bbox_visib), time_s))
    return out


def test_detections_file_gives_the_oracle_masks_poses(tiny_split, tiny_run, tmp_path):
    dets = _gt_detections(tiny_split / "icbin" / "test")
    assert len(dets) >= 10
    f = tmp_path / "dets.json"
    save_detections(f, dets)
    doc = json.loads(f.read_text())
    assert isinstance(doc[0]["segmentation"]["counts"], str) and set(doc[0]) == {
        "scene_id", "image_id", "category_id", "score", "bbox", "segmentation", "time"}
    common = ["--run", str(tiny_run), "--data", str(tiny_split), "--dataset", "icbin", "--split", "test",
              "--no-icp", "--device", "cpu"]
    a, b = tmp_path / "oracle_icbin-test.csv", tmp_path / "ext_icbin-test.csv"
    assert infer_main([*common, "--oracle-masks", "--out", str(a)]) == 0
    assert infer_main([*common, "--detections", str(f), "--score-thresh", "0", "--out", str(b)]) == 0
    ea, eb = load_results(a), load_results(b)
    assert len(ea) == len(eb) >= 10
    for x, y in zip(ea, eb):
        assert (x.scene_id, x.im_id, x.obj_id) == (y.scene_id, y.im_id, y.obj_id)
        assert np.allclose(x.R, y.R, atol=1e-12) and np.allclose(x.t_mm, y.t_mm, atol=1e-9)
        assert x.score == pytest.approx(y.score)
        assert y.time_s >= 0.05                         # the file's detection time is added


def test_detections_file_errors_name_the_entry_and_field(tmp_path, tiny_split, tiny_run):
    good = {"scene_id": 0, "image_id": 0, "category_id": 1, "score": 0.9, "bbox": [0, 0, 2, 2],
            "segmentation": {"counts": [0, 4, 12], "size": [4, 4]}, "time": 0.1}
    cases = [({**good, "segmentation": None}, "entry 1 segmentation"),
             ({k: v for k, v in good.items() if k != "segmentation"}, "entry 1: missing segmentation"),
             ({**good, "image_id": "0"}, "entry 1 image_id"),
             ({**good, "segmentation": {"counts": [0, 4, 11], "size": [4, 4]}}, "entry 1 segmentation counts")]
    for bad, where in cases:
        p = tmp_path / "bad.json"
        p.write_text(json.dumps([good, bad]))
        with pytest.raises(BopFormatError, match=where) as e:
            load_detections(p)
        assert str(p) in str(e.value)
    p = tmp_path / "small.json"
    p.write_text(json.dumps([good]))                  # a 4 x 4 mask for a 160 x 120 image
    with pytest.raises(BopFormatError, match="segmentation size"):
        infer_main(["--run", str(tiny_run), "--data", str(tiny_split), "--dataset", "icbin", "--split", "test",
                    "--no-icp", "--device", "cpu", "--detections", str(p), "--out", str(tmp_path / "x_icbin-test.csv")])
