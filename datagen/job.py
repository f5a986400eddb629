"""One run's job, its output folder, and the worker that turns one scene id into one scene folder.

A :class:`Job` says what to render (dataset, split, seed, frames per scene, renderer and its
options, image scale) and where (``out_dir``); it is picklable, so the same job reaches
in-process, pool (:mod:`datagen.runners`) and Ray (:mod:`datagen.ray_backend`) workers.
:func:`prepare_dataset_dir` writes what every scene refers to (camera.json, models/,
keypoints/) before any worker starts. A :class:`SceneWorker` holds one process's renderer and
does sample -> settle -> render -> write for one scene at a time.

Scenes are seeded by (seed, scene id) (:func:`datagen.scene.sample.scene_rng`), so a scene's
files are the same bytes whichever worker, process or order renders it.
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dltpose.bop.camera import CameraIntrinsics, save_camera
from dltpose.bop.layout import keypoints_dir, keypoints_path, model_path, models_info_path, scene_dir
from dltpose.bop.models_info import save_models_info
from dltpose.datasets import DatasetSource, open_dataset
from dltpose.geometry.keypoints import load_keypoints, make_keypoints, save_keypoints

STAGES = ("sample", "physics", "views", "render", "gt", "write")     # the timings of a scene's statistics


@dataclass(frozen=True)
class Job:
    """What every worker needs to render scenes of one run (picklable). ``out_dir``: the output
    root (scenes go to ``out_dir/DATASET/split/SCENEID``); ``renderer_options``: keyword
    arguments of the renderer class; ``image_scale``: the preset camera's image scale;
    ``textures``: a folder of photographed PBR texture sets for the statics (absolute, so that
    every worker and Ray node finds it; :mod:`datagen.scene.pbr_textures`), None for procedural
    textures; ``rgb_format``: "auto" (JPEG for a train* split, PNG otherwise), "jpg" or "png"
    (:func:`datagen.writer.rgb_extension`)."""
    dataset: str
    bop_path: str | None
    out_dir: str
    split: str
    seed: int
    frames: int
    renderer: str
    renderer_options: dict
    image_scale: float
    textures: str | None = None
    rgb_format: str = "auto"


def scaled_camera(cam: CameraIntrinsics, s: float) -> CameraIntrinsics:
    """The camera with its image ``s`` times as large (pixel-centre convention kept)."""
    if s == 1.0:
        return cam
    K = cam.K.copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return CameraIntrinsics(K, int(round(cam.width * s)), int(round(cam.height * s)), cam.depth_scale)


def prepare_dataset_dir(source: DatasetSource, out: Path, camera: CameraIntrinsics, user_keypoints: Path | None,
                        seed: int) -> dict[int, np.ndarray]:
    """Write camera.json, models/, models_eval/ and keypoints/ beside the splits of ``out`` (``OUT/DATASET``);
    return the keypoints (N_k, 3) mm by object id. The keypoints are copied from the folder
    ``user_keypoints`` (``obj_OBJID.json`` files) when given, else kept from a resumed run, else
    computed (seeded by ``seed``)."""
    save_camera(out / "camera.json", camera)
    models = out / "models"
    models.mkdir(parents=True, exist_ok=True)
    for obj_id in source.obj_ids:
        dst = model_path(models, obj_id)
        if not dst.exists():
            tmp = dst.with_suffix(".ply.tmp")
            shutil.copyfile(source.model_path(obj_id), tmp)
            tmp.replace(dst)
    save_models_info(models_info_path(models), {i: source.models_info[i] for i in source.obj_ids})
    copy_models_eval(source, out)
    return prepare_keypoints(out, {i: source.model_path(i) for i in source.obj_ids}, user_keypoints, seed)


def copy_models_eval(source: DatasetSource, out: Path) -> None:
    """``OUT/DATASET/models_eval/``: the evaluation models beside the source's models (BOP's, or
    the shipped ones of the built-in models), made there first when the source has none
    (:func:`dltpose.datasets.models_eval.ensure_models_eval`: a cache beside the models), or only
    in ``out`` when the source folder cannot be written."""
    from dltpose.cli import note
    from dltpose.datasets.models_eval import ensure_models_eval, models_eval_dir

    src = models_eval_dir(source.models_dir.parent)
    dst = models_eval_dir(out)
    missing = [i for i in source.obj_ids if not model_path(src, i).is_file()]
    if missing:
        try:
            made = ensure_models_eval(source.models_dir, src, missing)
            note(f"made the evaluation models (models_eval/, uniformly remeshed) of objects {made} in {src}")
        except OSError as exc:
            note(f"cannot write {src} ({exc.strerror}): making the evaluation models in {dst} only")
            ensure_models_eval(source.models_dir, dst, source.obj_ids)
            return
    for obj_id in source.obj_ids:
        d = model_path(dst, obj_id)
        if not d.is_file():
            d.parent.mkdir(parents=True, exist_ok=True)
            tmp = d.with_suffix(".ply.tmp")
            shutil.copyfile(model_path(src, obj_id), tmp)
            tmp.replace(d)
    save_models_info(models_info_path(dst), {i: source.models_info[i] for i in source.obj_ids})


def prepare_keypoints(dataset_dir: Path, model_paths: dict[int, Path], user_keypoints: Path | None,
                      seed: int) -> dict[int, np.ndarray]:
    """Make ``dataset_dir/keypoints/obj_OBJID.json`` for every object of ``model_paths`` (object
    id -> its PLY) and return the keypoints (N_k, 3) mm by object id: copied from the folder
    ``user_keypoints`` when given, else kept when already there (a resumed run keeps the
    keypoints its radial maps use), else computed by ``make_keypoints(..., "auto", seed)``."""
    out_kp = {}
    for obj_id, model in model_paths.items():
        dst = keypoints_path(keypoints_dir(dataset_dir), obj_id)
        if user_keypoints is not None:
            ks = load_keypoints(keypoints_path(user_keypoints, obj_id))
            save_keypoints(dst, ks)
        elif dst.is_file():
            ks = load_keypoints(dst)
        else:
            from dltpose.bop.models import load_model
            ks = make_keypoints(load_model(model), "auto", seed=seed)
            ks.obj_id = obj_id
            save_keypoints(dst, ks)
        out_kp[obj_id] = ks.keypoints
    return out_kp


class SceneWorker:
    """One process's worker for ``job``: the dataset, the scaled camera, the keypoints that
    :func:`prepare_dataset_dir` wrote, and one renderer, set up once and used for every scene it
    is given. Call :meth:`close` (or use it as a context manager) to free the renderer.

    While it is open, the process's BLAS library runs on one thread (restored by :meth:`close`).
    A worker's parallelism is the scenes of other workers; its matrix products are small
    ((n, 3) @ (3, 3) over the pixels of a frame), and OpenBLAS's pool threads spin between them,
    which doubled the CPU time of a frame and took the core another worker needed
    (measured with ``bench.render``: docs/measurements.md)."""

    def __init__(self, job: Job):
        from threadpoolctl import ThreadpoolController

        from datagen.renderers import make_renderer

        self.job = job
        self.source = open_dataset(job.dataset, job.bop_path)
        self.camera = scaled_camera(self.source.preset.camera, job.image_scale)
        self.dataset_dir = Path(job.out_dir) / self.source.name
        kp_dir = keypoints_dir(self.dataset_dir)
        self.keypoints = {obj_id: load_keypoints(keypoints_path(kp_dir, obj_id)).keypoints
                          for obj_id in self.source.obj_ids}
        self.textures = None                  # the texture sets of job.textures, scanned once per worker
        if job.textures is not None:
            from datagen.scene.pbr_textures import scan_texture_sets
            self.textures = scan_texture_sets(job.textures).sets
        self.renderer = make_renderer(job.renderer, self.camera, **job.renderer_options)
        self._blas_limit = ThreadpoolController().limit(limits=1, user_api="blas")

    def probe(self, scene, view):
        """The geometry of ``view`` from the renderer's own geometry pass (a renderer whose RGB
        costs far more than its geometry, Cycles, offers it as ``geometry_renderer()``): what
        :class:`datagen.views.ViewChooser` judges a view on before the RGB is rendered. It is the
        geometry the frame is written with, so a seed keeps the same views with either renderer."""
        return self.renderer.geometry_renderer().render(scene, view)

    def render_scene(self, scene_id: int, on_frame=None) -> dict:
        """Sample, settle, render and write one scene (``on_frame()`` after each frame); returns
        its statistics: ``scene_id``, ``frames``, ``removed`` (objects physics took out),
        ``timings`` (seconds per stage of :data:`STAGES`), ``views`` (the camera draws and
        their rejections, :attr:`datagen.views.ViewChooser.stats`; also in the scene's marker)
        and ``file_cpu`` (CPU seconds of encoding and writing the frames' files, by kind: they
        run on the writer's threads, beside the stages; :class:`datagen.writer.SceneWriter`)."""
        from datagen.physics import settle
        from datagen.scene.sample import candidate_views, sample_scene
        from datagen.views import ViewChooser, ViewRule
        from datagen.writer import SceneWriter, rgb_extension

        job, source = self.job, self.source
        recipe = source.preset.recipe
        t = dict.fromkeys(STAGES, 0.0)
        t0 = time.perf_counter()
        scene = sample_scene(source, scene_id, job.seed, textures=self.textures)
        scene.camera = self.camera
        t["sample"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        settle(scene)
        t["physics"] += time.perf_counter() - t0
        chooser = ViewChooser(scene, candidate_views(scene, job.seed, recipe.camera_radius_m,
                                                     recipe.camera_elevation_deg),
                              ViewRule(recipe.min_visible, recipe.min_visib_fract),
                              # A pyrender frame draws its geometry with its colour: it is checked as
                              # rendered. A Cycles frame costs seconds: its geometry is checked first.
                              probe=self.probe if hasattr(self.renderer, "geometry_renderer") else None)
        out = scene_dir(self.dataset_dir / job.split, scene_id)
        writer = SceneWriter(out, scene, self.keypoints, source.models_info, source.preset.objects,
                             rgb_ext=rgb_extension(job.split, job.rgb_format))
        im_id = 0
        while im_id < job.frames:
            t0 = time.perf_counter()
            view = chooser.next()
            t["views"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            images = self.renderer.render(scene, view)
            t["render"] += time.perf_counter() - t0
            if not chooser.accept(images):       # fails the rule (only a frame without a probe can): redraw
                continue
            writer.add_frame(im_id, view, images)
            im_id += 1
            if on_frame:
                on_frame()
        removed = list(scene.physics.get("removed", []))
        writer.finish({"scene_id": scene_id, "seed": job.seed, "frames": im_id, "targets": len(scene.targets),
                       "distractors": len(scene.distractors), "removed_by_physics": removed,
                       "views": dict(chooser.stats, min_visible=chooser.required,
                                     min_visib_fract=chooser.rule.min_visib_fract)})
        t["gt"] += writer.timings["gt"]
        t["write"] += writer.timings["write"]
        return {"scene_id": scene_id, "frames": im_id, "removed": len(removed), "timings": t,
                "views": dict(chooser.stats), "file_cpu": dict(writer.file_cpu)}

    def close(self) -> None:
        self.renderer.close()
        if self._blas_limit is not None:
            self._blas_limit.restore_original_limits()
            self._blas_limit = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
