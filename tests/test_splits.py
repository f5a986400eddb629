"""The one validation hold-out rule (dltpose.learn.splits), checked by hand-counted cases."""
from __future__ import annotations

import pytest

from dltpose.learn.splits import holdout_count, split_images, split_scene_ids


def test_count_is_the_ceiling_clipped_to_leave_training_data():
    assert holdout_count(12, 0.1) == 2            # ceil(1.2): the tiny preset's 2 of 12 scenes
    assert holdout_count(10, 0.2) == 2 and holdout_count(10, 0.25) == 3
    assert holdout_count(3, 0.01) == 1            # at least one
    assert holdout_count(2, 0.9) == 1             # at most n - 1
    assert holdout_count(1, 0.5) == 0 and holdout_count(5, 0.0) == 0
    with pytest.raises(ValueError):
        holdout_count(5, 1.0)


def test_last_scenes_by_id_validate():
    assert split_scene_ids([4, 0, 2, 1, 3], 0.4) == ([0, 1, 2], [3, 4])
    assert split_scene_ids([7], 0.5) == ([7], [])


def test_images_by_scene_or_within_the_one_scene():
    keys = [(s, i) for s in range(10) for i in range(3)]
    tr, va = split_images(keys, 0.2)
    assert {keys[i][0] for i in va} == {8, 9} and {keys[i][0] for i in tr} == set(range(8))
    tr, va = split_images([(0, i) for i in range(10)], 0.3)
    assert va == [7, 8, 9] and tr == list(range(7))
    assert split_images([(0, 0)], 0.5) == ([0], []) and split_images(keys, 0.0) == (list(range(30)), [])
    assert split_images([(0, 0), (1, 0)], 0.9) == ([0], [1])
    unordered = [(1, 5), (0, 2), (1, 1), (0, 9)]
    tr, va = split_images(unordered, 0.5)                  # scene 1 validates wherever its images are
    assert va == [0, 2] and tr == [1, 3]
