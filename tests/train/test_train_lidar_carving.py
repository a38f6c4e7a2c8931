"""Space carving of the model grid from LiDAR returns (langocc.lidar_carving) and its loss."""
import numpy as np
import pytest
import torch

from langocc.config import GridConfig
from langocc.carving_march import mark_voxels
from langocc.lidar_carving import FREE, OCCUPIED, UNKNOWN, carve_free, carve_free_until_occupied, carve_occupancy
from langocc.model.lifting import frustum_voxel_index
from langocc.losses import carving_bce

ROW = GridConfig((0.0, 0.0, 0.0, 10.0, 1.0, 1.0), (10, 1, 1))  # ten 1 m voxels along x


def test_a_beam_empties_the_voxels_it_crosses_and_fills_the_one_it_ends_in():
    lab = carve_occupancy(np.array([0.5, 0.5, 0.5]), np.array([[7.3, 0.5, 0.5]]), ROW, step=0.1,
                          margin=0.5)
    # reach 6.8 - 0.5 = 6.3 m: samples up to x = 6.8 (voxel 6); the return is in voxel 7; 8 and 9 lie behind it
    assert lab[:, 0, 0].tolist() == [FREE] * 7 + [OCCUPIED] + [UNKNOWN] * 2


def test_occupied_wins_over_free_and_points_outside_only_carve():
    o = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    p = np.array([[8.5, 0.5, 0.5], [3.2, 0.5, 0.5], [25.0, 0.5, 0.5]])  # the third ends outside the grid
    lab = carve_occupancy(o, p, ROW, step=0.05, margin=0.0)
    assert lab[3, 0, 0] == OCCUPIED and lab[8, 0, 0] == OCCUPIED  # voxel 3 is crossed by two beams but hit by one
    assert (lab[[0, 1, 2, 4, 5, 6, 7, 9], 0, 0] == FREE).all()  # voxel 9: only the outside beam crosses it


def test_a_subset_of_beams_carves_but_every_return_marks_its_voxel():
    rng = np.random.default_rng(0)
    p = np.stack([rng.uniform(0, 10, 200), np.full(200, 0.5), np.full(200, 0.5)], 1)
    full = carve_occupancy(np.array([0.0, 0.5, 0.5]), p, ROW, step=0.1)
    some = carve_occupancy(np.array([0.0, 0.5, 0.5]), p, ROW, step=0.1, carve_rays=3,
                           rng=np.random.default_rng(1))
    assert ((full == OCCUPIED) == (some == OCCUPIED)).all()
    assert (full == OCCUPIED).all()
    with pytest.raises(ValueError, match="step"):
        carve_occupancy(np.zeros(3), p, ROW, step=0.0)


def test_camera_rays_empty_the_air_up_to_the_first_occupied_voxel_or_the_whole_path():
    two_rows = GridConfig((0.0, 0.0, 0.0, 10.0, 2.0, 1.0), (10, 2, 1))  # 10 x 2 x 1 voxels of 1 m
    lab = np.full((10, 2, 1), UNKNOWN, np.int8)
    lab[6, 0, 0] = OCCUPIED
    lab[8, 0, 0] = OCCUPIED  # behind the first one: stays as it is, and so does the unknown voxel between
    o = np.array([[0.5, 0.5, 0.5], [0.5, 1.5, 0.5]])
    u = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    carve_free_until_occupied(lab, o, u, two_rows, step=0.1, max_range=30.0)
    assert lab[:, 0, 0].tolist() == [FREE] * 6 + [OCCUPIED, UNKNOWN, OCCUPIED, UNKNOWN]
    assert (lab[:, 1, 0] == FREE).all()  # the second row's ray meets nothing: its whole in-grid path is free
    short = np.full((10, 2, 1), UNKNOWN, np.int8)
    carve_free_until_occupied(short, o[:1], u[:1], two_rows, step=0.1, max_range=3.0)
    assert short[:, 0, 0].tolist() == [FREE] * 4 + [UNKNOWN] * 6  # samples up to s = 3.0 (x = 3.5)
    with pytest.raises(ValueError, match="max_range"):
        carve_free_until_occupied(short, o, u, two_rows, step=0.1, max_range=0.0)


def test_carving_bce_hand_values_and_unknown_voxels():
    d = torch.tensor([0.9, 0.2, 0.5], requires_grad=True)
    loss = carving_bce(d, torch.tensor([1, 0, -1], dtype=torch.int8))
    assert loss.item() == pytest.approx((-np.log(0.9) - np.log(0.8)) / 2, rel=1e-6)
    loss.backward()
    assert d.grad[2] == 0 and d.grad[0] < 0 < d.grad[1]
    none = carving_bce(d, torch.full((3,), -1, dtype=torch.int8))
    assert none.item() == 0.0 and none.requires_grad


def test_balanced_carving_bce_weighs_occupied_and_free_halves_equally():
    d = torch.tensor([0.9, 0.2, 0.4, 0.1, 0.5])
    y = torch.tensor([1, 0, 0, 0, -1], dtype=torch.int8)
    free = (-np.log(0.8) - np.log(0.6) - np.log(0.9)) / 3
    assert carving_bce(d, y, balance=True).item() == pytest.approx((-np.log(0.9) + free) / 2, rel=1e-6)
    assert carving_bce(d, y).item() == pytest.approx((-np.log(0.9) + 3 * free) / 4, rel=1e-6)
    # one occupied voxel among many free ones keeps half the loss: its gradient does not shrink with their count
    many = torch.cat([torch.tensor([0.5]), torch.full((999,), 0.1)]).requires_grad_(True)
    carving_bce(many, torch.cat([torch.ones(1), torch.zeros(999)]).to(torch.int8), balance=True).backward()
    assert many.grad[0].item() == pytest.approx(-0.5 / 0.5, rel=1e-5)
    # labels with one class only: the mean over that class
    assert carving_bce(d[1:4], y[1:4], balance=True).item() == pytest.approx(free, rel=1e-6)


def _first_hit_reference(labels, o, u, grid, step, max_range):
    """Ray by ray in plain numpy: every in-grid sample s_k = k step before the first occupied one becomes free."""
    out = labels.copy()
    lo, vs = np.array(grid.bounds[:3]), np.array(grid.voxel_size)
    for r in range(len(o)):
        for s in np.arange(0.0, max_range + 0.5 * step, step, dtype=np.float32):
            ijk = np.floor((o[r] + s * u[r] - lo) / vs).astype(int)
            if ((ijk < 0) | (ijk >= grid.shape)).any():
                continue
            if labels[tuple(ijk)] == OCCUPIED:
                break
            out[tuple(ijk)] = FREE
    return out


@pytest.mark.parametrize("block", [1, 3, 16])
def test_blocked_camera_carving_equals_visiting_every_sample(block):
    grid = GridConfig((-6.0, -4.0, -1.0, 6.0, 4.0, 2.0), (12, 8, 3))
    rng = np.random.default_rng(block)
    lab = np.where(rng.random((12, 8, 3)) < 0.08, OCCUPIED, UNKNOWN).astype(np.int8)
    # rays from inside and outside the grid, some parallel to an axis, some pointing away from it
    o = np.concatenate([rng.uniform([-5, -3, 0], [5, 3, 1], size=(60, 3)), rng.uniform(-12, 12, size=(40, 3))])
    u = rng.normal(size=(100, 3))
    u[:10, 2] = 0.0
    u[10:15, :2] = 0.0
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o, u = o.astype(np.float32), u.astype(np.float32)
    expect = _first_hit_reference(lab, o, u, grid, 0.25, 15.0)
    got = carve_free_until_occupied(lab.copy(), o, u, grid, step=0.25, max_range=15.0, block=block)
    assert (expect == FREE).sum() > 50
    np.testing.assert_array_equal(got, expect)


def test_beam_carving_equals_visiting_every_sample_to_the_return():
    grid = GridConfig((-6.0, -4.0, -1.0, 6.0, 4.0, 2.0), (12, 8, 3))
    rng = np.random.default_rng(7)
    o = rng.uniform([-2, -2, 0], [2, 2, 1], size=(80, 3)).astype(np.float32)
    p = rng.uniform([-15, -10, -2], [15, 10, 3], size=(80, 3)).astype(np.float32)  # many returns outside the grid
    step, margin = 0.25, 0.3
    expect = np.full(grid.shape, UNKNOWN, np.int8)
    lo, vs = np.array(grid.bounds[:3]), np.array(grid.voxel_size)

    def voxel(x):
        ijk = np.floor((x - lo) / vs).astype(int)
        return None if ((ijk < 0) | (ijk >= grid.shape)).any() else tuple(ijk)

    length = np.linalg.norm(p - o, axis=1)
    for r in range(len(o)):
        u = (p[r] - o[r]) / length[r]
        for s in np.arange(0.0, (length - margin).max() + step, step, dtype=np.float32):
            if s <= length[r] - margin and (v := voxel(o[r] + s * u)) is not None:
                expect[v] = FREE
    for x in p:
        if (v := voxel(x)) is not None:
            expect[v] = OCCUPIED
    got = carve_occupancy(o, p, grid, step=step, margin=margin)
    assert (got == FREE).sum() > 30
    np.testing.assert_array_equal(got, expect)


@pytest.mark.parametrize("stop_at_occupied", [False, True])
def test_compiled_march_gives_the_tensor_marchs_labels_to_the_bit(stop_at_occupied):
    # origins and directions on the voxel lattice put many samples exactly on voxel faces, where a different
    # float32 rounding would change the voxel
    grid = GridConfig((-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), (16, 16, 8))
    rng = np.random.default_rng(11)
    o = np.concatenate([rng.integers(-6, 6, size=(150, 3)).astype(np.float32) * 0.4,
                        rng.uniform(-20, 20, size=(150, 3)).astype(np.float32)])
    u = np.concatenate([rng.integers(-2, 3, size=(150, 3)), rng.normal(size=(150, 3))]).astype(np.float32)
    u[(u == 0).all(axis=1)] = [1, 0, 0]
    u = (u / np.linalg.norm(u, axis=1, keepdims=True)).astype(np.float32)
    limit = torch.from_numpy(rng.uniform(1, 30, size=300).astype(np.float32))
    start = np.where(rng.random((16, 16, 8)) < 0.05, OCCUPIED, UNKNOWN).astype(np.int8)
    got = {}
    for compiled in (False, True):
        labels = torch.from_numpy(start.copy())
        carve_free(labels.view(-1), torch.from_numpy(o), torch.from_numpy(u), 0.4, 30.0, limit, grid,
                   stop_at_occupied=stop_at_occupied, compiled=compiled)
        got[compiled] = labels.numpy()
    assert (got[True] == FREE).sum() > 200
    np.testing.assert_array_equal(got[True], got[False])


def test_compiled_voxel_marking_equals_the_tensor_voxel_index():
    grid = GridConfig((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (80, 80, 16))
    rng = np.random.default_rng(3)
    lattice = rng.integers(-45, 45, size=(4000, 3)).astype(np.float32) * np.float32(0.4)  # on voxel faces
    points = np.concatenate([lattice, rng.uniform(-45, 45, size=(4000, 3)).astype(np.float32)])
    f, inside = frustum_voxel_index(torch.from_numpy(points), grid)
    expect = torch.full(tuple(grid.shape), UNKNOWN, dtype=torch.int8)
    expect.view(-1)[f[inside]] = OCCUPIED
    got = np.full(grid.shape, UNKNOWN, np.int8)
    mark_voxels(got.reshape(-1), points, np.asarray(grid.bounds[:3], np.float32),
                np.asarray(grid.voxel_size, np.float32), np.asarray(grid.shape, np.int64), OCCUPIED)
    assert (got == OCCUPIED).sum() > 500
    np.testing.assert_array_equal(got, expect.numpy())
