"""The built-in IC-BIN stand-in models: reproducible, watertight, in mm, and used as the fallback."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import run_module
from dltpose import bop
from dltpose.datasets import source as datasets
from dltpose.datasets.builtin_models import ICBIN_PLAIN_MODELS_DIR, make_coffee_cup, make_juice_carton, write_icbin_models
from dltpose.errors import DatasetNotFoundError
from dltpose.datasets.models_info import compute_model_info


def test_committed_models_are_what_the_generator_writes(tmp_path):
    write_icbin_models(tmp_path)
    for name in ("obj_000001.ply", "obj_000002.ply", "models_info.json"):
        assert (tmp_path / name).read_bytes() == (ICBIN_PLAIN_MODELS_DIR / name).read_bytes(), name


def closed_and_oriented(faces: np.ndarray) -> tuple[bool, bool]:
    """(every undirected edge has exactly two faces, every directed edge appears once)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    und = np.sort(directed, axis=1)
    _, und_counts = np.unique(und, axis=0, return_counts=True)
    _, dir_counts = np.unique(directed, axis=0, return_counts=True)
    return bool((und_counts == 2).all()), bool((dir_counts == 1).all())


@pytest.mark.parametrize("obj_id", [1, 2])
def test_models_are_watertight_genus0_outward(obj_id):
    m = bop.load_model(ICBIN_PLAIN_MODELS_DIR / f"obj_{obj_id:06d}.ply")
    closed, oriented = closed_and_oriented(m.faces)
    assert closed and oriented
    n_edges = len(m.faces) * 3 // 2
    assert len(m.vertices) - n_edges + len(m.faces) == 2             # Euler characteristic of a sphere
    a, b, c = (m.vertices[m.faces[:, k]] for k in range(3))
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6 > 0     # outward: positive enclosed volume
    assert np.allclose(0.5 * (m.vertices.min(0) + m.vertices.max(0)), 0, atol=1e-6)   # BOP frame: bbox-centred


def test_models_info_and_proportions():
    info = bop.load_models_info(ICBIN_PLAIN_MODELS_DIR / "models_info.json")
    for obj_id in (1, 2):
        fresh = compute_model_info(bop.load_model(ICBIN_PLAIN_MODELS_DIR / f"obj_{obj_id:06d}.ply"))
        assert np.isclose(fresh.diameter_mm, info[obj_id].diameter_mm, rtol=1e-9)
    cup, carton = info[1], info[2]
    # A paper coffee cup about 8.5 cm across the rim and 9.4 cm tall; a carton of 6 x 6 x 13.6 cm.
    assert np.allclose(cup.size_mm, [84.6, 84.6, 93.6], atol=0.1)
    assert np.allclose(carton.size_mm, [60.0, 60.0, 136.0], atol=0.1)
    assert 100 < cup.diameter_mm < 130 and 140 < carton.diameter_mm < 170
    assert cup.symmetries_continuous and np.allclose(cup.symmetries_continuous[0].axis, [0, 0, 1])
    assert not carton.is_symmetric


def _max_nn_distance(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree
    return float(cKDTree(b).query(a)[0].max())


def test_cup_is_a_surface_of_revolution_and_carton_is_not_symmetric():
    cup, carton = make_coffee_cup(), make_juice_carton()
    step = 2 * np.pi / 128 * 5                                         # a multiple of the cup's segment angle
    Rz = np.array([[np.cos(step), -np.sin(step), 0], [np.sin(step), np.cos(step), 0], [0, 0, 1]])
    assert _max_nn_distance(cup.vertices @ Rz.T, cup.vertices) < 1e-4
    for R in (np.diag([-1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([1.0, -1.0, -1.0])):  # pi turns
        assert _max_nn_distance(carton.vertices @ R.T, carton.vertices) > 5.0


def test_carton_print_tells_its_sides_apart():
    """The carton's colours are a linear field of the point (so triangles interpolate it exactly)
    and differ between a point and its image under the half turn about z (shape-symmetric but for
    the cap), so that the rendered carton is not ambiguous when the cap is hidden."""
    from scipy.spatial import cKDTree
    carton = make_juice_carton()
    v, c = carton.vertices, carton.colors.astype(np.float64)
    inside = (c > 0).all(1) & (c < 255).all(1)
    A = np.column_stack([v[inside], np.ones(inside.sum())])
    coef, *_ = np.linalg.lstsq(A, c[inside], rcond=None)
    assert np.abs(A @ coef - c[inside]).max() <= 1.0                   # linear up to rounding
    turned = v @ np.diag([-1.0, -1.0, 1.0]).T
    d, j = cKDTree(v).query(turned)
    body = d < 1e-3                                                    # vertices whose image is a vertex
    assert body.sum() > 8 and np.abs(c[body] - c[j[body]]).sum(1).min() > 30


def test_fallback_prints_one_line(capsys):
    datasets._noticed.clear()
    src = datasets.open_dataset("icbin")
    datasets.open_dataset("icbin")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "built-in stand-in models" in err[0] and "--bop-path" in err[0]
    assert src.builtin and src.models_dir == ICBIN_PLAIN_MODELS_DIR.parent.parent / "icbinprinted" / "models"
    assert src.obj_ids == [1, 2] and "icbinprinted" in err[0]           # the printed stand-ins


def test_other_datasets_without_root_say_what_to_download():
    with pytest.raises(DatasetNotFoundError) as ei:
        datasets.open_dataset("lmo")
    msg = str(ei.value)
    assert "ROOT/lmo/models/obj_000001.ply" in msg and "lmo_models.zip" in msg and "BOP_PATH" in msg


def test_dataset_info_command():
    r = run_module("dltpose.dataset_info", "--dataset", "icbin")
    assert r.returncode == 0, r.stderr
    assert "coffee_cup" in r.stdout and "juice_carton" in r.stdout and "built-in" in r.stdout
    assert len(r.stderr.strip().splitlines()) == 1
    r = run_module("dltpose.dataset_info", "--dataset", "ycbv")
    assert r.returncode == 2 and r.stderr.startswith("error:") and "Traceback" not in r.stderr
