# The paper's configuration (LangOcc, 3DV 2025): 256x704 input, ResNet-50, 200x200x16 grid, horizon 12.
name: paper
# grid.lookup bounds: the authors' grid_sample(align_corners=True) over the bounds (voxel 0 on -1.0 m in z, not the
# Occ3D centre -0.8 m; docs/model.md)
grid: {bounds: [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], shape: [200, 200, 16], lookup: bounds}
model:
  backbone: resnet50
  pretrained: true
  # ImageNet weights: a torchvision state-dict file (e.g. resnet50-0676ba61.pth); unset, torchvision's cached file
  # when present, else random init with a warning
  backbone_weights: null
  image_size: [256, 704]
  neck_channels: 256
  feature_stride: 16
  depth_bins: [1.0, 45.0, 0.5]
  lift_channels: 32
  decoder_channels: [32, 64, 128]
  decoder_out: 256
  head_hidden: 256
  head_layers: 3
  head_activation: relu
  rgb_render: authors            # RGB baseline (model.rgb_head, loss.name rgb_l1): the authors' per-sample colours
  normalize_voxel_features: true  # F.normalize of every voxel's feature before rendering and the point readout
  temporal_stereo: true           # BEVStereo-style cost volume against the previous keyframe (data.num_input_frames 2)
  stereo_cost: authors            # BEVStereo's: SAD of the stride-4 backbone maps, softmax, into the depth net
  depth_net: camera_aware         # BEVDepth's: the 27 camera parameters gate the depth and context branches (MLP + SE)
  depth_aspp_channels: 96         # ASPP in the depth branch, 96 wide, no deformable conv (BEVDet's stereo depthnet_cfg)
  depth_dcn: false
  temporal_fusion: concat         # BEVDet4D's: [current volume | previous volume without gradient] into the decoder
  stereo_reference_frame: true    # BEVStereo4D's extra reference: keyframe t-2 gives t-1 its stereo cost, not lifted
  stereo_validity: first_channel  # BEVStereo's: a bin is unseen where the last group's first channel samples exactly 0
  frustum_cells: corners          # BEVDet's frustum: cells spread linspace(0, W - 1, w); stereo align_corners=True
# 50 coarse intervals with jittered edges, then 100 importance intervals from their weights; only the 100 rendered
render: {near: 0.05, far: 40.0, n_samples: 50, importance_samples: 100, sampler: proposal, stratified: true}
loss: {name: cos_guided_mse}
data:
  horizon: 12
  rays_per_sample: 8192            # Full (L = 512)
  rays_per_sample_reduced: 14336   # Reduced (L' = 128)
  ray_source: lidar
  ray_filter: range                # LiDAR pixels with render.near <= distance < render.far
  num_input_frames: 3              # t and t-1 lifted (BEVStereo's 2 frames), t-2 the stereo reference of t-1
  # the authors' (BEVDet) augmentation: per camera resize / crop, rotation and flip; per sample a BEV flip
  augment: {ida_resize: [-0.06, 0.11], ida_rotate_deg: 5.4, ida_flip: true, bda_flip: true}
  # samples (rays, teacher targets) built by 4 worker processes per GPU while it steps (docs/training.md,
  # "Sample workers"); the samples do not change
  workers: 4
# the authors' lr schedule (warmup from 1e-3 lr, constant through epoch 7, cosine per epoch) and EMA ramp
train: {epochs: 18, batch_size: 4, lr: 1.0e-4, weight_decay: 1.0e-2, warmup_steps: 200, grad_clip: 5.0, ema: true,
        lr_schedule: authors, ema_ramp: authors}
