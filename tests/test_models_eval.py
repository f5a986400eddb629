"""Evaluation models (``models_eval/``) for datasets without them: uniform remeshing that keeps
the surface, the shipped ones of the built-in models, and their use by the generator and the
evaluation."""
from __future__ import annotations

import shutil

import numpy as np

from conftest import run_module
from dltpose.bop import layout
from dltpose.bop.models import load_model
from dltpose.bop.ply import Mesh
from dltpose.datasets.builtin_models import ICBIN_PLAIN_MODELS_DIR
from dltpose.datasets.models_eval import ensure_models_eval, models_eval_dir, resample_for_eval
from dltpose.eval.evaluate import models_folder


def _box(a: float, b: float, c: float) -> Mesh:
    """A closed box of half extents a, b, c (mm): 8 vertices, 12 triangles, outward."""
    v = np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)], dtype=np.float64)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(v, f)


def test_a_box_is_remeshed_on_its_faces_with_uniform_edges():
    a, b, c = 40.0, 25.0, 10.0
    m = resample_for_eval(_box(a, b, c), edge_percent=5.0)
    diag = 2 * np.sqrt(a * a + b * b + c * c)
    V, F = m.vertices, m.faces
    assert len(V) > 100                                               # from 8
    on_face = np.isclose(np.abs(V), [a, b, c], atol=1e-6).any(axis=1)
    assert on_face.all() and np.all(np.abs(V) <= [a + 1e-6, b + 1e-6, c + 1e-6])    # every vertex on the box
    e = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2).ravel()
    assert abs(np.median(e) - 0.05 * diag) < 0.3 * 0.05 * diag        # edges near the target length
    cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert np.isclose(0.5 * np.linalg.norm(cross, axis=1).sum(), 8 * (a * b + b * c + a * c), rtol=1e-6)  # area
    assert np.all(np.einsum("ij,ij->i", cross, V[F].mean(axis=1)) > 0)        # still outward


def test_the_shipped_evaluation_models_are_the_remeshed_builtin_models(tmp_path):
    made = ensure_models_eval(ICBIN_PLAIN_MODELS_DIR, tmp_path)
    assert made == [1, 2]
    for i in made:
        p = layout.model_path(tmp_path, i)
        assert p.read_bytes() == layout.model_path(models_eval_dir(ICBIN_PLAIN_MODELS_DIR.parent), i).read_bytes()
        m, src = load_model(p), load_model(layout.model_path(ICBIN_PLAIN_MODELS_DIR, i))
        # within the rim-preserving bound of the remeshing: the bounding box moves by < 0.3 mm
        assert np.abs(m.vertices.min(0) - src.vertices.min(0)).max() < 0.3
        assert np.abs(m.vertices.max(0) - src.vertices.max(0)).max() < 0.3
    assert ensure_models_eval(ICBIN_PLAIN_MODELS_DIR, tmp_path) == []      # a cache: nothing made twice


def test_generated_data_carries_them_and_eval_makes_or_declines_them(tiny_split, tmp_path, capsys):
    assert models_folder(tiny_split / "icbin") == tiny_split / "icbin" / "models_eval"
    d = tmp_path / "custom"
    shutil.copytree(tiny_split / "icbin" / "models", d / "models")
    assert models_folder(d, make=False) == d / "models"
    assert "has no models_eval/: scoring on the rendering models" in capsys.readouterr().err
    assert not (d / "models_eval").exists()
    assert models_folder(d) == d / "models_eval"
    assert "made " in capsys.readouterr().err
    assert (d / "models_eval" / "models_info.json").read_bytes() == (d / "models" / "models_info.json").read_bytes()
    r = run_module("dltpose.datasets.models_eval", "--models", str(d / "models"))
    assert r.returncode == 0 and "already has its evaluation model" in r.stderr
