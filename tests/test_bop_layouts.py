"""The official BOP test-set layouts end to end: ``pipelines.evaluate_bop`` on a T-LESS-like
``test_primesense`` (camera_primesense.json, models_eval/), an ITODD-like gray split with BOP'24
targets and a YCB-V-like split (camera_uw.json, per-image depth_scale), each made from the tiny
generated test split (:func:`conftest.official_test_set`); its scores must equal ``dltpose.eval``'s
on the same CSV, and its CSV must be named and filled as BOP's submission system wants."""
from __future__ import annotations

import json

import pytest

from conftest import OFFICIAL_TEST_LAYOUTS, official_test_set, run_module
from dltpose.bop import layout
from dltpose.bop.results import load_results
from dltpose.bop.targets import read_targets
from dltpose.eval.__main__ import main as eval_main


@pytest.mark.parametrize("name", sorted(OFFICIAL_TEST_LAYOUTS))
def test_evaluate_bop_on_an_official_layout_scores_as_dltpose_eval(name, tiny_split, tiny_run, tmp_path):
    split, cameras, image_form, targets_file, _, models_eval = OFFICIAL_TEST_LAYOUTS[name]
    root = tmp_path / "bop"
    d = official_test_set(tiny_split / "icbin", root, name)
    assert not (d / "camera.json").exists() or cameras == ("camera.json",)
    assert layout.dataset_camera_path(d, split) == d / cameras[0]
    out = tmp_path / "ev"
    r = run_module("pipelines.evaluate_bop", "--run", str(tiny_run), "--bop-path", str(root), "--dataset", name,
                   "--split", split, "--oracle-masks", "--no-points", "--no-overlays", "--device", "cpu",
                   "--out", str(out))
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    csv = out / "results" / f"dltpose_{name}-test.csv"            # BOP's submission name, whatever the folder
    assert csv.is_file() and (out / "results" / f"dltpose-noicp_{name}-test.csv").is_file()
    ests = load_results(csv)
    _, images = read_targets(d / targets_file)
    assert ests and {(e.scene_id, e.im_id) for e in ests} <= set(images)
    assert len({(e.scene_id, e.im_id) for e in ests}) == len(images)      # every target image, no other
    got = json.loads((out / "eval" / "scores.json").read_text())
    assert eval_main(["--results", str(csv), "--bop-path", str(root), "--dataset", name, "--split", split,
                      "--out", str(tmp_path / "direct")]) == 0
    want = json.loads((tmp_path / "direct" / "scores.json").read_text())
    for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "n_targets"):
        assert got[k] == want[k], k
    per_object, _ = read_targets(d / targets_file)
    if per_object is not None:                                      # BOP'19: its instance counts
        assert got["n_targets"] == sum(t.inst_count for t in per_object)
    # a release's models_eval/ is used; a dataset without one gets it made beside its models
    assert got["meta"]["models"] == str(d / "models_eval") and (d / "models_eval" / "obj_000001.ply").is_file()
    assert models_eval or "made " in (out / "pipeline.log").read_text()      # the evaluation stage's note
    report = (out / "report.md").read_text(encoding="utf-8")
    paper = {"tless": "0.839 / 0.778", "itodd": "0.722 / 0.626", "ycbv": "0.909 / 0.781"}[name]
    assert f"| AR in the paper (with / without ICP) | {paper} |" in report


def test_evaluate_bop_names_a_bad_file(tiny_split, tiny_run, tmp_path):
    root = tmp_path / "bop"
    d = official_test_set(tiny_split / "icbin", root, "ycbv")
    targets = d / "test_targets_bop19.json"
    doc = json.loads(targets.read_text())
    doc[1] = {"scene_id": doc[1]["scene_id"], "im_id": doc[1]["im_id"]}      # a BOP'24 entry among BOP'19 ones
    targets.write_text(json.dumps(doc))
    r = run_module("pipelines.evaluate_bop", "--run", str(tiny_run), "--bop-path", str(root), "--dataset", "ycbv",
                   "--oracle-masks", "--out", str(tmp_path / "ev"))
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert str(targets) in r.stdout + r.stderr and "mixes BOP'19 entries" in r.stdout + r.stderr
    (d / "models" / "models_info.json").unlink()
    r = run_module("pipelines.evaluate_bop", "--run", str(tiny_run), "--bop-path", str(root), "--dataset", "ycbv",
                   "--oracle-masks", "--out", str(tmp_path / "ev2"))
    assert r.returncode == 2 and "models_info.json not found" in r.stderr and "ycbv_models.zip" in r.stderr
