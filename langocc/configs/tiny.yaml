# Tiny preset for tests and CI: the paper's pipeline at toy sizes, a few seconds per step on one CPU core; it proves
# the plumbing, not the science. It shrinks every size of the paper's setting (grid, input, widths, samples, rays),
# uses horizon 1 and stops after 4 steps.
inherit: paper
name: tiny
grid: {bounds: [-20.0, -20.0, -1.0, 20.0, 20.0, 5.4], shape: [20, 20, 4]}
model:
  backbone: resnet18
  pretrained: false
  image_size: [64, 112]
  neck_channels: 32
  feature_stride: 16
  depth_bins: [1.0, 25.0, 3.0]
  lift_channels: 8
  decoder_channels: [8, 16]
  decoder_out: 16
  head_hidden: 16
  head_layers: 1
  temporal_stereo: false
  depth_net: plain      # the cpu preset's (the paper's camera-aware net has its own tests)
  temporal_fusion: mean # the cpu preset's fusion, without a stereo reference keyframe
  stereo_reference_frame: false
  frustum_cells: centres
render: {near: 0.05, far: 30.0, n_samples: 8, importance_samples: 16, sampler: proposal, stratified: true}
data:
  {horizon: 1, rays_per_sample: 256, rays_per_sample_reduced: null, ray_source: lidar, num_input_frames: 1,
   shuffle_buffer: 4,
   augment: {ida_resize: [0.0, 0.0], ida_rotate_deg: 0.0, ida_flip: false, bda_flip: false}, workers: 0}
train:
  epochs: 1
  max_steps: 4
  batch_size: 1
  lr: 1.0e-3
  warmup_steps: 2
  ema: true
  lr_schedule: cosine_steps
  ema_ramp: warmup
  checkpoint_every: 2
  log_every: 1
  num_threads: 1
