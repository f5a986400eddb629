"""datagen.render --ray-address: scenes fanned out as Ray tasks give the same bytes as one process,
resume, keep ray's import off the plain path, and refuse bad addresses or an output folder a worker
cannot see with one clear error line."""
from __future__ import annotations

import shutil
import socket
from pathlib import Path

import pytest

from conftest import run_module
from test_datagen_render import ARGS, digest, render

pytest.importorskip("ray")

RAY = ["--ray-address", "local", "--workers", "2"]


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """The reference: one process, no Ray; ray is never imported on this path."""
    out = tmp_path_factory.mktemp("plain")
    r = run_module("datagen.render", *ARGS, "--out", str(out), env={"PYTHONPROFILEIMPORTTIME": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    imported = {line.rsplit("|", 1)[-1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}
    assert "datagen.writer" in imported and "datagen.ray_backend" not in imported
    assert not any(m == "ray" or m.startswith("ray.") for m in imported)
    return out


@pytest.fixture(scope="module")
def with_ray(tmp_path_factory):
    out = tmp_path_factory.mktemp("ray")
    r = render(out, *RAY)
    assert "wrote 4 frames of 2 scenes" in r.stdout and "(summed over Ray workers)" in r.stdout
    assert "Ray cluster at local: 1 node, 2 CPUs" in r.stderr
    return out


def test_ray_gives_the_same_bytes_as_one_process(plain, with_ray):
    d = digest(with_ray)
    assert d == digest(plain)
    assert "icbin/train_pbr/000001/.complete" in d and "icbin/keypoints/obj_000001.json" in d


def test_ray_resume_skips_complete_scenes(plain, with_ray, tmp_path):
    out = tmp_path / "r"
    shutil.copytree(with_ray, out)
    done, redo = out / "icbin" / "train_pbr" / "000000", out / "icbin" / "train_pbr" / "000001"
    (redo / ".complete").unlink()                     # scene 1 was interrupted (the writer's
    (redo / ".incomplete").write_text("")             # marker of a scene in progress) ...
    (redo / "scene_gt.json").write_text("garbage")    # ... half-written
    before = {p: p.stat().st_mtime_ns for p in done.rglob("*")}
    r = render(out, *RAY)
    assert "1 of 2 scenes already complete" in r.stderr and "wrote 2 frames of 1 scenes" in r.stdout
    assert {p: p.stat().st_mtime_ns for p in done.rglob("*")} == before      # not rewritten
    assert digest(out) == digest(plain)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CLOSED_PORT = "127.0.0.1:CLOSED"     # replaced by a port that nothing listens on, when the test runs


@pytest.mark.parametrize("address, message", [
    (CLOSED_PORT, "cannot reach a Ray cluster at 127.0.0.1:"),
    ("nohost", "--ray-address must be 'local', 'auto', HOST:PORT"),
    ("10.0.0.1:99999", "port 99999 is not within 1-65535"),
])
def test_bad_address_is_one_error_line(tmp_path, address, message):
    if address == CLOSED_PORT:          # (not in the parameter list: test ids must be the same in every worker)
        address = f"127.0.0.1:{_closed_port()}"
    r = run_module("datagen.render", *ARGS, "--out", str(tmp_path / "o"), "--ray-address", address,
                   env={"RAY_ADDRESS": ""})
    assert r.returncode == 2, r.stderr[-2000:]
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0] and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()               # refused before anything was written


def test_parse_ray_address():
    from datagen.ray_backend import parse_ray_address
    assert parse_ray_address("local") == ("local", None)
    assert parse_ray_address("auto") == ("auto", None)
    assert parse_ray_address("head-1.cluster:6379") == ("head-1.cluster:6379", ("head-1.cluster", 6379))
    assert parse_ray_address("ray://10.0.0.5") == ("ray://10.0.0.5", ("10.0.0.5", 10001))
    assert parse_ray_address("[::1]:6379")[1] == ("::1", 6379)
    from dltpose.errors import DltposeError
    for bad in ("", "host", "host:", "host:port", "http://h:1", "h:0", "a b:1"):
        with pytest.raises(DltposeError):
            parse_ray_address(bad)


def test_ray_client_address_fails_clearly_without_a_server():
    import importlib.util
    from datagen.ray_backend import connect
    from dltpose.errors import DltposeError
    need = "ray\\[client\\]" if importlib.util.find_spec("grpc") is None else "cannot reach a Ray cluster at 127.0.0.1:"
    with pytest.raises(DltposeError, match=need):
        connect(f"ray://127.0.0.1:{_closed_port()}", 1, {})


def _job(out: Path):
    from datagen.job import Job
    return Job("icbin", None, str(out), "train_pbr", 5, 1, "pyrender", {}, 0.25)


def test_task_refuses_an_output_folder_it_cannot_see(tmp_path):
    from datagen.ray_backend import render_scene_task
    from dltpose.errors import DltposeError
    probe = tmp_path / "icbin" / "camera.json"
    with pytest.raises(DltposeError, match=f"worker on {socket.gethostname()} .*cannot see {probe}"):
        render_scene_task(_job(tmp_path), str(probe), "egl", 0)


def test_task_errors_reach_the_driver_as_one_line(tmp_path):
    """Through real Ray: a task's DltposeError is re-raised in the driver without Ray's traceback."""
    from datagen import ray_backend
    from dltpose.errors import DltposeError
    ray_backend.connect("local", 1, {})
    try:
        with pytest.raises(DltposeError) as info:
            ray_backend.run_scenes(_job(tmp_path), [0], tmp_path / "missing.json", "egl", 1, lambda s: None)
        assert "cannot see" in str(info.value) and "\n" not in str(info.value)
        with pytest.raises(DltposeError, match="exceeds the cluster's 1 CPUs"):
            ray_backend.run_scenes(_job(tmp_path), [0], tmp_path / "missing.json", "egl", 2, lambda s: None)
    finally:
        ray_backend.shutdown()


def test_driver_checks_that_worker_output_is_visible(tmp_path):
    from datagen.ray_backend import check_visible
    from dltpose.errors import DltposeError
    dirs = {0: tmp_path / "000000", 3: tmp_path / "000003"}
    with pytest.raises(DltposeError, match="2 scene.*not complete in .*shared by all Ray nodes"):
        check_visible(dirs, lambda d: False, wait_s=0)
    seen = []
    check_visible(dirs, lambda d: seen.append(d) or len(seen) > 2, wait_s=5)   # shows up after a retry
    assert len(seen) == 4
