"""Space carving of the model grid from LiDAR returns (langocc.lidar_carving) and its loss."""
import numpy as np
import pytest
import torch

from langocc.config import GridConfig
from langocc.lidar_carving import FREE, OCCUPIED, UNKNOWN, carve_free_until_occupied, carve_occupancy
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
