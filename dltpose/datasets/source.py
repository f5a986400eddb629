"""Finding a dataset's object models: a BOP root, a custom folder, or the built-in IC-BIN stand-ins.

    open_dataset("icbin")                      # no root: built-in stand-in models (one notice line)
    open_dataset("ycbv", bop_path="/data/bop") # ROOT/ycbv/models/obj_000001.ply ...
    open_dataset("mybin", bop_path=ROOT)       # custom: ROOT/mybin/models/*.ply [+ dataset.yaml, camera.json]
    open_dataset("icbinnocs")                 # a variant (extends: icbin): its built-in models

The BOP root comes from ``bop_path`` (the CLIs' ``--bop-path``) or the ``BOP_PATH`` environment
variable. A variant preset (one that ``extends`` another, e.g. the IC-BIN rungs ``icbinnocs``) is
no BOP dataset: under a root it reads ``ROOT/NAME/models`` when that holds models (generated data
carries a copy), else its built-in models, as without a root. ``icbin`` without a root means the
printed stand-ins (the rung ``icbinprinted``; ``icbinplain`` names the plain ones). A preset's
``symmetric_obj_ids`` are the real dataset's; where the models are the built-in stand-ins (or a
copy of them: the same models_info.json bytes) their own models_info says which are symmetric.
Everything returned is in BOP units: models in mm, camera K in px.

Opening checks the dataset: every object has a model and a models_info entry; every symmetry
models_info lists maps the model onto itself (:func:`dltpose.datasets.symmetry_check.check_symmetries`,
skipped with ``DLTPOSE_TRUST_SYMMETRIES=1``); and every object the preset's ``symmetric_obj_ids``
names has symmetries in models_info (an object models_info calls symmetric that the preset does not
name only gets a note: models_info is what training and evaluation use).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from dltpose.bop.camera import load_camera
from dltpose.bop.layout import BOP_PATH_ENV, bop_root, model_ids, model_path, models_info_path
from dltpose.bop.models_info import ModelInfo, load_models_info
from dltpose.cli import note
from dltpose.errors import DatasetNotFoundError
from dltpose.datasets.models_info import compute_models_info
from dltpose.datasets.presets import (ConfigError, DatasetPreset, available_presets, custom_preset, load_preset,
                                      with_camera)
from dltpose.datasets.symmetry_check import ElementCheck, check_symmetries

BOP_DATASETS_PAGE = "https://bop.felk.cvut.cz/datasets/"
_noticed: set[str] = set()


@dataclass(frozen=True)
class DatasetSource:
    """Where a dataset's data lives. ``dataset_dir`` is ``ROOT/NAME`` (None for built-in models
    without a root); ``models_dir`` holds ``obj_OBJID.ply`` in mm; ``builtin`` says the models are
    the built-in stand-ins (or a byte-identical copy of their models_info under a root);
    ``symmetry_checks`` each object's listed symmetries as measured on its model
    (:mod:`dltpose.datasets.symmetry_check`; empty when ``DLTPOSE_TRUST_SYMMETRIES`` is set)."""
    preset: DatasetPreset
    dataset_dir: Path | None
    models_dir: Path
    models_info: dict[int, ModelInfo]
    builtin: bool
    symmetry_checks: dict[int, list[ElementCheck]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.preset.name

    @property
    def obj_ids(self) -> list[int]:
        return self.preset.obj_ids

    def model_path(self, obj_id: int) -> Path:
        return model_path(self.models_dir, obj_id)

    def split_dir(self, split: str) -> Path:
        if self.dataset_dir is None:
            raise DatasetNotFoundError(f"dataset {self.name!r} has no BOP root, so it has no split {split!r}: "
                                       f"give --bop-path ROOT (or set {BOP_PATH_ENV}) with ROOT/{self.name}/{split}/")
        return self.dataset_dir / split


def _download_hint(name: str) -> str:
    return (f"download {name}_base.zip and {name}_models.zip (and {name}_test_bop19.zip for testing) from "
            f"{BOP_DATASETS_PAGE} and unzip them into ROOT, then pass --bop-path ROOT or set {BOP_PATH_ENV}=ROOT")


def _models_info(models_dir: Path) -> dict[int, ModelInfo]:
    path = models_info_path(models_dir)
    if path.is_file():
        return load_models_info(path)
    note(f"{path} not found: computing diameters and bounding boxes from the models "
         f"(write it once with: python -m dltpose.models_info --models {models_dir})")
    return compute_models_info(models_dir)


def _check_models(preset: DatasetPreset, models_dir: Path, infos: dict[int, ModelInfo]) -> None:
    for obj_id in preset.obj_ids:
        p = model_path(models_dir, obj_id)
        if not p.is_file():
            raise DatasetNotFoundError(f"object {obj_id} of dataset {preset.name!r} has no model: {p} not found")
        if obj_id not in infos:
            raise DatasetNotFoundError(f"object {obj_id} of dataset {preset.name!r} is missing from "
                                       f"{models_dir / 'models_info.json'} (recompute it with python -m "
                                       f"dltpose.datasets.models_info --models {models_dir})")


def _check_symmetric_ids(preset: DatasetPreset, infos: dict[int, ModelInfo], info_source: str) -> None:
    """The preset's ``symmetric_obj_ids`` (when it states them) against models_info: an object it
    names must have symmetries there (else the targets of a symmetric object would be those of an
    asymmetric one); one models_info lists symmetries for that it does not name gets a note."""
    if preset.symmetric_obj_ids is None:
        return
    named = set(preset.symmetric_obj_ids)
    missing = [i for i in preset.obj_ids if i in named and i in infos and not infos[i].is_symmetric]
    if missing:
        raise ConfigError(preset.source or preset.name, "symmetric_obj_ids",
                          f"names object {missing[0]} as symmetric, but {info_source} lists no symmetries "
                          f"(symmetries_discrete, symmetries_continuous) for it: use BOP's models_info.json, or "
                          f"add them (python -m dltpose.models_info --models DIR --symmetries detects them)")
    extra = [i for i in preset.obj_ids if i not in named and i in infos and infos[i].is_symmetric]
    if extra:
        note(f"{info_source} lists symmetries for object(s) {extra}, which {preset.source or preset.name}'s "
             f"symmetric_obj_ids does not name; models_info's symmetries are the ones used")


def _checked(preset: DatasetPreset, dataset_dir: Path | None, models_dir: Path, infos: dict[int, ModelInfo],
             builtin: bool) -> DatasetSource:
    """The source, once its models, its symmetries and its preset's symmetric ids are checked."""
    _check_models(preset, models_dir, infos)
    path = models_info_path(models_dir)
    info_source = str(path) if path.is_file() else f"models_info (computed: no {path})"
    _check_symmetric_ids(preset, infos, info_source)
    checks = check_symmetries(models_dir, infos, preset.obj_ids, path)
    return DatasetSource(preset, dataset_dir, models_dir, infos, builtin=builtin, symmetry_checks=checks)


def _builtin(preset: DatasetPreset, why: str) -> DatasetSource:
    """The preset's built-in models (one notice line per dataset and process)."""
    name = preset.name
    if name not in _noticed:
        _noticed.add(name)
        base = preset.extends
        if base:
            real = (f"{name} is a variant of {base} with no data of its own; for {base}'s real models, "
                    f"--dataset {base} and {_download_hint(base)}")
        else:
            real = f"for the real ones, {_download_hint(name)}"
        note(f"{preset.title.split(' (')[0]}: {why}, so using the built-in stand-in models in "
             f"{preset.builtin_models}; {real}")
    infos = load_models_info(models_info_path(preset.builtin_models))
    return _checked(_as_stand_ins(preset, infos), None, preset.builtin_models, infos, builtin=True)


def _as_stand_ins(preset: DatasetPreset, infos: dict[int, ModelInfo]) -> DatasetPreset:
    """The preset with the symmetric ids of its built-in stand-ins' models_info: a preset's
    ``symmetric_obj_ids`` are the real dataset's (IC-BIN's cup), and the stand-ins may break them
    (``icbin``'s printed cup is not symmetric)."""
    return replace(preset, symmetric_obj_ids=tuple(i for i in preset.obj_ids if i in infos and infos[i].is_symmetric))


def _is_stand_in_copy(preset: DatasetPreset, models_dir: Path) -> bool:
    """Whether ``models_dir`` holds a copy of the preset's built-in stand-ins (generated data
    carries one): its models_info.json is byte for byte the built-in one."""
    if preset.builtin_models is None:
        return False
    mine, theirs = models_info_path(models_dir), models_info_path(preset.builtin_models)
    return mine.is_file() and mine.read_bytes() == theirs.read_bytes()


def open_dataset(name: str, bop_path: str | Path | None = None) -> DatasetSource:
    """Resolve ``name`` to its preset and models (see the module docstring for the search order)."""
    root = bop_root(bop_path)
    known = name in available_presets()
    if root is None:
        if not known:
            raise DatasetNotFoundError(
                f"unknown dataset {name!r}: presets are {', '.join(available_presets())}; a custom dataset is a "
                f"folder ROOT/{name}/models/obj_000001.ply ... in BOP layout, named with --bop-path ROOT "
                f"(no --bop-path given and {BOP_PATH_ENV} is not set)")
        preset = load_preset(name)
        if preset.builtin_models is None:
            raise DatasetNotFoundError(
                f"dataset {name!r} needs its object models, and no BOP root was given (--bop-path ROOT, or "
                f"{BOP_PATH_ENV}, which is not set); the models are looked for at ROOT/{name}/{preset.models_dir}/"
                f"obj_000001.ply ...: {_download_hint(name)}")
        return _builtin(preset, "no BOP root given")

    if not root.is_dir():
        raise DatasetNotFoundError(f"BOP root {root} does not exist (from --bop-path or {BOP_PATH_ENV})")
    dataset_dir = root / name
    if known:
        preset = load_preset(name)
        models_dir = dataset_dir / preset.models_dir
        if preset.extends and preset.builtin_models is not None and not model_ids(models_dir):
            return _builtin(preset, f"no {models_dir}")          # a variant has no BOP download
        if not model_ids(models_dir):
            raise DatasetNotFoundError(f"dataset {name!r}: no models at {models_dir}/obj_000001.ply ...; "
                                       f"{_download_hint(name)}")
        cam_file = dataset_dir / preset.camera_file
        if cam_file.is_file():
            preset = with_camera(preset, load_camera(cam_file))
        if _is_stand_in_copy(preset, models_dir):
            infos = _models_info(models_dir)
            return _checked(_as_stand_ins(preset, infos), dataset_dir, models_dir, infos, builtin=True)
    else:
        models_dir = dataset_dir / "models"
        ids = model_ids(models_dir)
        if not ids:
            raise DatasetNotFoundError(
                f"unknown dataset {name!r}: it is not a preset ({', '.join(available_presets())}) and "
                f"{models_dir} holds no models named obj_OBJID.ply (six-digit ids, millimetres)")
        preset = custom_preset(name, dataset_dir, ids)
        cam_file = dataset_dir / preset.camera_file
        if cam_file.is_file():
            preset = with_camera(preset, load_camera(cam_file))
    return _checked(preset, dataset_dir, models_dir, _models_info(models_dir), builtin=False)
