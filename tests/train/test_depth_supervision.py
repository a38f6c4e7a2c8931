"""BEVDepth-style LiDAR depth targets of the depth distribution (langocc.depth_supervision) and their loss."""
import numpy as np
import pytest
import torch

from langocc.depth_supervision import NO_DEPTH, depth_bin_targets
from langocc.losses import depth_distribution_bce

# a camera at the ego origin looking along +x (camera z = ego x, camera x = -ego y, camera y = -ego z)
T_FORWARD = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
K = np.array([[40.0, 0, 31.5], [0, 40.0, 15.5], [0, 0, 1]])  # 64 x 32 image, principal point at its centre
BINS = (1.0, 41.0, 1.0)  # centres 1, 2, ..., 40 m


def _targets(points):
    return depth_bin_targets([np.asarray(points, dtype=np.float64)], K[None], T_FORWARD[None], (32, 64), (4, 8), BINS)[0]


def test_a_return_marks_the_nearest_bin_of_its_cell():
    # straight ahead at 10.3 m: pixel (31.5, 15.5), the cell (row 2, col 4) of an 8 x 4 map of 8-pixel cells
    out = _targets([[10.3, 0.0, 0.0]])
    assert out.dtype == np.int16 and out.shape == (4, 8)
    assert out[2, 4] == 9  # centre d_9 = 10 m is the nearest to 10.3 m
    assert (np.delete(out.ravel(), 2 * 8 + 4) == NO_DEPTH).all()


def test_the_nearest_return_of_a_cell_wins_and_unseen_or_out_of_range_returns_drop_out():
    pts = [[20.0, 0.0, 0.0], [12.0, 0.0, 0.0],  # one cell: the nearer return is the visible surface
           [-5.0, 0.0, 0.0],                   # behind the camera
           [10.0, 30.0, 0.0],                  # left of the image
           [60.0, -2.0, 0.0],                  # beyond the last bin (40.5 m)
           [0.4, 0.0, -0.1]]                   # nearer than the first bin's lower edge (0.5 m), in row 3
    out = _targets(pts)
    assert out[2, 4] == 11
    assert (out >= 0).sum() == 1
    # pixel-centre cells: u = 31.5 + 40 y' / x, the cell of pixel u is floor((u + 0.5) / 8)
    y = -(8 * 6 - 0.5 - 31.5) * 10.0 / 40.0  # u = 47.5 -> first pixel of cell 6
    assert _targets([[10.0, y - 1e-6, 0.0]])[2, 6] == 9 and _targets([[10.0, y + 1e-3, 0.0]])[2, 5] == 9


def test_depth_bce_is_bevdepths_sum_over_bins_averaged_over_cells_with_a_target():
    D = 4
    p = torch.full((1, 1, D, 1, 3), 1.0 / D, requires_grad=True)
    k = torch.tensor([[[[2, NO_DEPTH, 0]]]], dtype=torch.int16)
    one = -np.log(1 / D) - (D - 1) * np.log(1 - 1 / D)
    loss = depth_distribution_bce(p, k)
    assert loss.item() == pytest.approx(one, rel=1e-6)  # two cells with a target, the same BCE each
    loss.backward()
    assert torch.all(p.grad[..., 1] == 0)  # the cell without a return gets no gradient
    assert p.grad[0, 0, 2, 0, 0] < 0 < p.grad[0, 0, 1, 0, 0]
    none = depth_distribution_bce(p, torch.full_like(k, NO_DEPTH))
    assert none.item() == 0.0 and none.requires_grad
