"""datagen: physics-placed synthetic scenes of a dataset's objects, rendered with Blender (Cycles)
or pyrender, written in the BOP layout with one EXR of exact ground truth per frame.

One way through the package, each part reading only those before it:
:mod:`datagen.scene` (the description: :class:`~datagen.scene.Scene` and its sampling from a
preset and a seed), :mod:`datagen.physics` (settles the drop poses in Blender's rigid-body world,
through :mod:`datagen.blender_io`), :mod:`datagen.renderers` (scene + view -> one frame's images),
:mod:`datagen.instance_info` and :mod:`datagen.writer` (images + scene -> BOP files),
:mod:`datagen.job` (one scene end to end), :mod:`datagen.runners` and :mod:`datagen.ray_backend`
(many scenes), :mod:`datagen.render` (the command); :mod:`datagen.annotate` writes the EXRs of
an official BOP split from its poses and masks with the same geometry pass.

Builds on :mod:`dltpose.bop` (the data format), :mod:`dltpose.datasets.presets` (scene recipes) and
:mod:`dltpose.datasets` (the object models)."""
from dltpose import moved as _moved

# Modules that moved into the packages above; the old names import for one release.
_moved.register({
    "datagen.render_pyrender": "datagen.renderers.pyrender",
    "datagen.render_blender": "datagen.renderers.blender",
    "datagen.renderer": "datagen.renderers",
    "datagen.sample": "datagen.scene.sample",
    "datagen.textures": "datagen.scene.textures",
})
