"""pipelines.report on a hand-made RUN_DIR: the numbers it prints, embedded and linked images,
"not available" for missing parts, byte-identical output on a second run, the CLI."""
from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from conftest import copy_frames, run_module
from dltpose.bop.images import write_rgb
from dltpose.eval.scoring import MSPD_THS, MSSD_THS, VSD_TAUS, VSD_THS
from pipelines.report import PAPER_RESULTS, fmt_score, recall_curves, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _block(ar: float, vsd: float, mssd: float, mspd: float, add: float, n: int, base: float) -> dict:
    """One scores block; recalls rise linearly from ``base`` so the sweep is easy to check."""
    return {"AR": ar, "AR_VSD": vsd, "AR_MSSD": mssd, "AR_MSPD": mspd, "ADD(-S)": add, "ADD-S": add + 0.01,
            "AUC_ADD-S": 0.9012, "AUC_ADD(-S)": 0.8876,
            "recalls": {"vsd": [[base + 0.01 * i + 0.001 * j for j in range(10)] for i in range(10)],
                        "mssd": [base + 0.05 * j for j in range(10)], "mspd": [base + 0.04 * j for j in range(10)]},
            "n_targets": n, "n_estimates": n}


def make_scores(dataset: str, icp: bool) -> dict:
    """A scores.json as dltpose.eval writes it, with known, distinct numbers."""
    if icp:
        top, o1, o2 = (0.7341, 0.7012, 0.7523, 0.7488, 0.8111, 40, 0.3), (0.8123, 0.8, 0.8, 0.8, 0.9, 25, 0.4), \
            (0.6559, 0.6, 0.6, 0.6, 0.7, 15, 0.2)
    else:
        top, o1, o2 = (0.6127, 0.6, 0.6, 0.6, 0.7, 40, 0.2), (0.6981, 0.7, 0.7, 0.7, 0.8, 25, 0.3), \
            (0.4712, 0.5, 0.5, 0.5, 0.6, 15, 0.1)
    s = _block(*top)
    s["per_object"] = {"1": _block(*o1), "2": _block(*o2)}
    s["thresholds"] = {"vsd_tau": list(VSD_TAUS), "vsd": list(VSD_THS), "mssd_fraction_of_diameter": list(MSSD_THS),
                       "mspd_px_at_width_640": list(MSPD_THS), "add_fraction_of_diameter": 0.1, "auc_max_m": 0.1}
    s["meta"] = {"dataset": dataset, "split": "test", "models": "/x/models"}
    return s


@pytest.fixture(scope="module")
def frames(tiny_split, tmp_path_factory) -> Path:
    """One generated IC-BIN frame (OUT/icbin/train_pbr/000000/..., frame 0): the first frame of
    the shared tiny split, copied alone so that the report shows exactly one frame preview."""
    return copy_frames(tiny_split / "icbin", tmp_path_factory.mktemp("frames") / "icbin", "train_pbr", 0, [0])


def build_run(run: Path, frames: Path) -> Path:
    """A full RUN_DIR from small hand-made artefacts plus the generated frame."""
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.yaml").write_text("dataset: icbin\nbop_path: null\ntrain:\n  epochs: 3\n", encoding="utf-8")
    (run / "stages").mkdir()
    for i, (name, sec) in enumerate((("generate", 12.5), ("train", 100.0))):
        (run / "stages" / f"{i:02d}_{name}.json").write_text(json.dumps(
            {"name": name, "status": "done", "seconds": sec, "input_hash": "abcdef0123456789",
             "outputs": {"dir": f"{name}_out"}}), encoding="utf-8")
    m = run / "models" / "radial_all"
    m.mkdir(parents=True)
    kp = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]]
    (m / "model.json").write_text(json.dumps(
        {"kind": "dltpose-radialnet", "name": "radial_all", "dataset": "icbin", "obj_ids": [1, 2],
         "network": {"backbone": "resnet18", "n_keypoints": 4}, "crop_size": 128, "pad": 1.2,
         "objects": {"1": {"keypoints_mm": kp, "pairs": [], "symmetric": True, "diameter_mm": 100.0},
                     "2": {"keypoints_mm": kp, "pairs": [], "symmetric": False, "diameter_mm": 150.0}},
         "parameters": 1234567}), encoding="utf-8")
    hist = [{"epoch": e, "train_loss": 1.0 / e, "val_loss": 1.5 / e - 0.01, "lr": 1e-3, "step": 10 * e,
             "seconds": 5.0 * e} for e in (1, 2, 3)]
    torch.save({"history": hist}, m / "last.pt")
    for sub, icp in (("eval", True), ("eval_noicp", False)):
        (run / sub).mkdir()
        (run / sub / "scores.json").write_text(json.dumps(make_scores("icbin", icp)), encoding="utf-8")
    (run / "diagnosis").mkdir()
    (run / "diagnosis" / "diagnosis.json").write_text(json.dumps({"images": 1, "objects": {"1": {"predictors": {
        "network": {"radial_mae_mm_mean": 9.5, "AR": 0.5, "AR_noicp": 0.25}}}}}), encoding="utf-8")
    (run / "points").mkdir()
    pred = np.zeros((100, 3))
    true = pred + np.c_[np.arange(1, 101, dtype=float), np.zeros((100, 2))]     # errors 1 ... 100 mm
    np.savez(run / "points" / "000000_000000_000.npz", obj_id=2, obj_pts_mm=pred, true_obj_pts_mm=true)
    np.savez(run / "points" / "000000_000000_001.npz", obj_id=1, obj_pts_mm=pred)  # no ground truth
    (run / "overlays").mkdir()
    img = np.zeros((24, 32, 3), np.uint8)
    img[4:10, 4:20, 2] = 255
    write_rgb(run / "overlays" / "000000_000000.png", img)
    (run / "data").mkdir()
    shutil.copytree(frames, run / "data" / "icbin")
    (run / "pipeline.log").write_text("".join(f"line {i}\n" for i in range(50)), encoding="utf-8")
    return run


@pytest.fixture(scope="module")
def full(tmp_path_factory, frames):
    run = build_run(tmp_path_factory.mktemp("run") / "run", frames)
    page, md = write_report(run)
    return run, page, md


def _md_images(md_text: str) -> list[str]:
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md_text)


def test_numbers_and_headline(full):
    run, page, md = full
    assert page == run / "report.html" and md == run / "report.md"
    h, m = page.read_text(encoding="utf-8"), md.read_text(encoding="utf-8")
    for text in (h, m):
        for x in ("0.734", "0.613", "0.812", "0.656", "0.698", "0.471", "0.888"):   # AR, per-object AR, AUC
            assert x in text
        assert "icbin" in text and "built-in stand-in models" in text
        assert "112.5 s over 2 stages" in text                          # total time from the stages
    assert fmt_score(0.7341) == "0.734" and fmt_score(None) == "not recorded"
    # The numbers sit in the right rows.
    assert "| AR with ICP | 0.734 |" in m and "| AR without ICP | 0.613 |" in m
    assert "| 1 | 0.812 | 0.800 | 0.800 | 0.800 | 0.900 | 0.901 | 0.888 | 25 | not recorded |" in m
    assert "| 2 | 0.471 | 0.500 |" in m                                     # obj 2 without ICP
    assert "| AR | 0.734 | 0.613 | 0.839 | 0.698 |" in m                  # IC-BIN in the paper's Table 1
    assert "| AR_VSD | 0.701 | 0.600 | not recorded | not recorded |" in m
    assert "<td>AR with ICP</td><td>0.734</td>" in h                    # mixed column: left-aligned
    assert '<tr><td>1</td><td class="num">0.812</td>' in h
    assert "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|" in m   # numbers right (the paper column has one)
    # Surface errors 1 ... 100 mm: p50 = 50.5, 9 of 100 below 10 mm; obj 1 has no ground truth.
    assert "| 2 | 1 | 100 | 10.90 | 25.75 | 50.50 | 75.25 | 100.00 | 9.0 |" in m
    assert "1 of 2 instance files hold no ground-truth points" in m
    # Models, stages, log tail (last 30 of 50 lines), config.
    assert "| radial_all | icbin | 1, 2 | resnet18 | 4 | 128 | 1,234,567 | 3 | 0.4900 | 30.0 s |" in m
    assert "| total |  | 112.5 |" in m and "abcdef012345" in m
    assert "line 49" in m and "line 20" in m and "line 19" not in m and "line 19" not in h
    assert "<details>" in h and "epochs: 3" in h
    assert "not available" not in m and "not available" not in h


def test_images_embedded_and_linked(full):
    run, page, md = full
    h, m = page.read_text(encoding="utf-8"), md.read_text(encoding="utf-8")
    embedded = [base64.b64decode(x) for x in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', h)]
    links = _md_images(m)
    # recall sweep, one surface plot (obj 2), one training curve, one overlay, one frame preview
    assert len(embedded) == len(links) == 5
    names = [Path(x).name for x in links]
    assert names[0] == "recall_sweep.png" and "surface_error_obj_000002.png" in names
    assert "training_radial-all.png" in names and "overlay_000000_000000.png" in names
    for own in ("recall_sweep.png", "training_radial-all.png"):              # no Software/date chunks
        data = (run / "report_files" / own).read_bytes()
        assert b"Software" not in data and b"tIME" not in data
    assert "frame_icbin_000000_000000.png" in names
    for link, png in zip(links, embedded):
        assert not Path(link).is_absolute() and link.startswith("report_files/")
        f = run / link
        assert f.is_file() and f.read_bytes() == png and png.startswith(PNG_MAGIC)
    assert (run / links[names.index("overlay_000000_000000.png")]).read_bytes() == \
        (run / "overlays" / "000000_000000.png").read_bytes()
    assert "<link" not in h and "<script" not in h and "http" not in h.split("<body>")[0]   # self-contained


def test_second_run_same_bytes(full):
    run, page, md = full
    before = {p.relative_to(run): p.read_bytes() for p in [page, md, *sorted((run / "report_files").iterdir())]}
    (run / "report_files" / "stale.png").write_bytes(PNG_MAGIC)           # left by an older report
    write_report(run)
    after = {p.relative_to(run): p.read_bytes() for p in [page, md, *sorted((run / "report_files").iterdir())]}
    assert before == after
    assert not list(run.glob(".report*.tmp")) and not list((run / "report_files").glob(".*"))


def test_missing_parts_say_not_available(tmp_path):
    run = tmp_path / "empty"
    run.mkdir()
    page, md = write_report(run, title="Nothing yet")
    for text in (page.read_text(encoding="utf-8"), md.read_text(encoding="utf-8")):
        assert "Nothing yet" in text
        for reason in ("no config.yaml", "eval/scores.json", "eval_noicp/scores.json", "no points/*.npz",
                       "no models/*/model.json", "no overlays/*.png", "no data/*/train_pbr", "no stages/*.json",
                       "no pipeline.log", "no diagnosis/diagnosis.json"):
            assert f"not available: {reason}" in text or reason in text, reason
        assert text.count("not available") >= 10
    assert "data:image/png" not in page.read_text(encoding="utf-8")
    assert not (run / "report_files").exists() or not list((run / "report_files").iterdir())


def test_broken_parts_do_not_stop_the_report(tmp_path):
    run = tmp_path / "broken"
    (run / "eval").mkdir(parents=True)
    (run / "eval" / "scores.json").write_text("{not json", encoding="utf-8")
    (run / "models" / "m").mkdir(parents=True)
    card = {"kind": "dltpose-radialnet", "name": "m", "dataset": "icbin", "obj_ids": [1], "network": {},
            "crop_size": 64, "pad": 1.2, "objects": {"1": {"keypoints_mm": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
                                                           "diameter_mm": 50.0}}}
    (run / "models" / "m" / "model.json").write_text(json.dumps(card), encoding="utf-8")
    (run / "models" / "m" / "last.pt").write_bytes(b"not a checkpoint")
    (run / "models" / "n").mkdir(parents=True)
    (run / "models" / "n" / "model.json").write_text('{"name": "n"}', encoding="utf-8")     # no 'kind'...
    (run / "points").mkdir()
    (run / "points" / "a.npz").write_bytes(b"garbage")
    page, md = write_report(run)
    m = md.read_text(encoding="utf-8")
    assert re.search(r"AR with ICP \| not available: .*scores\.json", m)
    assert "not available: training curves of m:" in m
    assert re.search(r"not available: n: .*model\.json.*'kind'", m)
    assert m.split("## Surface-point accuracy (Fig. 5)")[1].lstrip().startswith("*not available:")
    assert page.is_file()


def test_paper_numbers_and_eval_dir(tmp_path):
    """Scores of another dataset in a separate folder: the paper's number for it is shown."""
    run, ev = tmp_path / "run", tmp_path / "elsewhere" / "ev"
    run.mkdir()
    ev.mkdir(parents=True)
    (ev / "scores.json").write_text(json.dumps(make_scores("lm", True)), encoding="utf-8")
    page, md = write_report(run, eval_dir=ev)
    m = md.read_text(encoding="utf-8")
    paper = yaml.safe_load(PAPER_RESULTS.read_text(encoding="utf-8"))
    assert "| AR in the paper (with / without ICP) | 0.865 / 0.825 |" in m      # LM in Table 1
    assert "| AR | 0.734 | not available | 0.865 | 0.825 |" in m
    assert paper["lm"]["with_icp"]["ADD(-S)"] == 0.999
    assert "not available: no " + str(tmp_path / "elsewhere" / "ev_noicp" / "scores.json") in m
    assert "| dataset | lm |" in m and "| split | test |" in m


def test_paper_results_file_holds_table_1():
    paper = yaml.safe_load(PAPER_RESULTS.read_text(encoding="utf-8"))
    # Table 1 of the paper (../shared/paper/README.md): Mean AR with and without ICP
    table1 = {"lm": (0.865, 0.825), "lmo": (0.800, 0.725), "ycbv": (0.909, 0.781), "tless": (0.839, 0.778),
              "tudl": (0.972, 0.968), "itodd": (0.722, 0.626), "hb": (0.929, 0.860), "icbin": (0.839, 0.698)}
    assert set(paper) == set(table1)
    metrics = {"AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "ADD(-S)", "AUC_ADD-S", "AUC_ADD(-S)"}
    for ds, (w, wo) in table1.items():
        e = paper[ds]
        assert set(e) == {"source", "setting", "with_icp", "without_icp", "per_object"}, ds
        assert set(e["with_icp"]) == set(e["without_icp"]) == metrics, ds
        assert (e["with_icp"]["AR"], e["without_icp"]["AR"]) == (w, wo), ds
        assert "arXiv:2504.07335, Table 1" in e["source"], ds
        others = {k: v for part in ("with_icp", "without_icp") for k, v in e[part].items() if k != "AR"}
        assert all(v is None or 0 <= v <= 1 for v in others.values()), ds
    # the mean over the seven core datasets (LM excluded): the table's 0.777 without ICP; with ICP
    # 0.859, where the table prints 0.839 (the file's header says so)
    core = [d for d in table1 if d != "lm"]
    assert round(sum(paper[d]["without_icp"]["AR"] for d in core) / 7, 3) == 0.777
    assert round(sum(paper[d]["with_icp"]["AR"] for d in core) / 7, 3) == 0.859
    assert "0.859 with ICP" in PAPER_RESULTS.read_text(encoding="utf-8")
    assert (paper["lmo"]["with_icp"]["ADD(-S)"], paper["lmo"]["without_icp"]["ADD(-S)"]) == (0.910, 0.836)
    assert (paper["ycbv"]["with_icp"]["AUC_ADD(-S)"], paper["ycbv"]["without_icp"]["AUC_ADD(-S)"]) == (0.974, 0.943)


def test_recall_curves_average_vsd_over_tau():
    s = make_scores("icbin", True)
    c = recall_curves(s)
    x, y = c["VSD"]
    assert x == list(VSD_THS)
    assert np.allclose(y, [0.3 + 0.045 + 0.001 * j for j in range(10)])      # mean over i of 0.01 i = 0.045
    assert c["MSSD"] == (list(MSSD_THS), s["recalls"]["mssd"]) and c["MSPD"][0] == list(MSPD_THS)


def test_cli(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    r = run_module("pipelines.report", "--run", str(run), "--title", "CLI run")
    assert r.returncode == 0, r.stderr
    assert "CLI run" in (run / "report.html").read_text(encoding="utf-8") and (run / "report.md").is_file()
    r = run_module("pipelines.report", "--run", str(tmp_path / "missing"))
    assert r.returncode == 2 and "error:" in r.stderr and "not found" in r.stderr


def test_diagnosis_section_shows_every_predictor_and_the_error_budget(tmp_path):
    run = tmp_path / "diag"
    (run / "diagnosis").mkdir(parents=True)
    pred = {"radial_mae_mm_mean": 13.25, "surface_error_mm": {"p50": 31.5}, "ransac_success": 0.25,
            "rotation_error_deg_p50": 87.75, "translation_error_mm_p50": 24.4, "spread_ratio_p50": 0.5,
            "rigid_residual_mm_p50": 21.0, "AR": 0.6391, "AR_noicp": 0.1072}
    oracle = {**pred, "radial_mae_mm_mean": 0.0, "surface_error_mm": {"p50": 0.0}, "ransac_success": 1.0,
              "AR": 0.999, "AR_noicp": 1.0}
    doc = {"images": 3, "objects": {"2": {"predictors": {"network": pred, "oracle": oracle}}},
           "error_budget": {"sigmas_mm": [1.0, 20.0], "objects": {"2": {
               "rows": {"oracle": {"AR_noicp": 1.0}, "noise-1mm": {"AR_noicp": 0.998},
                        "noise-20mm": {"AR_noicp": 0.7}, "network": {"AR_noicp": 0.1072}},
               "network_sigma_same_mae_mm": 16.6}}}}
    (run / "diagnosis" / "diagnosis.json").write_text(json.dumps(doc), encoding="utf-8")
    _, md = write_report(run)
    m = md.read_text(encoding="utf-8").split("## Diagnosis: the network beside baselines")[1].split("\n## ")[0]
    assert "3 test image(s)" in m
    assert "| 2 | network | 13.2 | 31.5 | 0.25 | 87.8 | 24.4 | 0.50 | 21.0 | 0.639 | 0.107 |" in m
    assert "| 2 | oracle | 0.0 | 0.0 | 1.00 |" in m
    assert "| 2 | 1.000 | 0.998 | 0.700 | 0.107 | 16.6 |" in m
