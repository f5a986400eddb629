"""bench.render's steady-state rate, on hand-made frame times."""
import math

from bench.render import steady_rates


def scene(worker, first, times, wall):
    return {"worker": worker, "first": first, "frames": len(times), "frame_times": times, "wall_s": wall}


def test_steady_rate_counts_the_frames_while_every_worker_is_warm_and_busy():
    scenes = [scene("a", True, [1.0, 2.0], 2.0), scene("b", True, [1.5, 3.0], 3.0),
              scene("a", False, [3.0, 4.0, 5.0, 6.0], 4.0), scene("b", False, [3.5, 4.0, 4.5], 1.5)]
    out = steady_rates(scenes, 2)
    # From 3.0 (b's first scene done) to 4.5 (b's last frame): a's frame at 4.0, b's at 3.5, 4.0, 4.5.
    assert math.isclose(out["steady_frames_per_s"], 4 / 1.5)
    # 2 workers at 8/3 frames/s: 0.75 s a frame each; first scenes 2.0 - 1.5 and 3.0 - 1.5.
    assert math.isclose(out["warmup_s"], (0.5 + 1.5) / 2)


def test_steady_rate_is_nan_without_a_window_past_every_warm_up():
    one_scene_each = [scene("a", True, [1.0, 2.0], 2.0), scene("b", True, [1.5, 3.0], 3.0),
                      scene("a", False, [3.0, 4.0], 2.0)]
    assert math.isnan(steady_rates(one_scene_each, 2)["steady_frames_per_s"])
    assert math.isnan(steady_rates([], 1)["warmup_s"])
