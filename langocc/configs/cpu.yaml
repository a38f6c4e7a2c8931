# CPU preset: trains on the quickstart synthetic world (6 scenes x 20 keyframes) in <= 10 minutes on 2 cores.
# Measured margins and the commands that reproduce them: docs/training.md. lr 5e-3 and 4096 rays per sample (a
# step costs the same as with 1024: the image backbone dominates) gave IoU 0.212 vs 0.171 and depth delta<1.25 0.57 vs 0.17;
# position_channels and the paper's horizon 12 then 0.322 (150 steps; 0.340 after the 9-minute budget).
inherit: paper
name: cpu
grid: {bounds: [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], shape: [80, 80, 16]}
model:
  backbone: resnet18
  pretrained: false
  image_size: [128, 224]
  neck_channels: 64
  feature_stride: 8
  depth_bins: [1.0, 41.0, 1.0]
  lift_channels: 16
  decoder_channels: [16, 32]
  decoder_out: 32
  head_hidden: 32
  head_layers: 2
  unit_features: true
  position_channels: true
render: {near: 0.05, far: 40.0, n_samples: 48, stratified: true}
# |psi| = 1 per voxel and MSE on the unnormalised rendered feature: rays must become opaque to match the teacher
# (the anchor's normalised cos-guided loss, loss {name: cos_guided_mse, normalize_pred: true} with
# unit_features false, left the density without geometry at this budget; docs/training.md has both measured)
loss: {name: mse, normalize_pred: false}
data:
  {horizon: 12, rays_per_sample: 4096, ray_source: lidar, shuffle_buffer: 8,
   augment: {ida_resize: [0.0, 0.0], ida_rotate_deg: 0.0, ida_flip: false, bda_flip: false},
   # on 2 cores a worker process takes a core from torch's two threads (docs/training.md, "Sample workers")
   workers: 0}
train:
  epochs: 6
  max_minutes: 9.0
  batch_size: 1
  lr: 5.0e-3
  weight_decay: 1.0e-2
  warmup_steps: 20
  min_lr: 1.0e-5
  grad_clip: 5.0
  ema: false
  density_init: 0.03
  checkpoint_every: 100
  log_every: 10
  num_threads: 2
