"""The staged pipeline (pipelines.train_from_synthetic, pipelines.evaluate_bop) on a micro
configuration: a full run and its records, a rerun that skips everything, a changed setting that
reruns only what depends on it, kill -9 in the middle of training and a resume that gives the
scores of an uninterrupted run, clear errors; plus the configuration, hashing, graph and
child-process rules on their own (fast, in process)."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from conftest import REPO
from pipelines import config as C
from pipelines.engine.graph import Plan, Stage, StageFailed, Step, execute, input_hashes, load_record
from pipelines.engine.runner import Console, RunLog, clean_line, run_command
from pipelines.stages import STAGE_NAMES, STAGES

# The tiny preset cut down to seconds per stage: 2 training frames, 1 test frame at 160x120,
# two epochs of two steps, on the plain stand-ins (dataset icbin: the folder names below).
MICRO = ["dataset=icbin", "render_train.scenes=2", "render_train.frames_per_scene=1", "render_train.image_scale=0.25",
         "render_test.scenes=1", "render_test.frames_per_scene=1", "render_test.image_scale=0.25",
         "train.epochs=1", "train.max_steps=2", "train.batch_size=4", "infer.overlays=false"]
RAN = re.compile(r"^\[pipeline\] \d+/\d+ (\w+): start", re.M)
SKIPPED = re.compile(r"^\[pipeline\] \d+/\d+ (\w+): up to date, skipped", re.M)
SUMMARY = re.compile(r"^AR (\d\.\d{3}) \(without ICP (\d\.\d{3})\); (report: (\S+)|no report written)$")


def _env() -> dict:
    e = dict(os.environ)
    e.pop("BOP_PATH", None)
    return e


def pipeline(*args: str, timeout: int = 400) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipelines.train_from_synthetic", *args], cwd=REPO,
                          capture_output=True, text=True, env=_env(), timeout=timeout)


def evaluate_bop(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipelines.evaluate_bop", *args], cwd=REPO, capture_output=True,
                          text=True, env=_env(), timeout=300)


def scores(path: Path) -> dict:
    """scores.json without what depends on time or on where the files are."""
    d = json.loads(path.read_text())
    d.pop("timings_s")
    meta = d.pop("meta")
    d["meta"] = {k: v for k, v in meta.items() if k not in ("results", "dataset_dir", "models", "eval_time_s",
                                                            "average_time_per_image_s")}
    return d


def report_available() -> bool:
    try:
        from pipelines.report import write_report  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def run_a(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """One complete micro run (every stage but the detector, which oracle masks replace)."""
    run = tmp_path_factory.mktemp("pipeline") / "a"
    r = pipeline("--out", str(run), *MICRO)
    assert r.returncode == 0, r.stderr[-3000:]
    return run, r


def _copy(run: Path, to: Path) -> Path:
    shutil.copytree(run, to, symlinks=True)
    return to


# --- whole runs ---------------------------------------------------------------------------------

def test_full_run_records_config_log_scores(run_a):
    run, r = run_a
    assert RAN.findall(r.stderr) == [s for s in STAGE_NAMES if s != "detector"]
    assert "4/9 detector: not needed (infer.oracle_masks is true)" in r.stderr
    for name in STAGE_NAMES:
        rec = json.loads((run / "stages" / f"{name}.json").read_text())
        assert rec["name"] == name and len(rec["input_hash"]) in (64, len("disabled"))
        if name == "detector":
            assert rec["status"] == "disabled"
            continue
        assert rec["status"] == "done" and rec["mode"] == "fresh" and rec["seconds"] > 0, rec
        for rel in rec["outputs"].values():
            assert not Path(rel).is_absolute() and (run / rel).exists(), (name, rel)
    assert (run / "data/icbin/train_pbr/000001/.complete").is_file()
    assert (run / "data_test/icbin/test/000000/.complete").is_file()
    # The resolved configuration: the preset with the overrides applied.
    cfg = C.load_preset("tiny")
    saved = C.build_config(saved=run / "config.yaml")
    assert saved["train"]["epochs"] == 1 and saved["render_train"]["scenes"] == 2
    assert saved["train"]["decoder_width"] == cfg["train"]["decoder_width"] == 16
    assert saved["train"]["precision"] == cfg["train"]["precision"] == "auto"
    # The log: one start/finish event per stage and the commands' own output.
    log = (run / "pipeline.log").read_text()
    for name in STAGE_NAMES[:3] + STAGE_NAMES[4:]:
        assert re.search(rf"stage {name}: start \(fresh", log) and re.search(rf"stage {name}: done in [\d.]+ s", log)
    assert "[render_train] wrote 2 frames of 2 scenes" in log
    assert "[train] [dltpose] all epoch 1/1: train" in log
    assert "[evaluate] AR " in log
    # The summary line agrees with scores.json.
    m = SUMMARY.match(r.stdout.strip().splitlines()[-1])
    assert m, r.stdout
    ar = json.loads((run / "eval/scores.json").read_text())["AR"]
    ar0 = json.loads((run / "eval_noicp/scores.json").read_text())["AR"]
    assert (float(m.group(1)), float(m.group(2))) == (round(ar, 3), round(ar0, 3))
    if report_available():
        assert m.group(4) == str(run / "report.html") and (run / "report.md").is_file()


def test_rerun_skips_every_stage(run_a):
    run, first = run_a
    before = {n: (run / "stages" / f"{n}.json").read_text() for n in STAGE_NAMES}
    t0 = time.perf_counter()
    r = pipeline("--out", str(run), *MICRO)
    assert r.returncode == 0, r.stderr
    assert time.perf_counter() - t0 < 30
    assert RAN.findall(r.stderr) == []
    assert SKIPPED.findall(r.stderr) == [s for s in STAGE_NAMES if s != "detector"]
    assert "9 stages: 0 ran, 8 up to date, 1 not needed" in r.stderr
    assert before == {n: (run / "stages" / f"{n}.json").read_text() for n in STAGE_NAMES}
    assert r.stdout.strip().splitlines()[-1] == first.stdout.strip().splitlines()[-1]
    # Without any option the saved configuration is continued: still nothing to do.
    r = pipeline("--out", str(run))
    assert r.returncode == 0 and RAN.findall(r.stderr) == [], r.stderr


@pytest.fixture(scope="module")
def run_c(run_a, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """A copy of run A continued with two training epochs instead of one."""
    run = _copy(run_a[0], tmp_path_factory.mktemp("pipeline") / "c")
    r = pipeline("--out", str(run), *MICRO, "train.epochs=2")
    assert r.returncode == 0, r.stderr[-3000:]
    return run, r


def test_changed_setting_reruns_only_what_depends_on_it(run_a, run_c):
    a, _ = run_a
    run, r = run_c
    assert RAN.findall(r.stderr) == ["train", "infer", "evaluate", "diagnose", "report"]
    assert SKIPPED.findall(r.stderr) == ["assets", "render_train", "render_test"]
    for name in ("assets", "render_train", "render_test"):
        assert (run / "stages" / f"{name}.json").read_text() == (a / "stages" / f"{name}.json").read_text()
    frame = "data/icbin/train_pbr/000000/rgb/000000.jpg"
    assert (run / frame).stat().st_mtime_ns == (a / frame).stat().st_mtime_ns        # not re-rendered
    assert load_record(run, "train")["input_hash"] != load_record(a, "train")["input_hash"]
    assert "epoch 2/2" in (run / "pipeline.log").read_text()
    assert C.build_config(saved=run / "config.yaml")["train"]["epochs"] == 2


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for k in children.get(todo.pop(), []):
            out.append(k)
            todo.append(k)
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _kill_and_check_no_survivor(proc: subprocess.Popen, wait_for) -> list[int]:
    """Wait until ``wait_for()``, SIGKILL ``proc`` alone, assert its descendants all die."""
    t0 = time.monotonic()
    while not wait_for():
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else "exited"
        assert time.monotonic() - t0 < 300, "timed out waiting"
        time.sleep(0.05)
    kids = _descendants(proc.pid)
    assert kids, "the process has no children to check"
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL              # killed by the signal, not finished
    t0 = time.monotonic()
    while any(_alive(k) for k in kids) and time.monotonic() - t0 < 15:
        time.sleep(0.1)
    survivors = [k for k in kids if _alive(k)]
    for k in survivors:                      # clean up before failing
        os.kill(k, signal.SIGKILL)
    assert not survivors, f"processes survived the pipeline: {survivors}"
    return kids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's")
def test_kill_9_during_training_then_resume_gives_the_same_scores(run_a, run_c, tmp_path):
    run = _copy(run_a[0], tmp_path / "b")
    args = ["--out", str(run), *MICRO, "train.epochs=2"]
    last = run / "models/all/last.pt"
    old = last.stat().st_mtime_ns
    proc = subprocess.Popen([sys.executable, "-m", "pipelines.train_from_synthetic", *args], cwd=REPO, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def first_epoch_saved() -> bool:        # a new last.pt: epoch 1 of 2 is done, epoch 2 is running
        rec = load_record(run, "train") or {}
        return rec.get("status") == "running" and last.is_file() and last.stat().st_mtime_ns != old

    try:
        _kill_and_check_no_survivor(proc, first_epoch_saved)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert load_record(run, "train")["status"] == "running"
    assert load_record(run, "infer") is None          # downstream records were withdrawn at the start
    r = pipeline(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    assert re.search(r"5/9 train: start \(resume, attempt 2", r.stderr)
    assert RAN.findall(r.stderr) == ["train", "infer", "evaluate", "diagnose", "report"]
    assert "all: resuming from models/all/last.pt after epoch 1" in (run / "pipeline.log").read_text()
    c = run_c[0]
    assert scores(run / "eval/scores.json") == scores(c / "eval/scores.json")
    assert scores(run / "eval_noicp/scores.json") == scores(c / "eval_noicp/scores.json")


def test_a_failing_stage_stops_the_pipeline_with_its_error_line(run_a, tmp_path):
    run = _copy(run_a[0], tmp_path / "f")
    missing = tmp_path / "nothing.pth"
    r = pipeline("--out", str(run), *MICRO, "train.backbone=resnet18", f"train.pretrained={missing}")
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: stage train failed (exit status 2): error: ") and str(missing) in last, last
    assert last.endswith(f"its output is in {run / 'pipeline.log'}")
    assert load_record(run, "train")["status"] == "failed" and load_record(run, "infer") is None
    assert "5/9 train: FAILED" in r.stderr and not (run / "stages/evaluate.json").exists()


def test_one_pipeline_per_run_folder(tmp_path):
    from dltpose.errors import DltposeError
    from pipelines.engine.graph import lock_run_dir
    held = lock_run_dir(tmp_path)
    try:
        with pytest.raises(DltposeError, match=rf"in use by another pipeline \(pid {os.getpid()}\)"):
            lock_run_dir(tmp_path)
    finally:
        held.close()
    lock_run_dir(tmp_path).close()


def test_unknown_override_key_exits_2_with_one_line(tmp_path):
    r = pipeline("--out", str(tmp_path / "x"), "train.epoch=3")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "error: unknown config key 'train.epoch' (train has: " + ", ".join(C.SCHEMA["train"]) + ")"]
    assert not (tmp_path / "x").exists()
    r = pipeline("--out", str(tmp_path / "x"), "train.epochs=many")
    assert r.returncode == 2 and r.stderr.strip() == "error: config key train.epochs: expected an integer, got 'many'"


def test_evaluate_bop_missing_root_says_what_to_download(run_a, tmp_path):
    run, _ = run_a
    r = evaluate_bop("--run", str(run), "--dataset", "icbin")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    for part in ("no BOP root", "icbin_base.zip", "icbin_models.zip", "icbin_test_bop19.zip",
                 "https://bop.felk.cvut.cz/datasets/", "ROOT/icbin/models/"):
        assert part in r.stderr
    root = tmp_path / "bop"
    (root / "icbin" / "test").mkdir(parents=True)
    r = evaluate_bop("--run", str(run), "--bop-path", str(root), "--dataset", "icbin", "--oracle-masks")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"no models in {root}/icbin/models" in r.stderr and f"no scenes in {root}/icbin/test" in r.stderr
    assert "icbin_models.zip, icbin_test_bop19.zip from https://bop.felk.cvut.cz/datasets/" in r.stderr
    assert f"unzip them into {root}" in r.stderr


def test_evaluate_bop_on_a_generated_split(run_a, tmp_path):
    """A datagen test split stands in for a BOP root: same images, networks and seed as the run's
    own evaluation, so the same scores."""
    run, _ = run_a
    out = tmp_path / "bop_eval"
    r = evaluate_bop("--run", str(run), "--bop-path", str(run / "data_test"), "--dataset", "icbin",
                     "--oracle-masks", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "test_targets_bop19.json not found (it comes with icbin_base.zip)" in r.stderr
    for name in ("infer", "evaluate", "report"):
        assert load_record(out, name)["status"] == "done"
    assert scores(out / "eval/scores.json") == scores(run / "eval/scores.json")
    assert scores(out / "eval_noicp/scores.json") == scores(run / "eval_noicp/scores.json")
    assert SUMMARY.match(r.stdout.strip().splitlines()[-1]), r.stdout
    if report_available():
        assert (out / "report.html").is_file()
        md = (out / "report.md").read_text()
        training = md.split("## Training", 1)[1].split("\n## ", 1)[0]       # the training run's curves
        assert "not available" not in training and "report_files/training_" in training, training
    r = evaluate_bop("--run", str(run), "--bop-path", str(run / "data_test"), "--dataset", "icbin",
                     "--oracle-masks", "--out", str(out))
    assert r.returncode == 0 and RAN.findall(r.stderr) == [], r.stderr


# --- configuration ------------------------------------------------------------------------------

def test_overrides_are_yaml_scalars_checked_against_the_schema():
    cfg = C.apply_overrides(C.defaults(), ["train.lr=1e-4", "infer.max_images=null", "train.per_dataset=true",
                                           "render_train.image_scale=1", "dataset=lmo"])
    assert cfg["train"]["lr"] == 1e-4 and isinstance(cfg["render_train"]["image_scale"], float)
    assert cfg["infer"]["max_images"] is None and cfg["train"]["per_dataset"] is True and cfg["dataset"] == "lmo"
    for bad, msg in (("train.epochs=2.5", "expected an integer"), ("train.epochs=0", "must be >= 1"),
                     ("train.backbone=vgg", "not one of"), ("train.per_dataset=3", "expected true or false"),
                     ("train.epochs=null", "must not be null"), ("trian.epochs=1", "unknown config key 'trian.epochs'"),
                     ("dataset.x=1", "dataset is a value"), ("train=3", "is a section"), ("epochs", "KEY=VALUE")):
        with pytest.raises(C.ConfigError, match=re.escape(msg)):
            C.apply_overrides(C.defaults(), [bad])
    with pytest.raises(C.ConfigError, match="multiple of 32"):
        C.resolve(C.apply_overrides(C.defaults(), ["train.crop_size=48"]))


def test_train_backbone_accepts_the_slim_resnets():
    from dltpose.learn.backbones import BACKBONES, SLIM_BACKBONES
    assert C.SCHEMA["train"]["backbone"].choices == BACKBONES
    for name in SLIM_BACKBONES:
        assert C.resolve(C.apply_overrides(C.defaults(), [f"train.backbone={name}"]))["train"]["backbone"] == name
    with pytest.raises(C.ConfigError, match=r"not one of .*resnet10-w0\.25"):
        C.apply_overrides(C.defaults(), ["train.backbone=resnet18-w0.3"])
    with pytest.raises(C.ConfigError, match="train.pretrained: .*torchvision backbones"):
        C.resolve(C.apply_overrides(C.defaults(), ["train.backbone=resnet18-w0.5", "train.pretrained=r18.pth"]))
    C.resolve(C.apply_overrides(C.defaults(), ["train.pretrained=r18.pth"]))          # torchvision's: fine


def test_config_files_layer_on_the_preset_and_round_trip(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("train: {epochs: 3}\nrender_train: {scenes: 4}\n")
    cfg = C.resolve(C.build_config(None, f, ["train.epochs=5"]))
    assert cfg["preset"] == "tiny" and cfg["train"]["epochs"] == 5 and cfg["render_train"]["scenes"] == 4
    C.save(cfg, tmp_path / "run")
    assert C.build_config(saved=tmp_path / "run" / "config.yaml") == cfg
    assert C.dump(cfg) == (tmp_path / "run" / "config.yaml").read_text()
    f.write_text("train: {epoch: 3}\n")
    with pytest.raises(C.ConfigError, match=r"mine.yaml: unknown config key 'train.epoch'"):
        C.build_config(None, f)
    with pytest.raises(C.ConfigError, match="unknown preset 'huge'"):
        C.build_config("huge")


def test_presets():
    assert set(C.available_presets()) == {"tiny", "small", "cpu30", "paper"}   # not paper_results.yaml
    t = C.resolve(C.load_preset("tiny"))
    assert t["render_train"]["renderer"] == "pyrender" and t["render_train"]["image_scale"] == 0.5
    assert 200 <= t["render_train"]["scenes"] * t["render_train"]["frames_per_scene"] <= 500
    assert 15 <= t["render_test"]["scenes"] * t["render_test"]["frames_per_scene"] <= 30
    assert t["render_test"]["seed"] != t["render_train"]["seed"]
    assert t["dataset"] == "icbin"                     # without a root: the printed rung, which learns on 2 cores
    assert (t["train"]["backbone"], t["train"]["decoder_width"], t["train"]["crop_size"]) == ("resnet18-w0.5", 16, 64)
    assert t["train"]["precision"] == "auto"           # bf16 where the CPU has it: the same AR as float32, faster
    assert t["infer"]["oracle_masks"] is True
    samples = t["train"]["epochs"] * t["train"]["max_steps"] * t["train"]["batch_size"]
    assert 5 * 60 <= samples / 120 <= 9 * 60           # at the measured 120-130 samples/s of the training loop
    p = C.resolve(C.load_preset("paper"))
    assert (p["train"]["backbone"], p["train"]["batch_size"], p["detector"]["backbone"]) == ("resnet152", 32, "resnet50")
    assert 200 <= p["train"]["epochs"] <= 250 and p["infer"]["oracle_masks"] is False
    assert p["render_train"]["scenes"] * p["render_train"]["frames_per_scene"] == 50_000
    s = C.resolve(C.load_preset("small"))
    assert s["render_test"]["renderer"] == ("blender" if C.blender_available() else "pyrender")
    # cpu30: the learning issue's accuracy run, a few thousand frames and <= 30 min of training.
    c = C.resolve(C.load_preset("cpu30"))
    assert 2000 <= c["render_train"]["scenes"] * c["render_train"]["frames_per_scene"] <= 5000
    assert c["render_test"]["seed"] != c["render_train"]["seed"] and c["infer"]["oracle_masks"] is True
    assert (c["train"]["decoder_width"], c["train"]["schedule"]) == (16, "cosine")    # the plain rung's curves
    assert c["train"]["epochs"] * c["train"]["max_steps"] * c["train"]["batch_size"] / 120 <= 30 * 60   # loop: 130 samples/s


def test_hashes_change_only_downstream_of_a_setting():
    base = C.resolve(C.load_preset("tiny"))
    h0 = input_hashes(STAGES, base)
    assert input_hashes(STAGES, base) == h0 and h0["detector"] == "disabled"

    def changed(*overrides):
        h = input_hashes(STAGES, C.resolve(C.apply_overrides(base, overrides)))
        return [s for s in STAGE_NAMES if h[s] != h0[s]]

    assert changed("train.epochs=3") == ["train", "infer", "evaluate", "diagnose", "report"]
    assert changed("render_test.seed=7") == ["render_test", "infer", "evaluate", "diagnose", "report"]
    assert changed("render_train.scenes=3") == ["render_train", "train", "infer", "evaluate", "diagnose", "report"]
    assert changed("assets.seed=1") == [s for s in STAGE_NAMES if s != "detector"]
    assert changed("infer.oracle_masks=false") == ["detector", "infer", "evaluate", "report"]
    assert changed("report.title=x") == ["report"]
    assert changed("diagnose.max_images=3") == ["diagnose", "report"]
    assert changed("diagnose.enabled=false") == ["diagnose", "report"]
    # How a stage runs is not what it makes: workers, GL, device, Cycles-only keys under pyrender.
    assert changed("train.workers=2", "render_train.workers=2", "render_train.gl=osmesa", "device=cpu",
                   "evaluate.workers=2", "render_train.samples=64") == []


# --- what the stages run ------------------------------------------------------------------------

def _plan(name: str, cfg: dict, run: Path, resume: bool = False):
    from pipelines.engine.graph import Context
    return next(s for s in STAGES if s.name == name).plan(Context(run, cfg, resume))


def _modules(plan) -> list:
    return [s.module for s in plan.steps]


def test_assets_detect_symmetries_only_when_models_info_records_none(tmp_path):
    from pipelines.stages import source_files
    tiny = C.resolve(C.load_preset("tiny"))
    p = _plan("assets", tiny, tmp_path)                 # built-in IC-BIN: the cup's symmetry is recorded
    assert _modules(p) == [None, "dltpose.keypoints"]
    assert set(source_files(tiny)) == {"models/obj_000001.ply", "models/obj_000002.ply", "models/models_info.json"}
    root = tmp_path / "bop"                             # a custom dataset without models_info.json
    (root / "parts" / "models").mkdir(parents=True)
    shutil.copyfile(REPO / "assets/icbin/models/obj_000002.ply", root / "parts/models/obj_000007.ply")
    custom = C.resolve(C.apply_overrides(tiny, ["dataset=parts", f"bop_path={root}"]))
    p = _plan("assets", custom, tmp_path)
    assert _modules(p) == [None, "dltpose.models_info", "dltpose.keypoints"]
    assert p.steps[1].args == ("--models", "assets/parts/models", "--symmetries")
    keep = C.apply_overrides(custom, ["assets.symmetries=keep"])
    assert _plan("assets", keep, tmp_path).steps[1].args == ("--models", "assets/parts/models")
    p.steps[0].call(RunLog(tmp_path / "log"))           # the copy
    assert (tmp_path / "assets/parts/models/obj_000007.ply").read_bytes() == \
        (root / "parts/models/obj_000007.ply").read_bytes()


def test_training_stages_resume_and_inference_picks_a_detector(tmp_path):
    cfg = C.resolve(C.apply_overrides(C.load_preset("small"), ["device=cpu"]))
    assert "--resume" not in _plan("train", cfg, tmp_path).steps[0].args
    assert _plan("train", cfg, tmp_path, resume=True).steps[0].args[-1] == "--resume"
    det = _plan("detector", cfg, tmp_path, resume=True).steps[0].args
    assert "--resume" not in det and det[det.index("--device") + 1] == "cpu"   # nothing saved yet: start over
    (tmp_path / "detector").mkdir()
    (tmp_path / "detector/last.pt").write_bytes(b"")
    assert _plan("detector", cfg, tmp_path, resume=True).steps[0].args[-1] == "--resume"
    inf = _plan("infer", cfg, tmp_path).steps[0].args
    assert "--oracle-masks" not in inf and inf[inf.index("--detector") + 1] == "detector/last.pt"
    (tmp_path / "detector/best.pt").write_bytes(b"")
    inf = _plan("infer", cfg, tmp_path).steps[0].args
    assert inf[inf.index("--detector") + 1] == "detector/best.pt" and "--also-without-icp" in inf
    r = _plan("render_test", cfg, tmp_path).steps[0].args
    assert r[r.index("--renderer") + 1] == cfg["render_test"]["renderer"]
    assert ("--samples" in r) == (cfg["render_test"]["renderer"] == "blender")


def test_train_augment_set_reaches_the_command_and_the_hash_only_when_set(tmp_path):
    base = C.resolve(C.apply_overrides(C.load_preset("tiny"), ["device=cpu"]))
    assert "augment_set" not in C.hashed_section(base, "train")      # runs made before the key keep their hashes
    assert "--augment-set" not in _plan("train", base, tmp_path).steps[0].args
    cfg = C.resolve(C.apply_overrides(base, ["train.augment_set=hue_deg=4, p_colour=0.5"]))
    args = list(_plan("train", cfg, tmp_path).steps[0].args)
    i = args.index("--augment-set")
    assert args[i + 1:i + 3] == ["hue_deg=4", "p_colour=0.5"]
    assert input_hashes(STAGES, cfg)["train"] != input_hashes(STAGES, base)["train"]
    with pytest.raises(C.ConfigError, match=re.escape("train.augment_set: augmentation config: unknown key(s) 'hue'")):
        C.apply_overrides(base, ["train.augment_set=hue=4"])
    with pytest.raises(C.ConfigError, match="train.augment: false turns off"):
        C.resolve(C.apply_overrides(base, ["train.augment_set=hue_deg=4", "train.augment=false"]))


def test_train_precision_reaches_the_command_and_the_hash_only_when_not_fp32(tmp_path):
    base = C.resolve(C.apply_overrides(C.load_preset("tiny"), ["device=cpu", "train.precision=fp32"]))
    assert "precision" not in C.hashed_section(base, "train")         # runs made before the key keep their hashes
    assert "--precision" not in _plan("train", base, tmp_path).steps[0].args
    cfg = C.resolve(C.apply_overrides(base, ["train.precision=bf16"]))
    args = list(_plan("train", cfg, tmp_path).steps[0].args)
    assert args[args.index("--precision") + 1] == "bf16"
    assert input_hashes(STAGES, cfg)["train"] != input_hashes(STAGES, base)["train"]
    assert "--precision" in _plan("train", C.resolve(C.apply_overrides(base, ["train.precision=auto"])), tmp_path).steps[0].args
    with pytest.raises(C.ConfigError, match="train.precision: 'fp16' is not one of fp32, bf16, auto"):
        C.apply_overrides(base, ["train.precision=fp16"])


def test_nproc_per_node_launches_training_through_torchrun(tmp_path):
    cfg = C.resolve(C.apply_overrides(C.load_preset("tiny"), ["device=cpu", "train.nproc_per_node=2"]))
    step = _plan("train", cfg, tmp_path, resume=True).steps[0]
    assert step.module == "torch.distributed.run"
    assert list(step.args[:5]) == ["--standalone", "--nproc-per-node", "2", "-m", "dltpose.train"]
    assert step.args[-1] == "--resume"
    one = _plan("train", C.resolve(C.apply_overrides(C.load_preset("tiny"), ["device=cpu"])), tmp_path).steps[0]
    assert one.module == "dltpose.train" and list(one.args) == list(step.args[5:-1])


# --- the graph, on toy stages -------------------------------------------------------------------

def _toy(run: Path, calls: list, fail: set):
    def stage(name, consumes):
        def plan(ctx):
            def do(log):
                calls.append((name, ctx.resume))
                if name in fail:
                    from dltpose.errors import DltposeError
                    raise DltposeError(f"{name} broke")
                (ctx.run_dir / f"{name}.txt").write_text(str(ctx.cfg[name]))
            return Plan([Step(call=do, label=name)], {"out": f"{name}.txt"}, [f"{name}.txt"])
        return Stage(name, consumes, lambda cfg: cfg[name], plan)
    return [stage("a", ()), stage("b", ("a",)), stage("c", ("b",))]


def test_graph_skips_resumes_forces_and_withdraws_downstream(tmp_path):
    calls: list = []
    fail: set = set()
    stages = _toy(tmp_path, calls, fail)
    cfg = {"a": 1, "b": 1, "c": 1}
    quiet = Console(open(os.devnull, "w"))
    with RunLog(tmp_path / "pipeline.log") as log:
        assert execute(tmp_path, cfg, stages, log, quiet).actions == {"a": "fresh", "b": "fresh", "c": "fresh"}
        assert execute(tmp_path, cfg, stages, log, quiet).actions == {"a": "skipped", "b": "skipped", "c": "skipped"}
        calls.clear()
        fail.add("b")
        with pytest.raises(StageFailed, match="stage b failed: b broke"):
            execute(tmp_path, {**cfg, "b": 2}, stages, log, quiet)
        assert load_record(tmp_path, "b")["status"] == "failed" and load_record(tmp_path, "c") is None
        fail.clear()
        out = execute(tmp_path, {**cfg, "b": 2}, stages, log, quiet)
        assert out.actions == {"a": "skipped", "b": "resume", "c": "fresh"}
        assert calls == [("b", False), ("b", True), ("c", False)]
        assert load_record(tmp_path, "b")["attempts"] == 2
        calls.clear()
        assert execute(tmp_path, {**cfg, "b": 2}, stages, log, quiet, from_stage="b").actions == \
            {"a": "skipped", "b": "fresh", "c": "fresh"}
        (tmp_path / "c.txt").unlink()                     # a missing output makes its stage rerun
        assert execute(tmp_path, {**cfg, "b": 2}, stages, log, quiet).actions["c"] == "fresh"
        with pytest.raises(Exception, match="not a stage"):
            execute(tmp_path, cfg, stages, log, quiet, from_stage="z")


# --- child processes ----------------------------------------------------------------------------

def test_clean_line_keeps_the_final_state_of_a_redrawn_line():
    assert clean_line("  0%|   | 0/4\r 50%|#  | 2/4\r100%|###| 4/4") == "100%|###| 4/4"
    assert clean_line("\x1b[Aloss 0.25\x1b[K   ") == "loss 0.25"
    assert clean_line("\r\r") == ""


def test_run_command_logs_output_and_returns_the_status(tmp_path):
    code = "import sys; print('out line'); sys.stderr.write('0%\\r100%\\n'); print('error: bad input'); sys.exit(3)"
    with RunLog(tmp_path / "pipeline.log") as log:
        res = run_command([sys.executable, "-c", code], log, "toy", Console(open(os.devnull, "w")))
    assert res.returncode == 3 and res.error_line() == "error: bad input"
    text = (tmp_path / "pipeline.log").read_text()
    assert "[toy] out line\n" in text and "[toy] 100%\n" in text and "0%" not in text.replace("100%", "")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's")
def test_kill_9_of_the_runner_kills_the_commands_workers_too(tmp_path):
    """The command's own child has no parent-death signal: only the guard's group kill stops it."""
    pidfile = tmp_path / "worker.pid"
    worker = ("import subprocess, sys, time; p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(300)']); "
              "open(sys.argv[1], 'w').write(str(p.pid)); time.sleep(300)")
    runner = textwrap.dedent(f"""
        import sys
        from pipelines.engine.runner import Console, RunLog, run_command
        run_command([sys.executable, "-c", {worker!r}, {str(pidfile)!r}], RunLog({str(tmp_path / 'log')!r}), "w",
                    Console(open("/dev/null", "w")))
    """)
    proc = subprocess.Popen([sys.executable, "-c", runner], cwd=REPO, start_new_session=True)
    try:
        kids = _kill_and_check_no_survivor(proc, lambda: pidfile.is_file() and pidfile.read_text().strip() != "")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert int(pidfile.read_text()) in kids            # guard, command and the command's worker


def test_assets_keep_the_built_in_models_records_without_symmetries(tmp_path):
    """The printed stand-ins record no symmetries (the print breaks the cup's): detecting them
    from the geometry would make the cup symmetric again."""
    cfg = C.resolve(C.apply_overrides(C.load_preset("tiny"), ["dataset=icbinprinted"]))
    assert _modules(_plan("assets", cfg, tmp_path)) == [None, "dltpose.keypoints"]
