"""Occ3D mask and voxel functions on hand-built cases."""
from __future__ import annotations

import numpy as np
import pytest

from langocc.pipeline.synth import occ3d_labels as occ
from langocc.pipeline.synth.lidar import ELEVATIONS_DEG, N_AZIMUTH, N_BEAMS

# camera at the ego origin looking along ego +x (OpenCV: x right = -y_ego, y down = -z_ego, z forward = +x_ego)
T_EGO_CAM = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
K = np.array([[50.0, 0, 49.5], [0, 50.0, 29.5], [0, 0, 1]])


def test_voxel_centres_convention():
    c = occ.voxel_centres()
    assert c.shape == (200, 200, 16, 3)
    np.testing.assert_allclose(c[0, 0, 0], [-39.8, -39.8, -0.8])
    np.testing.assert_allclose(c[199, 199, 15], [39.8, 39.8, 5.2])


def test_camera_mask_wall_case():
    """A wall 10 m ahead fills the image: points before it and on it are observed, behind it not, outside the
    field of view not, behind the camera not; a sky image observes the whole ray."""
    D = np.full((60, 100), 10.0, np.float32)
    pts = np.array([[5.0, 0, 0], [10.0, 0, 0], [10.3, 0, 0], [11.0, 0, 0], [5.0, 30.0, 0], [-5.0, 0, 0]])
    seen = occ.camera_visibility_mask(pts, [T_EGO_CAM], [K], [D], half_size=0.0)
    assert seen.tolist() == [True, True, True, False, False, False]
    sky = occ.camera_visibility_mask(pts, [T_EGO_CAM], [K], [np.full((60, 100), np.inf, np.float32)])
    assert sky.tolist() == [True, True, True, True, False, False]


def test_camera_mask_footprint_window():
    """A near voxel whose centre pixel is blocked by a one-pixel pole is still seen through its footprint."""
    D = np.full((60, 100), 30.0, np.float32)
    D[:, 50] = 2.0  # thin pole through the image centre column
    p = np.array([[10.0, -0.01, 0.0]])  # projects onto column 50 (u = 49.5 + 50 * 0.001)
    assert not occ.camera_visibility_mask(p, [T_EGO_CAM], [K], [D], half_size=0.0)[0]
    assert occ.camera_visibility_mask(p, [T_EGO_CAM], [K], [D], half_size=0.2)[0]


def test_camera_mask_any_camera():
    D_block = np.full((60, 100), 1.0, np.float32)
    D_open = np.full((60, 100), 50.0, np.float32)
    p = np.array([[8.0, 0.0, 0.0]])
    assert not occ.camera_visibility_mask(p, [T_EGO_CAM], [K], [D_block])[0]
    assert occ.camera_visibility_mask(p, [T_EGO_CAM, T_EGO_CAM], [K, K], [D_block, D_open])[0]


def test_lidar_mask_cases():
    """Range image with every beam returning at 20 m: points on the beams before 20 m are observed, points
    beyond not, points between beams (far away) not, points above the top beam not, no-return beams observe nothing."""
    T = np.eye(4)
    R = np.full((N_BEAMS, N_AZIMUTH), 20.0, np.float32)
    el = np.radians(ELEVATIONS_DEG)

    def on_beam(b, r, az=0.0):
        return [r * np.cos(el[b]) * np.cos(az), r * np.cos(el[b]) * np.sin(az), r * np.sin(el[b])]

    half = np.radians(ELEVATIONS_DEG[0] - ELEVATIONS_DEG[1]) / 2

    def between(r):  # half-way between beams 3 and 4
        return [r * np.cos(el[3] - half), 0.0, r * np.sin(el[3] - half)]

    pts = np.array([on_beam(5, 10.0), on_beam(5, 20.2), on_beam(5, 25.0), between(10.0), [5.0, 0, 3.0],
                    on_beam(10, 10.0, az=2.0)])
    seen = occ.lidar_visibility_mask(pts, T, R)
    assert seen.tolist() == [True, True, False, True, False, True]
    # far away a voxel fits between two beams: not observed
    assert not occ.lidar_visibility_mask(np.array([between(45.0)]), T, np.full_like(R, 70.0))[0]
    R[10, :] = np.inf
    assert not occ.lidar_visibility_mask(pts[-1:], T, R)[0]


@pytest.mark.parametrize("kind,inside,outside", [
    ("box", [0.9, 0.4, 0.2], [1.2, 0.0, 0.0]),
    ("cylinder", [0.3, 0.3, 0.9], [0.5, 0.5, 0.0]),
    ("cone", [0.0, 0.0, 0.9], [0.45, 0.0, 0.5]),
    ("ellipsoid", [0.9, 0.0, 0.0], [0.8, 0.4, 0.0]),
])
def test_part_distance(kind, inside, outside):
    size = np.array([2.0, 1.0, 2.0]) if kind == "box" else np.array([1.0, 1.0, 2.0]) if kind != "ellipsoid" \
        else np.array([2.0, 1.0, 1.0])
    d = occ.part_distance(kind, np.array([inside, outside]), size)
    assert d[0] <= 0 < d[1]


def test_voxelize_box_on_flat_ground():
    """A world with only flat road and one 2 m box: one ground voxel per column, the box fills its voxels."""
    from langocc.pipeline.synth import objects as obj
    from langocc.pipeline.synth.world import GroundRaster, Trajectory, World, WorldInstance, ZONE_LANES

    n = 400
    g = GroundRaster(-50.0, -50.0, 0.25, np.full((n, n), ZONE_LANES, np.uint8), np.ones((n, n), np.int32),
                     np.zeros((n, n), bool), np.zeros((n + 1, n + 1), np.float32), np.ones((n, n), bool))
    mats = obj.MaterialTable()
    box = obj.ObjectModel([obj.Part("box", np.array([2.0, 2.0, 2.0]), np.eye(4),
                                    mats.add((1, 1, 1), 0, 0.5))], (2.0, 2.0, 2.0))
    box.parts[0].T_obj_part[2, 3] = 1.0
    road = WorldInstance(1, "road", "road", 24)
    car = WorldInstance(2, "car", "a box", 17, model=box, trajectory=Trajectory(10.0, 0.0, 0.0))
    world = World(0, None, None, None, g, [road, car], mats, {}, 0, np.array([0, 0, 1.0]), 1.0)
    sem, inst = occ.voxelize(world, np.eye(4), 0.0, 0)
    assert (sem[:, :, 2][np.abs(occ.voxel_centres()[:, :, 2, 0] - 10) > 2] == 11).all()
    assert (sem[:, :, :2] == 17).all() and (sem[:, :, 8:] == 17).all()
    # box spans x 9..11, y -1..1, z 0..2 -> voxels whose centre is within 0.2 m: x, y in [-1.2, 1.2] around the
    # box centre, z centres 0.0 .. 2.0 (k = 2..7; k = 2 is the ground voxel the box base touches)
    i = np.nonzero((np.abs(occ.voxel_centres()[:, 0, 0, 0] - 10) <= 1.2))[0]
    j = np.nonzero((np.abs(occ.voxel_centres()[0, :, 0, 1]) <= 1.2))[0]
    ks = [2, 3, 4, 5, 6, 7]
    assert (sem[np.ix_(i, j, ks)] == 4).all() and (inst[np.ix_(i, j, ks)] == 2).all()
    assert (sem == 4).sum() == len(i) * len(j) * len(ks)


def test_camera_candidates_change_nothing():
    """Restricting each camera to its candidate voxels (nominal pose + margin) gives the same mask for a camera
    that moved 0.45 m and turned 1 deg, as between a camera's and the LiDAR's timestamps."""
    from langocc.geometry import make_transform
    from langocc.pipeline.synth.constants import nuscenes_calibration

    rng = np.random.default_rng(0)
    pts = occ.voxel_centres().reshape(-1, 3)[::7]
    c = nuscenes_calibration()
    Ts, Ks, Ds, cands = [], [], [], []
    for ch in ("CAM_FRONT", "CAM_BACK", "CAM_FRONT_LEFT"):
        T_nominal = make_transform(c[ch]["translation"], c[ch]["rotation"])
        K = np.array([[c[ch]["fx"] / 4, 0, c[ch]["cx"] / 4], [0, c[ch]["fx"] / 4, c[ch]["cy"] / 4], [0, 0, 1]])
        yaw = np.radians(1.0)
        moved = np.array([[np.cos(yaw), -np.sin(yaw), 0, -0.45], [np.sin(yaw), np.cos(yaw), 0, 0.05],
                          [0, 0, 1, 0], [0, 0, 0, 1]]) @ T_nominal
        Ts.append(moved)
        Ks.append(K)
        Ds.append(rng.uniform(2, 60, (225, 400)).astype(np.float32))
        cands.append(occ.camera_candidates(pts, T_nominal, K, 400, 225))
    full = occ.camera_visibility_mask(pts, Ts, Ks, Ds)
    fast = occ.camera_visibility_mask(pts, Ts, Ks, Ds, candidates=cands)
    assert full.sum() > 1000
    np.testing.assert_array_equal(full, fast)
    assert sum(len(x) for x in cands) < 0.6 * 3 * len(pts)
