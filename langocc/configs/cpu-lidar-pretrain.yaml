# LiDAR-assisted: the cpu preset plus a LiDAR space-carving loss on the density (beams, and the current cameras'
# rays through every 2nd pixel up to the first voxel the LiDAR marks occupied). It is the label-free stand-in for
# the supervised BEVDet4D-Stereo checkpoint the paper starts from: the quickstart trains it for 150 steps, then
# fine-tunes from it with the cpu preset's rendering loss alone (train.init_from). Uses LiDAR at training time only.
inherit: cpu
name: cpu-lidar-pretrain
loss: {lidar_carving_weight: 1.0, carving_pixel_stride: 2}
