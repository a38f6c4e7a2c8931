"""Pictures: BEV label logic and that every picture function writes a readable PNG."""
import numpy as np
import matplotlib.image as mpimg

from langocc.config import GridConfig
from langocc.metrics import FREE_CLASS
from langocc.pipeline.viz import (
    bev_labels,
    bev_similarity,
    pca_rgb,
    save_feature_pca,
    save_query_bev,
    save_query_perspective,
    save_semantic_bev,
    save_tau_sweep,
)
from langocc.pipeline.viz.bev import bev_image

GRID = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(20, 20, 4))


def test_bev_takes_the_highest_occupied_voxel_and_respects_the_mask():
    vol = np.full((2, 2, 3), FREE_CLASS, np.uint8)
    vol[0, 0] = [11, 4, FREE_CLASS]  # road under a car
    vol[1, 1] = [11, FREE_CLASS, 16]
    mask = np.ones_like(vol)
    mask[1, 1, 2] = 0
    assert bev_labels(vol).tolist() == [[4, FREE_CLASS], [FREE_CLASS, 16]]
    assert bev_labels(vol, mask).tolist() == [[4, FREE_CLASS], [FREE_CLASS, 11]]
    img = bev_image(vol)
    assert img.shape == (2, 2, 3)
    # driving direction up, left side left: voxel (x=1 (ahead), y=1 (left)) lands top-left
    assert tuple(img[0, 0]) == (0, 175, 0)


def test_pictures_are_written(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.choice([4, 11, 15, FREE_CLASS], size=GRID.shape).astype(np.uint8)
    pred = gt.copy()
    pred[:5] = 16
    p = save_semantic_bev(pred, gt, tmp_path / "bev.png", mask_camera=np.ones_like(gt), bounds=GRID.bounds, title="t")
    assert mpimg.imread(p).ndim == 3
    save_tau_sweep([0.05, 0.1, 0.2], [0.5, 0.6, 0.55], [0.1, 0.12, 0.11], tmp_path / "sweep.png", chosen_tau=0.1)
    maps = [rng.normal(size=(6, 10, 16)).astype(np.float32) for _ in range(2)]
    rgb = pca_rgb(maps)
    assert rgb[0].shape == (6, 10, 3) and 0 <= rgb[0].min() and rgb[0].max() <= 1
    imgs = [np.zeros((24, 40, 3), np.uint8)] * 2
    save_feature_pca(imgs, maps, maps, ["CAM_FRONT", "CAM_BACK"], tmp_path / "pca.png")
    sim = rng.uniform(-1, 1, size=GRID.shape).astype(np.float32)
    dens = (gt != FREE_CLASS).astype(np.float32)
    b = bev_similarity(sim, dens, 0.5)
    assert np.isnan(b[(gt == FREE_CLASS).all(axis=2)]).all()
    save_query_bev(sim, dens, 0.5, tmp_path / "qbev.png", "a car", bounds=GRID.bounds)
    K = np.array([[50.0, 0, 40], [0, 50, 24], [0, 0, 1]])
    T_ego_cam = np.eye(4)
    T_ego_cam[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    save_query_perspective(sim, dens, 0.5, GRID, imgs[0], K, T_ego_cam, tmp_path / "qcam.png", "a car", "CAM_FRONT")
    for name in ("sweep.png", "pca.png", "qbev.png", "qcam.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert not list(tmp_path.glob("*.tmp-*"))
