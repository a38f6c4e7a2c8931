"""The training stage: stream the Arrow feature cache into the rendering-supervised LangOcc model.

Modules (one job each):

* :mod:`.stream`     -- epoch plans (scene order, cross-scene shuffle buffer, DDP sharding) and scene-by-scene
  streaming with a temporal window buffer: each cached camera row is read once per epoch.
* :mod:`.batch`      -- one training sample: the keyframe's cameras as model input plus rays drawn over t-H..t+H.
* :mod:`.schedule`   -- learning-rate schedule (linear warmup, then cosine).
* :mod:`.checkpoint` -- atomic checkpoints holding everything ``--resume`` needs.
* :mod:`.trainer`    -- the optimisation loop (AdamW, clipping, EMA, AMP, DDP, metrics).
"""
