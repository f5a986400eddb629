"""pipelines: staged jobs that join :mod:`datagen` and :mod:`dltpose` (generation, training,
evaluation, reports). Holds no algorithms of its own.

The commands and what they run: :mod:`~pipelines.train_from_synthetic`,
:mod:`~pipelines.evaluate_bop`, :mod:`~pipelines.demo`, their configuration
(:mod:`~pipelines.config`) and stages (:mod:`~pipelines.stages`). The engine that runs stages
(:mod:`pipelines.engine`) and the report (:mod:`pipelines.report`) are packages of their own."""
from dltpose import moved as _moved

# Old module names, importable for one release (see dltpose.moved).
_moved.register({
    "pipelines.graph": "pipelines.engine.graph",
    "pipelines.runner": "pipelines.engine.runner",
    "pipelines.guard": "pipelines.engine.guard",
})
