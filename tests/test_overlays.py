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


def _overlay_run(tmp_path, K, r):
    """A run folder holding only one overlay, drawn by draw_overlay: the estimate 500 mm away and
    the truth 2500 mm away (their outlines apart), with the legend."""
    from dltpose.bop.images import write_rgb
    from dltpose.infer.outputs import OVERLAY_COLOURS

    img = np.full((120, 160, 3), 100, np.uint8)
    est, gt = OVERLAY_COLOURS["estimate"][1], OVERLAY_COLOURS["truth"][1]
    out = draw_overlay(img, K, [(r, np.eye(3), np.array([0.0, 0, 2500]), gt, ""),
                                (r, np.eye(3), np.array([0.0, 0, 500]), est, "")])
    run = tmp_path / "run"
    (run / "overlays").mkdir(parents=True)
    write_rgb(run / "overlays" / "000000_000000.png", out)
    return run, out


def test_the_report_names_the_colours_the_overlay_draws(tmp_path):
    """The caption of the report's overlays names, for each role, the colour whose RGB the drawing
    puts on the pixels: the estimate's outline (the near box's silhouette edge, hand-computed)
    and the truth's (the far box's)."""
    from dltpose.infer.outputs import OVERLAY_COLOURS
    from pipelines.report import write_report

    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    r = DepthRenderer(*_box(20, 15, 10))
    run, out = _overlay_run(tmp_path, K, r)
    # near box's front face (z = 490): top edge at v = 60 - 300 * 15 / 490 = 50.8, centre column u = 80
    assert tuple(out[51, 80]) == (255, 0, 255) == OVERLAY_COLOURS["estimate"][1]
    # far box's front face (z = 2490): right edge at u = 80 + 300 * 20 / 2490 = 82.4, row v = 60
    assert tuple(out[60, 82]) == (0, 220, 0) == OVERLAY_COLOURS["truth"][1]
    assert OVERLAY_COLOURS["estimate"][0] == "magenta" and OVERLAY_COLOURS["truth"][0] == "green"
    page, md = write_report(run)
    for text in (page.read_text(encoding="utf-8"), md.read_text(encoding="utf-8")):
        assert "magenta: estimate, green: ground truth" in text
        assert "blue" not in text and "red:" not in text


def test_the_report_shows_overlays_at_full_resolution(tmp_path):
    """report.html shows an overlay 1:1 (no max-width scaling) and links its full-size file, which
    holds the overlay's own bytes."""
    import re

    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    run, _ = _overlay_run(tmp_path, K, DepthRenderer(*_box(20, 15, 10)))
    from pipelines.report import write_report

    page, _ = write_report(run)
    h = page.read_text(encoding="utf-8")
    links = re.findall(r'<figure class="full"><a href="([^"]+)"><img ', h)
    assert links == ["report_files/overlay_000000_000000.png"]
    assert (run / links[0]).read_bytes() == (run / "overlays" / "000000_000000.png").read_bytes()
    assert "figure.full img{max-width:none" in h
