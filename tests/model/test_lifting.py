"""LSS lifting: frustum geometry and the scatter-add pooling against a naive Python loop."""
import numpy as np
import pytest
import torch

from langocc.config import GridConfig
from langocc.model.lifting import depth_bin_centres, frustum_points, pool_frustum_to_voxels

GRID = GridConfig(bounds=(-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), shape=(4, 4, 2))


def _naive_pool(depth_prob, context, points, grid):
    B, N, D, h, w = depth_prob.shape
    C = context.shape[2]
    X, Y, Z = grid.shape
    lo = np.array(grid.bounds[:3])
    vs = np.array(grid.voxel_size)
    out = [torch.zeros(C, X, Y, Z, dtype=context.dtype) for _ in range(B)]
    for b in range(B):
        for n in range(N):
            for k in range(D):
                for i in range(h):
                    for j in range(w):
                        ijk = np.floor((points[b, n, k, i, j].numpy() - lo) / vs).astype(int)
                        if np.all(ijk >= 0) and np.all(ijk < np.array(grid.shape)):
                            out[b][:, ijk[0], ijk[1], ijk[2]] = (
                                out[b][:, ijk[0], ijk[1], ijk[2]] + depth_prob[b, n, k, i, j] * context[b, n, :, i, j]
                            )
    return torch.stack(out)


def test_pooling_equals_a_naive_loop_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    B, N, D, h, w, C = 2, 2, 3, 2, 3, 4
    depth = torch.rand(B, N, D, h, w, generator=g, dtype=torch.float64).requires_grad_(True)
    ctx = torch.randn(B, N, C, h, w, generator=g, dtype=torch.float64).requires_grad_(True)
    pts = torch.rand(B, N, D, h, w, 3, generator=g, dtype=torch.float64) * torch.tensor([5.0, 5.0, 2.6]) - torch.tensor(
        [2.5, 2.5, 1.3])  # some points fall outside the grid
    fast = pool_frustum_to_voxels(depth, ctx, pts, GRID)
    naive = _naive_pool(depth, ctx, pts, GRID)
    assert fast.shape == (B, C, 4, 4, 2)
    assert torch.allclose(fast, naive, atol=1e-12)
    assert naive.abs().sum() > 0
    upstream = torch.randn(fast.shape, generator=g, dtype=torch.float64)
    gd_f, gc_f = torch.autograd.grad((fast * upstream).sum(), [depth, ctx])
    gd_n, gc_n = torch.autograd.grad((naive * upstream).sum(), [depth, ctx])
    assert torch.allclose(gd_f, gd_n, atol=1e-12) and torch.allclose(gc_f, gc_n, atol=1e-12)


def test_frustum_points_project_back_to_their_cells_at_their_depth():
    K = torch.tensor([[[[100.0, 0.0, 63.5], [0.0, 90.0, 31.5], [0.0, 0.0, 1.0]]]])
    T = torch.eye(4)[None, None].clone()
    T[0, 0, :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam z -> ego x
    T[0, 0, :3, 3] = torch.tensor([1.0, 0.5, 1.6])
    depths = depth_bin_centres((1.0, 5.0, 1.0))
    assert depths.tolist() == [1.0, 2.0, 3.0, 4.0]
    pts = frustum_points(K, T, (64, 128), (4, 8), depths)  # stride 16
    assert pts.shape == (1, 1, 4, 4, 8, 3)
    p_cam = (pts[0, 0] - T[0, 0, :3, 3]) @ T[0, 0, :3, :3]  # R^T (p - t)
    assert torch.allclose(p_cam[..., 2], depths.view(4, 1, 1).expand(4, 4, 8), atol=1e-5)
    uv = (p_cam @ K[0, 0].T)[..., :2] / p_cam[..., 2:3]
    assert torch.allclose(uv[0, 0, 0], torch.tensor([7.5, 7.5]), atol=1e-4)  # cell centre (0.5 * 16 - 0.5)
    assert torch.allclose(uv[2, 3, 7], torch.tensor([119.5, 55.5]), atol=1e-4)
    assert depth_bin_centres((1.0, 45.0, 0.5)).numel() == 88


def test_frustum_cells_at_pixel_centres_or_corner_to_corner_as_bevdet():
    from langocc.model.lifting import cell_pixels

    # centres: cell j covers pixels [j s, (j + 1) s) of stride s, its centre (j + 1/2) s - 1/2
    assert cell_pixels(4, 16).tolist() == [1.5, 5.5, 9.5, 13.5]
    # corners: BEVDet's linspace(0, W - 1, w): first cell at pixel 0, last at W - 1
    assert cell_pixels(4, 16, "corners").tolist() == [0.0, 5.0, 10.0, 15.0]
    assert cell_pixels(1, 16, "corners").tolist() == [0.0]
    with pytest.raises(ValueError, match="frustum_cells"):
        cell_pixels(4, 16, "edges")


@pytest.mark.parametrize("cells", ["centres", "corners"])
def test_frustum_points_project_back_to_their_cells_pixels_and_stereo_samples_read_the_cell_back(cells):
    """x_k(i, j) = T d_k K^-1 [u_j, v_i, 1] projects to (u_j, v_i) at every depth; the stereo sampling of the same
    camera (zero motion) at those projections reads each cell's own feature (align_corners matched to the cells)."""
    from langocc.model.lifting import cell_pixels
    from langocc.model.stereo import project_to_camera, sample_features

    H, W, h, w = 64, 112, 8, 14
    K = torch.tensor([[90.0, 0.0, 55.5], [0.0, 90.0, 31.5], [0.0, 0.0, 1.0]])[None, None]
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = torch.tensor([1.0, 0.5, 1.6])
    T = T[None, None]
    depths = torch.tensor([2.0, 7.5, 30.0])
    pts = frustum_points(K, T, (H, W), (h, w), depths, cells)  # (1, 1, 3, h, w, 3)
    cam = torch.einsum("ij,dhwj->dhwi", torch.linalg.inv(T[0, 0])[:3, :3], pts[0, 0]) + torch.linalg.inv(T[0, 0])[:3, 3]
    uv = torch.einsum("ij,dhwj->dhwi", K[0, 0], cam)
    uv = uv[..., :2] / uv[..., 2:]
    torch.testing.assert_close(uv[..., 0], cell_pixels(w, W, cells).expand(3, h, w), atol=1e-3, rtol=0)
    torch.testing.assert_close(uv[..., 1], cell_pixels(h, H, cells)[:, None].expand(3, h, w), atol=1e-3, rtol=0)
    feats = torch.arange(h * w, dtype=torch.float32).view(1, 1, 1, h, w)
    grid, valid = project_to_camera(pts, K, T, (H, W), cells)
    assert valid.all()
    read = sample_features(feats, grid, valid, cells)[0, 0, 0]  # (3, h, w)
    torch.testing.assert_close(read, feats[0, 0, 0].expand(3, h, w), atol=2e-2, rtol=0)
    from langocc.config import load_config

    assert load_config("paper").model.frustum_cells == "corners" and load_config("cpu").model.frustum_cells == "centres"
    assert load_config("paper").model.stereo_validity == "first_channel"
    other = "corners" if cells == "centres" else "centres"
    wrong = sample_features(feats, grid, valid, other)[0, 0, 0]
    assert (wrong - feats[0, 0, 0]).abs().max() > 0.1  # the other convention reads between the cells
