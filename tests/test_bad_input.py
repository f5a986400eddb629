"""Bad input stops a command before its work, with one line that names the file: output folders
that cannot be written, truncated frame files before training, and what counts as a complete
scene (the writer's markers) for every reader."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import run_module
from dltpose.bop import layout
from dltpose.bop.images import write_rgb
from dltpose.bop.integrity import check_exr, check_jpeg, check_png
from dltpose.errors import BopFormatError


@pytest.mark.parametrize("kind", ["file", "under a file", "unwritable"])
def test_render_refuses_an_output_it_cannot_write(tmp_path, kind):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    out = {"file": a_file, "under a file": a_file / "sub", "unwritable": Path("/sys/dltpose_render_out")}[kind]
    if kind == "unwritable":
        try:
            Path("/sys/dltpose_probe").touch()
        except OSError:
            pass
        else:
            pytest.skip("/sys is writable here")
    r = run_module("datagen.render", "--dataset", "icbin", "--renderer", "pyrender", "--scenes", "1",
                   "--frames-per-scene", "1", "--image-scale", "0.25", "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and f"--out {out}" in lines[0]
    assert {"file": "is a file", "under a file": "which is a file", "unwritable": "cannot write"}[kind] in lines[0]
    assert a_file.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def _cut(src: Path, dst: Path, n: int) -> Path:
    dst.write_bytes(src.read_bytes()[:n])
    return dst


def test_file_checks_on_real_frames_and_cut_copies(tiny_split, tmp_path):
    scene = tiny_split / "icbin" / "train_pbr" / "000000"
    png, depth, exr = layout.mask_path(scene, 0, 0), layout.depth_path(scene, 0), layout.gt_exr_path(scene, 0)
    rgb = layout.rgb_path(scene, 0, ".jpg")                          # a train split's RGB is JPEG, as BOP's train_pbr
    assert check_jpeg(rgb) == check_png(png) == check_png(depth) == check_exr(exr) == (160, 120)   # --image-scale 0.25
    size = exr.stat().st_size
    for n, says in ((size - 1, "chunk"), (size // 2, "chunk"), (40, "header does not end")):
        with pytest.raises(BopFormatError, match=says) as e:
            check_exr(_cut(exr, tmp_path / "cut.exr", n))
        assert str(tmp_path / "cut.exr") in str(e.value)
    # the offset table written as zeros (a writer that never finished)
    b = bytearray(exr.read_bytes())
    header_end = b.index(b"scanlineimage") + len("scanlineimage") + 1
    b[header_end:header_end + 16] = bytes(16)
    (tmp_path / "zeros.exr").write_bytes(bytes(b))
    with pytest.raises(BopFormatError, match="offset table is not valid"):
        check_exr(tmp_path / "zeros.exr")
    with pytest.raises(BopFormatError, match="no closing IEND"):
        check_png(_cut(png, tmp_path / "cut.png", png.stat().st_size - 3))
    with pytest.raises(BopFormatError, match="not a PNG"):
        check_png(exr)
    write_rgb(tmp_path / "a.jpg", np.zeros((7, 13, 3), np.uint8))
    assert check_jpeg(tmp_path / "a.jpg") == (13, 7)                  # (width, height) from its frame header
    (tmp_path / "c.jpg").write_bytes(b"\xff\xd8" + bytes(100) + b"\xff\xd9\x00\x00")
    with pytest.raises(BopFormatError, match="start-of-frame"):
        check_jpeg(tmp_path / "c.jpg")
    (tmp_path / "b.jpg").write_bytes(b"\xff\xd8" + bytes(100))
    with pytest.raises(BopFormatError, match="end-of-image"):
        check_jpeg(tmp_path / "b.jpg")


def test_training_stops_at_once_on_a_truncated_exr(tiny_split, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_split, data)
    exr = layout.gt_exr_path(data / "icbin" / "train_pbr" / "000001", 1)
    _cut(exr, exr, exr.stat().st_size // 3)
    out = tmp_path / "run"
    r = run_module("dltpose.train", "--data", str(data), "--dataset", "icbin", "--backbone", "resnet18",
                   "--decoder-width", "8", "--crop-size", "32", "--epochs", "1", "--max-steps", "1", "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and str(exr) in lines[0] and "truncated OpenEXR" in lines[0]
    assert not out.exists()                               # nothing half-made


def test_one_definition_of_a_complete_scene(tiny_split, plain_icbin_root, tmp_path):
    """The writer's markers decide for every reader: a scene killed after scene_gt_info.json but
    before .complete (it still holds .incomplete) is incomplete for training, evaluation and the
    generator; a scene without either marker (an official BOP scene) is complete."""
    from dltpose.learn.samples import complete_scenes
    split = tmp_path / "icbin" / "train_pbr"
    shutil.copytree(tiny_split / "icbin", tmp_path / "icbin")
    for sid in (0, 1):
        d = layout.scene_dir(split, sid)
        assert (d / ".complete").is_file() and not (d / ".incomplete").exists()   # the writer's end state
    killed = layout.scene_dir(split, 1)
    (killed / ".complete").unlink()
    (killed / ".incomplete").write_text("")
    assert layout.scene_gt_info_path(killed).is_file()
    assert layout.complete_scene_ids(split) == [0] == complete_scenes(split)
    with pytest.raises(Exception, match=r"scene\(s\) \[1\] not found or incomplete"):
        complete_scenes(split, [1])
    bop_style = layout.scene_dir(split, 0)
    (bop_style / ".complete").unlink()
    assert layout.scene_is_complete(bop_style)
    (killed / ".incomplete").unlink()                 # neither marker: taken as a BOP scene
    assert layout.complete_scene_ids(split) == [0, 1]
    (bop_style / "scene_gt_info.json").unlink()
    assert layout.complete_scene_ids(split) == [1]
    # the generator redoes the scene it finds incomplete, and keeps the one it finds complete
    shutil.rmtree(tmp_path / "icbin")
    shutil.copytree(tiny_split / "icbin", tmp_path / "icbin")
    (killed / ".complete").unlink()
    (killed / ".incomplete").write_text("")
    before = layout.scene_dir(split, 0).joinpath(".complete").read_bytes()
    r = run_module("datagen.render", "--dataset", "icbin", "--bop-path", str(plain_icbin_root), "--renderer",
                   "pyrender", "--scenes", "2", "--frames-per-scene", "2", "--image-scale", "0.25", "--seed", "4",
                   "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "1 of 2 scenes already complete" in r.stderr
    assert (killed / ".complete").is_file() and not (killed / ".incomplete").exists()
    assert layout.scene_dir(split, 0).joinpath(".complete").read_bytes() == before
    a = np.frombuffer(layout.image_path(killed, 1).read_bytes(), np.uint8)
    b = np.frombuffer(layout.image_path(layout.scene_dir(tiny_split / "icbin" / "train_pbr", 1), 1).read_bytes(), np.uint8)
    assert np.array_equal(a, b)                            # redone, byte for byte (the same seed)


def test_output_file_and_folder_checks(tmp_path):
    from dltpose.cli import check_output_dir, check_output_file
    from dltpose.errors import DltposeError
    (tmp_path / "f").write_text("x")
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()                       # checked, not made
    assert check_output_file(tmp_path / "new" / "r_icbin-test.csv").name == "r_icbin-test.csv"
    with pytest.raises(DltposeError, match="is a folder; give a file name"):
        check_output_file(tmp_path, "--out")
    with pytest.raises(DltposeError, match=r"--csv .*x\.csv: its folder .*f is a file, not a folder"):
        check_output_file(tmp_path / "f" / "x.csv", "--csv")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]   # the probes left nothing
