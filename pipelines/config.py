"""The pipeline's configuration: its keys and defaults, the presets, merging, ``key=value``
overrides, checks, and the resolved copy saved as ``RUN_DIR/config.yaml``.

A configuration is a mapping with a few top-level keys (``dataset``, ``bop_path``, ``device``,
``preset``) and one section per stage (``assets``, ``render_train``, ``render_test``,
``detector``, ``train``, ``infer``, ``evaluate``, ``report``). :data:`SCHEMA` lists every key
with its default, type and meaning; presets (``assets/pipelines/NAME.yaml``), ``--config`` files
and overrides may only name keys it knows. Keys marked ``hashed=False`` change how a stage runs
(worker counts, the OpenGL platform, the device) but not what it produces, so changing them does
not make a finished stage run again.

Overrides address keys with dots (``train.epochs=3``, ``dataset=icbin``); values are parsed as
YAML scalars (``null``, ``true``, ``3``, ``0.5``, ``1e-3``, ``resnet18``).
"""
from __future__ import annotations

import copy
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import yaml

from dltpose.assets import PIPELINE_PRESETS_DIR
from dltpose.cli import DEVICE_HELP, device_name
from dltpose.errors import DltposeError
from dltpose.learn.augment import AugmentConfig
from dltpose.learn.inputs import INPUT_MODES, XYZ_MODES
from dltpose.learn.backbones import BACKBONES, pretrained_check
from dltpose.learn.precision import PRECISIONS

PRESETS_DIR = PIPELINE_PRESETS_DIR
DEFAULT_PRESET = "tiny"
CONFIG_FILE = "config.yaml"


class ConfigError(DltposeError):
    """A configuration key or value the pipeline does not accept."""


@dataclass(frozen=True)
class Key:
    """One configuration key: its default, accepted types (``None`` in ``types`` allows null),
    allowed values, smallest value, whether it enters the stage's input hash, and what it means."""
    default: Any
    types: tuple = ()
    choices: tuple | None = None
    minimum: float | None = None
    check: Callable[[str], str] | None = None     # raises ValueError naming what is accepted
    hashed: bool = True
    help: str = ""
    hash_default: bool = True                     # False: at its default the key stays out of the hash (a key
                                                  # added later leaves the hashes of earlier runs as they were)


def _int(default, minimum=1, help="", hashed=True, null=False):
    return Key(default, (int, None) if null else (int,), minimum=minimum, help=help, hashed=hashed)


def _float(default, minimum=None, help="", null=False, hashed=True):
    return Key(default, (float, None) if null else (float,), minimum=minimum, help=help, hashed=hashed)


def _str(default, choices=None, help="", hashed=True, null=False):
    return Key(default, (str, None) if null else (str,), choices=choices, help=help, hashed=hashed)


def _bool(default, help=""):
    return Key(default, (bool,), help=help)


def _augment_set(text: str) -> str:
    try:
        AugmentConfig.parse_settings(text)
    except DltposeError as exc:
        raise ValueError(str(exc)) from None
    return text


def _render(seed: int, scenes: int, frames: int, renderer: str) -> dict[str, Key]:
    return {
        "renderer": _str(renderer, ("pyrender", "blender", "auto"),
                         "pyrender (fast rasterised RGB), blender (Cycles) or auto (blender when bpy imports)"),
        "scenes": _int(scenes, help="number of scenes"),
        "frames_per_scene": _int(frames, help="camera views per scene"),
        "image_scale": _float(1.0, 0.05, "scale of the dataset camera's image size"),
        "seed": _int(seed, 0, "scene seed"),
        "samples": _int(16, help="Cycles samples per pixel (blender)"),
        "denoise": _str("none", ("none", "fast", "accurate"), "OpenImageDenoise (blender)"),
        "textures": _str(None, help="folder of photographed PBR texture sets for the bin, floor and walls "
                                    "(ambientCG / cc_textures layout: NAME/NAME_*_Color.jpg, optional _Roughness, "
                                    "_NormalGL, _NormalDX, _Normal = DirectX; datagen.render --textures); null: "
                                    "procedural textures", null=True),
        "workers": _int(1, help="worker processes", hashed=False),
        "gl": _str(None, ("egl", "osmesa"), "offscreen OpenGL (default: $PYOPENGL_PLATFORM, else egl)",
                   hashed=False, null=True),
    }


SCHEMA: dict[str, Any] = {
    "preset": _str("custom", help="the preset this configuration started from (informational)", hashed=False),
    "dataset": _str("icbin", help="dataset preset or custom dataset name"),
    "bop_path": _str(None, help="BOP root with DATASET/models (null: the built-in models, IC-BIN only)", null=True),
    "device": Key("auto", (str,), help=f"device of training and inference: {DEVICE_HELP}", hashed=False,
                  check=device_name),
    "assets": {
        "symmetries": _str("auto", ("auto", "detect", "keep"),
                           "auto: detect from the geometry when models_info.json is missing or, for models other "
                           "than the built-in ones, records none; detect: always; keep: never"),
        "keypoints": _str("auto", ("auto", "symmetric", "optimized", "fps", "bbox"), "keypoint method"),
        "num_keypoints": _int(4, 4, "keypoints per object"),
        "seed": _int(0, 0, "keypoint seed"),
    },
    "render_train": _render(0, 5, 5, "pyrender"),
    "render_test": _render(1000, 2, 5, "pyrender"),
    "detector": {
        "backbone": _str("resnet50", ("resnet50", "resnet18", "resnet34", "mobilenet_v3"), "Mask R-CNN backbone"),
        "epochs": _int(10),
        "batch_size": _int(2),
        "optimizer": _str("sgd", ("sgd", "adamw")),
        "lr": _float(None, 0.0, "peak learning rate (null: 0.01 for sgd, 1e-4 for adamw)", null=True),
        "min_size": _int(480, help="short image side inside the model, px"),
        "max_size": _int(640, help="long side limit, px"),
        "rois_per_image": _int(512),
        "box_head_dim": _int(1024),
        "val_fraction": _float(0.1, 0.0),
        "max_steps": _int(None, help="stop after this many steps in all", null=True),
        "pretrained_backbone": _str(None, help="local .pth of the backbone's ImageNet classifier", null=True),
        "seed": _int(0, 0),
        "workers": _int(2, 0, "data loading processes", hashed=False),
    },
    "train": {
        "backbone": _str("resnet18", BACKBONES, "encoder: a torchvision ResNet or a slim resnetD-wM "
                         "(dltpose.learn.backbones)"),
        "decoder_width": _int(None, help="decoder width w (null: the encoder's skip widths)", null=True),
        "crop_size": _int(128, 32, "network input side, px (multiple of 32)"),
        "input": _str("xyz", tuple(INPUT_MODES), "network input: xyz (RGB + metric points), xyzrel (xyz and the colour "
                      "relative to the crop's mean) or minmax (the paper's)"),
        "head": _str("radial", ("radial", "offsets"), "radial (the paper's) or offsets (radial maps from keypoint "
                     "positions; needs input xyz)"),
        "batch_size": _int(8),
        "epochs": _int(10),
        "max_steps": _int(None, help="at most this many steps per epoch", null=True),
        "lr": _float(1e-3, 0.0),
        "patience": _int(3, 0, "ReduceLROnPlateau patience, epochs"),
        "per_dataset": _bool(False, "one network for all objects instead of one each"),
        "val_fraction": _float(0.1, 0.0, "fraction of scenes held out for validation"),
        "min_visib": _float(0.1, 0.0),
        "mix_images": _int(8, 1, "a batch mixes the instances of this many images"),
        "augment": _bool(True),
        "augment_set": Key("", (str,), check=_augment_set, hash_default=False, help="augmentation fields that differ from the defaults, "
                           "e.g. 'hue_deg=4, p_colour=0.5' (dltpose.learn.augment.AugmentConfig; dltpose.train --augment-set)"),
        "curve_every": _int(None, 1, "a learning-curve point every this many training samples (dltpose.train "
                            "--curve-every; null: none)", null=True),
        "pretrained": _str(None, help="local torchvision ResNet state_dict (.pth)", null=True),
        "pseudo_symmetries": _str("none", help="none, auto, or a JSON file"),
        "radial_twins": _bool(False, "L_R takes the minimum over the pseudo-symmetries too (needs pseudo_symmetries)"),
        "schedule": _str("plateau", ("plateau", "cosine"), "learning-rate schedule: plateau (patience) or cosine"),
        "precision": Key("fp32", (str,), choices=PRECISIONS, hash_default=False,
                         help="fp32, bf16 (the training step's convolutions in bfloat16) or auto (bf16 where the "
                              "CPU or GPU has bfloat16 arithmetic; dltpose.train --precision)"),
        "seed": _int(0, 0),
        "workers": _int(0, 0, "DataLoader worker processes", hashed=False),
        "store_mb": _float(2048.0, 0.0, "MiB of decoded crop windows kept per dataset (and worker); the same "
                           "samples with any value, only faster", hashed=False),
        "nproc_per_node": _int(1, 1, "training processes on this node; > 1 launches torchrun (DistributedDataParallel)"),
    },
    "infer": {
        "oracle_masks": _bool(False, "ground-truth visible masks instead of the detector (no detector stage)"),
        "score_thresh": _float(0.3, 0.0, "detector score threshold"),
        "max_images": _int(None, help="process at most this many test images", null=True),
        "points": _bool(True, "save per-instance surface points (points/, the report's Fig. 5)"),
        "overlays": _bool(True, "draw pose overlays (overlays/)"),
        "seed": _int(0, 0),
    },
    "evaluate": {
        "workers": _int(1, help="worker processes of dltpose.eval", hashed=False),
    },
    "diagnose": {
        "enabled": _bool(True, "diagnose the network on the test split (dltpose.analysis --run): beside an "
                               "untrained network, a mean-radius baseline and the oracle targets"),
        "max_images": _int(None, help="diagnose at most this many test images", null=True),
        "error_budget": _bool(False, "also the AR of the oracle maps under radial noise (5 more pose-stage passes)"),
        "seed": _int(0, 0),
    },
    "report": {
        "title": _str(None, help="report title (null: DLTPose run report: RUN)", null=True),
    },
}


def defaults() -> dict[str, Any]:
    """A configuration holding every key's default."""
    return {k: ({kk: copy.deepcopy(vv.default) for kk, vv in v.items()} if isinstance(v, dict)
                else copy.deepcopy(v.default)) for k, v in SCHEMA.items()}


def _known(keys: Iterable[str]) -> str:
    return ", ".join(keys)


def _key_spec(path: str) -> Key:
    """The :class:`Key` at a dotted ``path``; :class:`ConfigError` naming the known keys otherwise."""
    parts = path.split(".")
    node: Any = SCHEMA
    for i, part in enumerate(parts):
        if not isinstance(node, dict):
            raise ConfigError(f"unknown config key {path!r} ({'.'.join(parts[:i])} is a value, not a section)")
        if part not in node:
            where = ".".join(parts[:i])
            raise ConfigError(f"unknown config key {path!r} ({where} has: {_known(node)})" if where else
                              f"unknown config key {path!r} (known: {_known(node)})")
        node = node[part]
    if isinstance(node, dict):
        raise ConfigError(f"config key {path!r} is a section; set one of its keys ({_known(node)})")
    return node


def check_value(path: str, value: Any) -> Any:
    """``value`` converted to the type of the key at ``path`` (ints are accepted for floats, a
    string such as ``1e-3`` for a float), or :class:`ConfigError` saying what was expected."""
    spec = _key_spec(path)
    if value is None:
        if None in spec.types:
            return None
        raise ConfigError(f"config key {path}: must not be null")
    if float in spec.types and not isinstance(value, bool):
        if isinstance(value, int):
            value = float(value)
        elif isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                pass
    want = [t for t in spec.types if t is not None]
    ok = any(type(value) is t for t in want)        # bool is not an int here
    if not ok:
        names = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
        raise ConfigError(f"config key {path}: expected {' or '.join(names[t] for t in want)}"
                          f"{' or null' if None in spec.types else ''}, got {value!r}")
    if spec.choices is not None and value not in spec.choices:
        raise ConfigError(f"config key {path}: {value!r} is not one of {', '.join(spec.choices)}")
    if spec.check is not None and value is not None:
        try:
            value = spec.check(value)
        except ValueError as exc:
            raise ConfigError(f"config key {path}: {exc}") from None
    if spec.minimum is not None and isinstance(value, (int, float)) and value < spec.minimum:
        raise ConfigError(f"config key {path}: must be >= {spec.minimum:g}, got {value!r}")
    return value


def merge(base: Mapping[str, Any], layer: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``base`` updated by ``layer`` (a preset, a ``--config`` file, a saved config); every key of
    ``layer`` must be known. ``source`` names the layer in error messages."""
    if not isinstance(layer, Mapping):
        raise ConfigError(f"{source}: expected a mapping of config keys, got {type(layer).__name__}")
    out = copy.deepcopy(dict(base))
    for key, value in layer.items():
        key = str(key)
        if key not in SCHEMA:
            raise ConfigError(f"{source}: unknown config key {key!r} (known: {_known(SCHEMA)})")
        if isinstance(SCHEMA[key], dict):
            if value is None:
                continue
            if not isinstance(value, Mapping):
                raise ConfigError(f"{source}: {key} must be a mapping of its keys ({_known(SCHEMA[key])})")
            for sub, v in value.items():
                path = f"{key}.{sub}"
                try:
                    out[key][str(sub)] = check_value(path, v)
                except ConfigError as exc:
                    raise ConfigError(f"{source}: {exc}") from None
        else:
            try:
                out[key] = check_value(key, value)
            except ConfigError as exc:
                raise ConfigError(f"{source}: {exc}") from None
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``"train.epochs=3"`` -> ``("train.epochs", 3)``: the value is a YAML scalar."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE, e.g. train.epochs=3")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    if isinstance(value, (dict, list)):
        raise ConfigError(f"override {text!r}: the value must be a single scalar")
    return key, value


def apply_overrides(cfg: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """``cfg`` with each ``KEY=VALUE`` override applied (unknown keys: :class:`ConfigError`)."""
    out = copy.deepcopy(dict(cfg))
    for text in overrides:
        key, value = parse_override(text)
        value = check_value(key, value)
        section, _, sub = key.partition(".")
        if sub:
            out[section][sub] = value
        else:
            out[section] = value
    return out


def _read_yaml(path: Path) -> Any:
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None


def preset_path(name: str) -> Path:
    return PRESETS_DIR / f"{name}.yaml"


def available_presets() -> list[str]:
    """Names of the pipeline presets: the files ``assets/pipelines/NAME.yaml`` whose ``preset``
    key is ``NAME`` (other YAML files there, e.g. the paper's published numbers, are not presets)."""
    out = []
    for p in sorted(PRESETS_DIR.glob("*.yaml")):
        try:
            d = yaml.safe_load(p.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError):
            continue
        if isinstance(d, dict) and d.get("preset") == p.stem:
            out.append(p.stem)
    return out


def load_preset(name: str) -> dict[str, Any]:
    """The defaults updated by ``assets/pipelines/NAME.yaml``."""
    if name not in available_presets():
        raise ConfigError(f"unknown preset {name!r}: presets are {', '.join(available_presets())} "
                          f"(files in {PRESETS_DIR})")
    return merge(defaults(), _read_yaml(preset_path(name)), str(preset_path(name)))


def build_config(preset: str | None = None, config_file: str | Path | None = None,
                 overrides: Iterable[str] = (), saved: str | Path | None = None) -> dict[str, Any]:
    """The configuration of a run, before :func:`resolve`.

    Base: the preset (default :data:`DEFAULT_PRESET`), or, when neither ``preset`` nor
    ``config_file`` is given and ``saved`` (a run's ``config.yaml``) exists, that saved
    configuration, so that rerunning a run without options continues it. Then the
    ``config_file`` layer, then the overrides."""
    if preset is None and config_file is None and saved is not None and Path(saved).is_file():
        cfg = merge(defaults(), _read_yaml(Path(saved)), str(saved))
    else:
        cfg = load_preset(preset or DEFAULT_PRESET)
        if config_file is not None:
            layer = _read_yaml(Path(config_file))
            base_name = layer.get("preset") if isinstance(layer, dict) else None
            if preset is None and isinstance(base_name, str) and base_name in available_presets():
                cfg = load_preset(base_name)        # a config file may name the preset it refines
            cfg = merge(cfg, layer, str(config_file))
    return apply_overrides(cfg, overrides)


def blender_available() -> bool:
    """True when Blender's Python module (bpy) can be imported here."""
    return importlib.util.find_spec("bpy") is not None


def resolve(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The configuration with its choices made: ``renderer: auto`` becomes ``blender`` where
    Blender is available, else ``pyrender``. Checks that need several keys live here too."""
    out = copy.deepcopy(dict(cfg))
    if out["bop_path"] is None and os.environ.get("BOP_PATH"):
        out["bop_path"] = os.environ["BOP_PATH"]          # what the commands would fall back to
    # Stages run inside RUN_DIR: paths the user gave are made absolute here.
    for section, key in ((None, "bop_path"), ("train", "pretrained"), ("detector", "pretrained_backbone"),
                         ("train", "pseudo_symmetries"), ("render_train", "textures"), ("render_test", "textures")):
        holder = out if section is None else out[section]
        value = holder[key]
        if value is None or (key == "pseudo_symmetries" and value in ("none", "auto")):
            continue
        holder[key] = str(Path(value).expanduser().resolve())
    for section in ("render_train", "render_test"):
        if out[section]["renderer"] == "auto":
            out[section]["renderer"] = "blender" if blender_available() else "pyrender"
    if out["train"]["crop_size"] % 32:
        raise ConfigError(f"config key train.crop_size: must be a multiple of 32, got {out['train']['crop_size']}")
    if out["train"]["head"] == "offsets" and out["train"]["input"] not in XYZ_MODES:
        raise ConfigError("config key train.head: offsets reads the pixel's camera-frame point and needs train.input: "
                          + " or ".join(XYZ_MODES))
    if out["train"]["pretrained"] is not None:
        try:
            pretrained_check(out["train"]["backbone"])
        except ValueError as exc:
            raise ConfigError(f"config key train.pretrained: {exc}") from None
    if out["train"]["augment_set"].strip() and not out["train"]["augment"]:
        raise ConfigError("config key train.augment_set: changes the augmentation that train.augment: false turns off; "
                          "set one of them")
    if out["train"]["radial_twins"] and out["train"]["pseudo_symmetries"] == "none":
        raise ConfigError("config key train.radial_twins: takes the minimum over the pseudo-symmetries; "
                          "set train.pseudo_symmetries (auto or a JSON file)")
    for section in ("train", "detector"):
        if not 0.0 <= out[section]["val_fraction"] < 1.0:
            raise ConfigError(f"config key {section}.val_fraction: must be in [0, 1), got {out[section]['val_fraction']}")
    return out


def hashed_section(cfg: Mapping[str, Any], section: str) -> dict[str, Any]:
    """The keys of ``section`` that enter its stage's input hash (see :class:`Key`)."""
    keys = SCHEMA[section]
    return {k: v for k, v in cfg[section].items()
            if keys[k].hashed and (keys[k].hash_default or v != keys[k].default)}


def dump(cfg: Mapping[str, Any]) -> str:
    """The configuration as YAML, keys in schema order (same configuration, same text)."""
    head = ("# The resolved configuration of this run (python -m pipelines.train_from_synthetic).\n"
            "# Rerun with the same --out and no --preset/--config to continue it; KEY=VALUE overrides apply on top.\n")
    ordered = {k: (dict(cfg[k]) if isinstance(SCHEMA[k], dict) else cfg[k]) for k in SCHEMA}
    return head + yaml.safe_dump(ordered, sort_keys=False, default_flow_style=False, width=100)


def save(cfg: Mapping[str, Any], run_dir: str | Path) -> Path:
    """Write ``RUN_DIR/config.yaml`` atomically; returns its path."""
    from dltpose.bop.fileio import write_text_atomic
    path = Path(run_dir) / CONFIG_FILE
    write_text_atomic(path, dump(cfg))
    return path
