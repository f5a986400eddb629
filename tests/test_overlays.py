"""Pose overlays: the outline of the model's rendered silhouette, where the silhouette ends."""
from __future__ import annotations

import numpy as np

from dltpose.eval.depth_render import DepthRenderer
from dltpose.infer.outputs import EST_COLOUR, GT_COLOUR, draw_overlay


def _box(a: float, b: float, c: float):
    v = np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)], dtype=np.float64)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def test_the_outline_runs_along_the_silhouette_of_a_box():
    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    v, f = _box(20, 15, 10)
    r = DepthRenderer(v, f)
    t = np.array([0.0, 0.0, 500.0])
    img = np.full((120, 160, 3), 100, np.uint8)
    out = draw_overlay(img, K, [(r, np.eye(3), t, EST_COLOUR, "")], legend=False)
    # the silhouette is the front face (z = 490 mm): u in 80 +- 300 * 20 / 490, v in 60 +- 300 * 15 / 490
    u0, u1 = 80 - 300 * 20 / 490, 80 + 300 * 20 / 490
    v0, v1 = 60 - 300 * 15 / 490, 60 + 300 * 15 / 490
    changed = np.any(out != img, axis=2)
    rows, cols = np.nonzero(changed)
    assert len(rows) > 2 * ((u1 - u0) + (v1 - v0))                  # the whole boundary, about 2 px wide
    assert np.all(out[changed] == EST_COLOUR)
    d_edge = np.minimum.reduce([np.abs(cols - u0), np.abs(cols - u1), np.abs(rows - v0), np.abs(rows - v1)])
    assert d_edge.max() <= 2.5                                      # nothing away from the edges
    inner = (slice(int(v0) + 4, int(v1) - 3), slice(int(u0) + 4, int(u1) - 3))
    assert not changed[inner].any() and changed[int(round(v0)) + 1, 80]
    with_legend = draw_overlay(img, K, [(r, np.eye(3), t + [0, 0, 2000], GT_COLOUR, "")])
    assert np.any(with_legend[:40, :110] != img[:40, :110]) and np.any(np.all(with_legend == GT_COLOUR, axis=2))
