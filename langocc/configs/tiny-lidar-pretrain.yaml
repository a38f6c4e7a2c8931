# LiDAR-assisted: the tiny preset plus the LiDAR space-carving loss of cpu-lidar-pretrain (the quickstart --tiny
# pretrain stage, for tests and CI). Uses LiDAR at training time only.
inherit: tiny
name: tiny-lidar-pretrain
loss: {lidar_carving_weight: 1.0, carving_pixel_stride: 2}
