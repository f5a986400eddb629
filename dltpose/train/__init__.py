"""Training of the radial-map network(s): ``python -m dltpose.train`` (:mod:`dltpose.train.command`).

- :mod:`dltpose.train.loop`: :class:`TrainConfig`, :func:`train` (every network a configuration
  asks for) and :func:`train_model` (one), checkpoints, model cards, TensorBoard.
- :mod:`dltpose.train.distributed`: torchrun's process group and each rank's share of the samples.
- :mod:`dltpose.train.pseudo_symmetries`: the transforms the loss L_P takes its minimum over.
"""
from dltpose.learn.model_card import KIND  # noqa: F401
from dltpose.runs import MODEL_CARD as MODEL_JSON  # noqa: F401  (the model card's file name)
from dltpose.train.distributed import Dist, RankSlice, init_distributed  # noqa: F401
from dltpose.train.loop import TrainConfig, split_scenes, surface_error_image, train, train_model  # noqa: F401
from dltpose.train.pseudo_symmetries import pseudo_symmetry_transforms  # noqa: F401
