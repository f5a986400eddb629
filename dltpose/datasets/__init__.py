"""Datasets: where a dataset's models come from and what is known about it.

- :mod:`dltpose.datasets.source`: :func:`open_dataset` (a BOP root, a custom folder, or the
  built-in IC-BIN stand-ins) -> :class:`DatasetSource`.
- :mod:`dltpose.datasets.presets`: the dataset presets (``assets/presets/*.yaml``).
- :mod:`dltpose.datasets.models_info`: BOP's models_info computed from PLY models
  (``python -m dltpose.models_info``).
- :mod:`dltpose.datasets.builtin_models`: the built-in IC-BIN stand-in models.
- :mod:`dltpose.datasets.symmetry_check`: the symmetries models_info lists, checked against the
  meshes when a dataset or a data folder is opened (``DLTPOSE_TRUST_SYMMETRIES=1`` skips it).
- :mod:`dltpose.datasets.info`: ``python -m dltpose.dataset_info``, show and check a dataset.
"""
from dltpose.datasets.source import BOP_DATASETS_PAGE, DatasetSource, open_dataset  # noqa: F401
