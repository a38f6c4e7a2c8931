"""The training stage: stream the Arrow feature cache into the rendering-supervised LangOcc model.

Modules (one job each):

* :mod:`.run`             -- ``train_from_cache``: fit the config to the cache and reducer, then train.
* :mod:`.source`          -- the cache's scenes of one split, keyframe by keyframe.
* :mod:`.stream`          -- epoch plans (scene order, cross-scene shuffle buffer, DDP sharding) and scene-by-scene
  streaming with a temporal window buffer: each cached camera row is read once per epoch.
* :mod:`.batch`           -- one training sample: the keyframe's cameras as model input plus rays drawn over
  t-H..t+H (and LiDAR carving labels).
* :mod:`.prefetch`        -- samples built in worker processes while the model steps.
* :mod:`.checks`          -- range checks of the training settings.
* :mod:`.objective`       -- the loss terms: rendering distillation, LiDAR carving.
* :mod:`.trainer`         -- the optimisation loop (AdamW, clipping, AMP, DDP, checkpoints, metrics).
* :mod:`.schedule`, :mod:`.ema`, :mod:`.initial_weights`, :mod:`.resume`, :mod:`.distributed`,
  :mod:`.metrics_log`  -- learning-rate schedule, weight average, initial weights, resume checks, processes and
  devices, metric records.
* :mod:`.geometry`        -- geometric IoU and depth of a trained density against Occ3D, with image-free baselines.

Checkpoints and the keyframe -> model-input conversion are formats shared with evaluation:
:mod:`langocc.pipeline.formats.checkpoint`, :mod:`langocc.pipeline.formats.model_input`.
"""
