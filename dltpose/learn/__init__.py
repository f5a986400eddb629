"""The learned half's parts, shared by training and inference: :mod:`~dltpose.learn.crop` (the
network's input crops), :mod:`~dltpose.learn.augment`, :mod:`~dltpose.learn.samples` (the
instance dataset read from the data contract: BOP layout + per-frame EXR),
:mod:`~dltpose.learn.network` (RadialNet), :mod:`~dltpose.learn.losses`,
:mod:`~dltpose.learn.checkpoint`, :mod:`~dltpose.learn.splits` (the one validation hold-out rule)
and :mod:`~dltpose.learn.model_card` (``model.json``)."""
