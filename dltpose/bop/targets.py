"""The test targets: which object instances each test image is evaluated on.

``test_targets_bop19.json`` (BOP'19's 6D localisation task) lists ``{scene_id, im_id, obj_id,
inst_count}``; ``test_targets_bop24.json`` (BOP'24's detection tasks) lists only the images
``{scene_id, im_id}``, every annotated object of which is then a target
(:func:`dltpose.eval.scoring.targets_from_gt`). :func:`default_targets` is where a dataset's file
is looked for: beside the split folders, for every test split (``test``, ``test_primesense``, ...).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dltpose.bop.fields import as_int, field_name, require
from dltpose.bop.fileio import load_json, save_json
from dltpose.errors import BopFormatError


@dataclass(frozen=True, order=True)
class Target:
    """Evaluate ``inst_count`` instances of ``obj_id`` in image ``im_id`` of scene ``scene_id``."""
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int

    def to_json(self) -> dict[str, int]:
        # Key order as in BOP's published files.
        return {"im_id": self.im_id, "inst_count": self.inst_count, "obj_id": self.obj_id, "scene_id": self.scene_id}


#: The targets files a dataset may have, in the order they are looked for.
TARGETS_FILES = ("test_targets_bop19.json", "test_targets_bop24.json")


def default_targets(dataset_dir: str | Path, split: str) -> Path | None:
    """The dataset's own targets file for a test split (a split named ``test`` or ``test_*``):
    the first of :data:`TARGETS_FILES` in ``dataset_dir``; None for other splits or when absent."""
    if split != "test" and not split.startswith("test_"):
        return None
    for name in TARGETS_FILES:
        if (Path(dataset_dir) / name).is_file():
            return Path(dataset_dir) / name
    return None


def read_targets(path: str | Path) -> tuple[list[Target] | None, list[tuple[int, int]]]:
    """Read a targets file of either form: (the per-object targets, or None for a BOP'24 file
    that lists images only; the (scene_id, im_id) images, sorted). Entries of one file must all
    have the same form."""
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise BopFormatError(path, None, f"expected a JSON list of targets, got {type(data).__name__}")
    per_object = None
    out, images = [], set()
    for i, e in enumerate(data):
        where = f"target {i}"

        def get(k: str, minimum: int) -> int:
            return as_int(require(e, k, path, where), path, field_name(where, k), minimum)

        form = isinstance(e, dict) and ("obj_id" in e or "inst_count" in e)
        if per_object is None:
            per_object = form
        elif form != per_object:
            raise BopFormatError(path, where, "mixes BOP'19 entries (scene_id, im_id, obj_id, inst_count) with "
                                              "BOP'24 ones (scene_id, im_id)")
        sid, im = get("scene_id", 0), get("im_id", 0)
        images.add((sid, im))
        if form:
            out.append(Target(sid, im, get("obj_id", 0), get("inst_count", 1)))
    return (out if per_object or per_object is None else None), sorted(images)


def load_targets(path: str | Path) -> list[Target]:
    """Read a BOP'19 targets file (a JSON list of ``{scene_id, im_id, obj_id, inst_count}``); a
    BOP'24 file (images only) is an error here (use :func:`read_targets`)."""
    targets, _ = read_targets(path)
    if targets is None:
        raise BopFormatError(path, None, "lists images only (BOP'24 form): the objects come from the ground truth")
    return targets


def save_targets(path: str | Path, targets: list[Target]) -> None:
    save_json(path, [t.to_json() for t in targets])
