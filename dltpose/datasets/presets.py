"""Dataset presets: what a dataset is, its test camera, and the synthetic-scene recipe.

The presets are data: one YAML file per dataset in ``assets/presets/`` (documented in its
README). ``load_preset(name)`` reads one; a custom dataset (any ``ROOT/NAME/models/*.ply`` folder)
gets ``generic.yaml`` overridden by an optional ``ROOT/NAME/dataset.yaml`` and ``camera.json``.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

from dltpose.assets import ASSETS_DIR
from dltpose.assets import DATASET_PRESETS_DIR as PRESETS_DIR
from dltpose.bop.camera import CameraIntrinsics, parse_camera
from dltpose.bop.fields import as_float, as_int
from dltpose.errors import BopFormatError, DatasetNotFoundError

GENERIC = "generic"
SCENE_TYPES = ("bin", "tabletop")


class ConfigError(BopFormatError):
    """A preset or config YAML file has a missing, unknown or ill-typed field."""


@dataclass(frozen=True)
class SceneRecipe:
    """How the generator builds a synthetic scene of this dataset (see assets/presets/README.md)."""
    scene: str = "tabletop"                              # "bin" or "tabletop"
    instances: tuple[int, int] = (5, 15)                 # target-object instances per scene [min, max]
    duplicates: bool = True                              # may an object appear more than once
    distractors: tuple[int, int] = (3, 8)                # distractor objects per scene [min, max]
    camera_radius_m: tuple[float, float] = (0.4, 1.2)    # camera distance to the point of interest, m
    camera_elevation_deg: tuple[float, float] = (5.0, 89.0)
    frames_per_scene: int = 25
    bin_size_mm: tuple[float, float, float] = (450.0, 350.0, 180.0)   # bin interior x, y and wall height
    room_size_mm: float = 2000.0                          # side of the square room (tabletop scenes)
    min_visible: int = 1                                  # target instances a frame must show ...
    min_visib_fract: float = 0.1                          # ... with at least this visible fraction
    unlit_targets: bool = False                           # targets show their colours unshaded (the NOCS rung)


@dataclass(frozen=True)
class DatasetPreset:
    """A dataset's description. ``camera`` is the test camera (K in px, depth_scale mm/unit)."""
    name: str
    title: str
    objects: dict[int, str]
    symmetric_obj_ids: tuple[int, ...] | None          # None: not stated (checked against models_info when stated)
    camera: CameraIntrinsics
    camera_file: str
    test_split: str
    targets_file: str
    test_depth_range_mm: tuple[float, float]
    test_elevation_deg: tuple[float, float]
    models_dir: str
    models_eval_dir: str
    recipe: SceneRecipe
    builtin_models: Path | None = None
    source: Path | None = None                          # the YAML file(s) it came from
    custom: bool = False
    extends: str | None = None                          # its YAML's ``extends:``: a variant of that preset

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.objects)

    def is_symmetric(self, obj_id: int) -> bool:
        """Whether the preset names the object as symmetric (models_info's symmetries are what
        the code uses; :func:`dltpose.datasets.open_dataset` checks the two agree)."""
        return int(obj_id) in (self.symmetric_obj_ids or ())


_TOP_KEYS = {"name", "title", "objects", "symmetric_obj_ids", "camera", "test", "models_dir", "models_eval_dir",
             "builtin_models", "recipe"}
_TEST_KEYS = {"split", "targets", "depth_range_mm", "elevation_deg"}
_RECIPE_KEYS = set(SceneRecipe.__dataclass_fields__)
_CAMERA_KEYS = {"file", "fx", "fy", "cx", "cy", "width", "height", "depth_scale"}


def available_presets() -> list[str]:
    """Names of the built-in dataset presets."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml") if p.stem != GENERIC)


def read_yaml(path: Path) -> dict[str, Any]:
    """A YAML mapping from ``path``, with errors that name the file and the line."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, None, "file not found") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else None
        raise ConfigError(path, where, f"not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(path, None, f"expected a mapping of fields, got {type(data).__name__}")
    return data


def merge(base: dict, over: dict) -> dict:
    """Recursive dict update: ``over``'s values replace ``base``'s, nested mappings merge."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _unknown(d: dict, allowed: set[str], path: Path, where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise ConfigError(path, f"{where}{extra[0]}", f"unknown field (allowed: {', '.join(sorted(allowed))})")


def _pair(v: Any, path: Path, field_: str, kind: type) -> tuple:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(path, field_, f"expected [min, max], got {v!r}")
    conv = (lambda x: as_int(x, path, field_, 0)) if kind is int else (lambda x: as_float(x, path, field_))
    lo, hi = conv(v[0]), conv(v[1])
    if lo > hi:
        raise ConfigError(path, field_, f"min {lo} is larger than max {hi}")
    return lo, hi


def parse_recipe(d: Any, path: Path) -> SceneRecipe:
    if not isinstance(d, dict):
        raise ConfigError(path, "recipe", "expected a mapping")
    _unknown(d, _RECIPE_KEYS, path, "recipe.")
    r = SceneRecipe()
    scene = d.get("scene", r.scene)
    if scene not in SCENE_TYPES:
        raise ConfigError(path, "recipe.scene", f"expected one of {', '.join(SCENE_TYPES)}, got {scene!r}")
    dup = d.get("duplicates", r.duplicates)
    if not isinstance(dup, bool):
        raise ConfigError(path, "recipe.duplicates", f"expected true or false, got {dup!r}")
    unlit = d.get("unlit_targets", r.unlit_targets)
    if not isinstance(unlit, bool):
        raise ConfigError(path, "recipe.unlit_targets", f"expected true or false, got {unlit!r}")
    radius = _pair(d.get("camera_radius_m", r.camera_radius_m), path, "recipe.camera_radius_m", float)
    if radius[0] <= 0:
        raise ConfigError(path, "recipe.camera_radius_m", "camera distances must be positive (metres)")
    if radius[1] > 20:
        raise ConfigError(path, "recipe.camera_radius_m", f"{radius[1]} m is implausible: this field is in metres, not mm")
    elev = _pair(d.get("camera_elevation_deg", r.camera_elevation_deg), path, "recipe.camera_elevation_deg", float)
    if elev[0] < -90 or elev[1] > 90:
        raise ConfigError(path, "recipe.camera_elevation_deg", "elevations are degrees within [-90, 90]")
    inst = _pair(d.get("instances", r.instances), path, "recipe.instances", int)
    if inst[1] < 1:
        raise ConfigError(path, "recipe.instances", "a scene needs at least one object instance")
    return SceneRecipe(
        scene=scene, instances=inst, duplicates=dup, unlit_targets=unlit,
        distractors=_pair(d.get("distractors", r.distractors), path, "recipe.distractors", int),
        camera_radius_m=radius, camera_elevation_deg=elev,
        frames_per_scene=as_int(d.get("frames_per_scene", r.frames_per_scene), path, "recipe.frames_per_scene", 1),
        bin_size_mm=_triple(d.get("bin_size_mm", r.bin_size_mm), path, "recipe.bin_size_mm"),
        room_size_mm=as_float(d.get("room_size_mm", r.room_size_mm), path, "recipe.room_size_mm", positive=True),
        min_visible=as_int(d.get("min_visible", r.min_visible), path, "recipe.min_visible", 0),
        min_visib_fract=_fraction(d.get("min_visib_fract", r.min_visib_fract), path, "recipe.min_visib_fract"),
    )


def _fraction(v: Any, path: Path, field_: str) -> float:
    x = as_float(v, path, field_)
    if not 0.0 <= x <= 1.0:
        raise ConfigError(path, field_, f"expected a fraction within [0, 1], got {x:g}")
    return x


def _triple(v: Any, path: Path, field_: str) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise ConfigError(path, field_, f"expected [x, y, z] in mm, got {v!r}")
    out = tuple(as_float(x, path, field_, positive=True) for x in v)
    if max(out) < 20:
        raise ConfigError(path, field_, f"{list(out)} is implausible: this field is in millimetres, not metres")
    return out


def parse_preset(d: dict, path: Path, custom: bool = False) -> DatasetPreset:
    """Validate a preset mapping (as read from YAML) into a :class:`DatasetPreset`."""
    _unknown(d, _TOP_KEYS, path, "")
    for k in ("name", "objects", "camera", "test", "recipe"):
        if k not in d:
            raise ConfigError(path, k, "missing field")
    objs = d["objects"]
    if not isinstance(objs, dict) or not objs:
        raise ConfigError(path, "objects", "expected a non-empty mapping obj_id: name")
    objects = {as_int(k, path, f"objects.{k}", 0): str(v) for k, v in objs.items()}
    sym = d.get("symmetric_obj_ids")
    if sym is not None and not isinstance(sym, list):
        raise ConfigError(path, "symmetric_obj_ids", "expected a list of object ids")
    sym_ids = None if sym is None else tuple(sorted(as_int(s, path, "symmetric_obj_ids", 0) for s in sym))
    unknown = [s for s in sym_ids or () if s not in objects]
    if unknown:
        raise ConfigError(path, "symmetric_obj_ids", f"object {unknown[0]} is not among the dataset's objects")
    cam = d["camera"]
    if not isinstance(cam, dict):
        raise ConfigError(path, "camera", "expected a mapping")
    _unknown(cam, _CAMERA_KEYS, path, "camera.")
    camera = parse_camera(cam, path, "camera")
    test = d["test"]
    if not isinstance(test, dict):
        raise ConfigError(path, "test", "expected a mapping")
    _unknown(test, _TEST_KEYS, path, "test.")
    builtin = d.get("builtin_models")
    return DatasetPreset(
        name=str(d["name"]), title=str(d.get("title", d["name"])), objects=dict(sorted(objects.items())),
        symmetric_obj_ids=sym_ids, camera=camera, camera_file=str(cam.get("file", "camera.json")),
        test_split=str(test.get("split", "test")), targets_file=str(test.get("targets", "test_targets_bop19.json")),
        test_depth_range_mm=_pair(test.get("depth_range_mm", [0.0, 0.0]), path, "test.depth_range_mm", float),
        test_elevation_deg=_pair(test.get("elevation_deg", [-90.0, 90.0]), path, "test.elevation_deg", float),
        models_dir=str(d.get("models_dir", "models")), models_eval_dir=str(d.get("models_eval_dir", "models_eval")),
        recipe=parse_recipe(d["recipe"], path),
        builtin_models=(ASSETS_DIR / builtin) if builtin else None, source=path, custom=custom,
    )


def load_preset(name: str) -> DatasetPreset:
    """The built-in preset of a BOP dataset (``icbin``, ``lmo``, ``ycbv``, ``tless``, ``tudl``,
    ``itodd``, ``hb``, ``lm``) or of a variant of one (``icbinnocs``, ...). For custom datasets
    use :func:`dltpose.datasets.open_dataset`."""
    path = PRESETS_DIR / f"{name}.yaml"
    if name == GENERIC or not path.is_file():
        raise DatasetNotFoundError(f"no preset named {name!r}; presets: {', '.join(available_presets())} "
                                   "(a custom dataset is a folder ROOT/NAME/models/*.ply given with --bop-path ROOT)")
    d = read_yaml(path)
    preset = parse_preset(_resolve_extends(d, path, ()), path)
    return replace(preset, extends=str(d["extends"])) if "extends" in d else preset


def _resolve_extends(d: dict, path: Path, chain: tuple[str, ...]) -> dict:
    """A preset mapping with ``extends: BASE`` replaced by BASE's fields (resolved the same way)
    overridden by its own (:func:`merge`); the extending preset must give its own ``name``."""
    if "extends" not in d:
        return d
    base = d["extends"]
    if not isinstance(base, str) or base == GENERIC or not (PRESETS_DIR / f"{base}.yaml").is_file():
        raise ConfigError(path, "extends", f"expected the name of a preset ({', '.join(available_presets())}), "
                                           f"got {base!r}")
    if base in chain or base == path.stem:
        cycle = " -> ".join(chain + (path.stem, base))
        raise ConfigError(path, "extends", f"presets extend each other in a cycle: {cycle}")
    if "name" not in d:
        raise ConfigError(path, "name", "missing field (a preset that extends another needs its own name)")
    base_path = PRESETS_DIR / f"{base}.yaml"
    over = {k: v for k, v in d.items() if k != "extends"}
    return merge(_resolve_extends(read_yaml(base_path), base_path, chain + (path.stem,)), over)


def custom_preset(name: str, dataset_dir: Path, obj_ids: list[int]) -> DatasetPreset:
    """Preset of a custom dataset folder: ``generic.yaml`` + ``dataset.yaml`` + ``camera.json``."""
    base = read_yaml(PRESETS_DIR / f"{GENERIC}.yaml")
    base.update(name=name, title=name, objects={i: f"obj_{i:06d}" for i in obj_ids})
    source = dataset_dir / "dataset.yaml"
    if source.is_file():
        over = read_yaml(source)
        _unknown(over, _TOP_KEYS - {"name", "builtin_models"}, source, "")
        base = merge(base, over)
    else:
        source = PRESETS_DIR / f"{GENERIC}.yaml"
    preset = parse_preset(base, source, custom=True)
    missing = [i for i in preset.symmetric_obj_ids or () if i not in obj_ids]
    if missing:
        raise ConfigError(source, "symmetric_obj_ids", f"object {missing[0]} has no model in {dataset_dir / 'models'}")
    return preset


def with_camera(preset: DatasetPreset, camera: CameraIntrinsics) -> DatasetPreset:
    """The preset with another camera (e.g. the BOP root's own camera file)."""
    return replace(preset, camera=camera)


__all__ = ["DatasetPreset", "SceneRecipe", "ConfigError", "available_presets", "load_preset", "custom_preset",
           "with_camera", "read_yaml", "merge", "PRESETS_DIR", "ASSETS_DIR"]
