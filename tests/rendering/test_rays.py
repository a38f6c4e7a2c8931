"""Ray geometry: rays cast at LiDAR-projected pixels with the LiDAR depth land on the LiDAR point, for the
current frame and through cam(t) -> ego(t) -> world -> ego(t0) for an adjacent frame."""
import numpy as np
import pytest
import torch

from langocc.config import GridConfig
from langocc.geometry import invert_transform, make_transform, project_points, transform_points
from langocc.rendering import camera_to_reference, rays_from_cameras, rays_from_pixels, render_rays

K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])  # nuScenes CAM_FRONT-like
W, H = 1600, 900
T_EGO_CAM = make_transform([1.70, 0.02, 1.51], [0.4998, -0.5030, 0.4998, -0.4974])  # cam z -> ego x
T_EGO_LIDAR = make_transform([0.94, 0.0, 1.84], [0.7071, 0.0, 0.0, -0.7071])


def _poses():
    T_world_ego0 = make_transform([600.0, 1600.0, 0.0], [np.cos(0.3), 0.0, 0.0, np.sin(0.3)])
    # the adjacent keyframe: 4.3 m further on, turned by 6 degrees, slight pitch
    T_world_ego1 = T_world_ego0 @ make_transform([4.3, 0.4, 0.05], [np.cos(0.05), 0.01, 0.0, np.sin(0.05)])
    return T_world_ego0, T_world_ego1


def _lidar_points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    # points ahead of the vehicle in the lidar frame (lidar x = ego -y after the 90 deg yaw)
    ego = np.stack([rng.uniform(5, 40, n), rng.uniform(-15, 15, n), rng.uniform(-1.5, 3, n)], 1)
    return transform_points(invert_transform(T_EGO_LIDAR), ego)


def _project(points_world, T_world_ego_cam):
    T_cam_world = invert_transform(T_world_ego_cam @ T_EGO_CAM)
    uv, z = project_points(K, transform_points(T_cam_world, points_world))
    keep = (z > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return uv[keep], z[keep], keep


@pytest.mark.parametrize("frame", ["current", "adjacent"])
def test_lidar_rays_land_on_the_lidar_point(frame):
    T_world_ego0, T_world_ego1 = _poses()
    T_world_ego_cam = T_world_ego0 if frame == "current" else T_world_ego1
    pts_world = transform_points(T_world_ego0 @ T_EGO_LIDAR, _lidar_points())
    uv, z, keep = _project(pts_world, T_world_ego_cam)
    assert len(uv) > 100
    T_ref_cam = camera_to_reference(T_world_ego0, T_world_ego_cam, T_EGO_CAM)
    origins, dirs, z_to_dist = rays_from_pixels(uv, K, T_ref_cam)
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    landed = origins + dirs * (z * z_to_dist)[:, None]
    expected = transform_points(invert_transform(T_world_ego0), pts_world[keep])  # the point in ego(t0)
    assert np.abs(landed - expected).max() < 1e-6
    # torch path, float32 inputs, agrees
    o_t, d_t, s_t = rays_from_pixels(torch.tensor(uv, dtype=torch.float32), K, T_ref_cam)
    landed_t = o_t + d_t * (torch.tensor(z, dtype=torch.float32) * s_t)[:, None]
    assert o_t.dtype == torch.float32
    assert np.abs(landed_t.numpy() - expected).max() < 1e-3


def test_adjacent_frame_without_the_ego_motion_would_miss():
    """Guard against a chain that forgets ego(t) -> world -> ego(t0): the error is the ego motion."""
    T_world_ego0, T_world_ego1 = _poses()
    pts_world = transform_points(T_world_ego0 @ T_EGO_LIDAR, _lidar_points())
    uv, z, keep = _project(pts_world, T_world_ego1)
    o, d, s = rays_from_pixels(uv, K, T_EGO_CAM)  # wrong: treats ego(t) as ego(t0)
    expected = transform_points(invert_transform(T_world_ego0), pts_world[keep])
    assert np.abs(o + d * (z * s)[:, None] - expected).max() > 1.0


def test_batched_rays_match_per_camera_rays():
    T_world_ego0, T_world_ego1 = _poses()
    T_refs = np.stack([camera_to_reference(T_world_ego0, T, T_EGO_CAM) for T in (T_world_ego0, T_world_ego1)])
    Ks = np.stack([K, K * np.array([[0.5], [0.5], [1.0]])])
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 800, (50, 2))
    cam = rng.integers(0, 2, 50)
    o, d, s = rays_from_cameras(uv, cam, Ks, T_refs)
    for n in (0, 1):
        o_n, d_n, s_n = rays_from_pixels(uv[cam == n], Ks[n], T_refs[n])
        assert np.allclose(o[cam == n], o_n) and np.allclose(d[cam == n], d_n) and np.allclose(s[cam == n], s_n)
    o_t, _, _ = rays_from_cameras(torch.tensor(uv, dtype=torch.float32), torch.tensor(cam), Ks, T_refs)
    assert isinstance(o_t, torch.Tensor) and np.allclose(o_t.numpy(), o, atol=1e-4)


def test_principal_point_ray_is_the_optical_axis():
    o, d, s = rays_from_pixels(np.array([[K[0, 2], K[1, 2]]]), K, T_EGO_CAM)
    assert np.allclose(d[0], T_EGO_CAM[:3, 2]) and np.allclose(o[0], T_EGO_CAM[:3, 3]) and s[0] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        rays_from_pixels(np.zeros((3, 3)), K, T_EGO_CAM)


def test_rendered_depth_of_lidar_rays_hits_a_surface_at_the_lidar_distance():
    """End to end: a thin opaque wall at x = 20 m in ego(t0), rays from the adjacent frame's camera."""
    grid = GridConfig(bounds=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), shape=(400, 400, 32))  # 0.2 m voxels
    T_world_ego0, T_world_ego1 = _poses()
    ys, zs = np.meshgrid(np.linspace(-8, 8, 9), np.linspace(0.0, 3.0, 4))
    wall_ego0 = np.stack([np.full(ys.size, 20.0), ys.ravel(), zs.ravel()], 1)
    pts_world = transform_points(T_world_ego0, wall_ego0)
    uv, z, keep = _project(pts_world, T_world_ego1)
    T_ref_cam = camera_to_reference(T_world_ego0, T_world_ego1, T_EGO_CAM)
    o, d, s = rays_from_pixels(uv, K, T_ref_cam)
    density = torch.zeros(grid.shape)
    density[300:] = 1.0  # everything beyond x = 20 m is solid
    feats = torch.zeros((1,) + grid.shape)
    res = render_rays(density, feats, torch.tensor(o, dtype=torch.float32), torch.tensor(d, dtype=torch.float32),
                      grid, near=0.05, far=40.0, n_samples=800, density_scale=500.0)
    dist = torch.tensor(z * s, dtype=torch.float32)
    assert torch.all(res.opacity > 0.999)
    # the interpolation ramp starts half a voxel (0.1 m along x) before the wall
    assert torch.all((res.depth - dist).abs() < 0.25), (res.depth - dist).abs().max()
