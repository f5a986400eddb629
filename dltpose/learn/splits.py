"""The one rule that holds data out for validation, for the radial network and the detector.

Whole scenes are held out (frames of one scene share objects, lighting and placement, so held-out
frames of a training scene would flatter the score): the last ``ceil(val_fraction * n)`` scenes by
id, at least one and at most ``n - 1``. With a single scene the same count is taken from its
images instead (the last ones by id); ``val_fraction`` 0 holds nothing out.
"""
from __future__ import annotations

import math
from typing import Sequence


def holdout_count(n: int, val_fraction: float) -> int:
    """How many of ``n`` items validate: ``ceil(val_fraction * n)`` clipped to [1, n - 1]; 0 when
    ``val_fraction`` is 0 or ``n < 2``."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if val_fraction == 0.0 or n < 2:
        return 0
    return min(n - 1, max(1, math.ceil(val_fraction * n)))


def split_scene_ids(scene_ids: Sequence[int], val_fraction: float) -> tuple[list[int], list[int]]:
    """(train, validation) scene ids: the last :func:`holdout_count` scenes by id validate.
    A single scene (or ``val_fraction`` 0) gives an empty validation list."""
    ids = sorted(int(s) for s in scene_ids)
    k = holdout_count(len(ids), val_fraction)
    return (ids[:-k], ids[-k:]) if k else (ids, [])


def split_images(keys: Sequence[tuple[int, int]], val_fraction: float) -> tuple[list[int], list[int]]:
    """(train, validation) indices into ``keys``, a list of (scene_id, im_id): whole scenes by
    :func:`split_scene_ids` when there are two or more, else the last images of the one scene."""
    idx = list(range(len(keys)))
    scenes = sorted({int(s) for s, _ in keys})
    if len(scenes) >= 2:
        _, held = split_scene_ids(scenes, val_fraction)
        held = set(held)
        return [i for i in idx if keys[i][0] not in held], [i for i in idx if keys[i][0] in held]
    k = holdout_count(len(keys), val_fraction)
    if not k:
        return idx, []
    order = sorted(idx, key=lambda i: keys[i])
    return sorted(order[:-k]), sorted(order[-k:])
