"""Camera rays in the reference frame ego(t0).

A ray through pixel (u, v) of a camera (OpenCV pinhole, pixel centres at integer coordinates) starts at the
camera centre and has the unit direction

    d_cam = K^-1 [u, v, 1]^T,   direction_ref = R_ref_cam d_cam / |d_cam|,   origin_ref = t_ref_cam.

Since d_cam has z = 1, a point at camera z-depth ``z`` lies at ray distance ``t = z |d_cam|``; that factor is
returned as ``z_to_distance`` so the trainer can turn LiDAR z-depths into distances along the ray.

The camera of a frame at time t maps into the keyframe's reference frame through the chain
``cam(t) -> ego(t) -> world -> ego(t0)`` (:func:`camera_to_reference`).

Both numpy arrays and torch tensors are accepted; the output type (and torch dtype/device) follows ``uv``.
"""
from __future__ import annotations

from typing import Union

import numpy as np
import torch

from langocc.geometry import invert_transform

ArrayLike = Union[np.ndarray, torch.Tensor]

__all__ = ["rays_from_pixels", "camera_to_reference", "rays_from_cameras"]


def camera_to_reference(T_world_ego_ref: np.ndarray, T_world_ego_cam: np.ndarray, T_ego_cam: np.ndarray) -> np.ndarray:
    """T_ref_cam = inv(T_world_ego(t0)) @ T_world_ego(t_cam) @ T_ego_cam (all 4x4 float64).

    ``T_world_ego_ref`` is the ego pose at the keyframe's LiDAR timestamp (the reference frame ego(t0)),
    ``T_world_ego_cam`` the ego pose at the camera's own timestamp (of the same or an adjacent keyframe).
    """
    return invert_transform(T_world_ego_ref) @ np.asarray(T_world_ego_cam, dtype=np.float64) @ np.asarray(
        T_ego_cam, dtype=np.float64
    )


def rays_from_pixels(uv: ArrayLike, K: ArrayLike, T_ref_cam: ArrayLike):
    """Rays through pixels, expressed in the reference frame.

    Args:
        uv: (M, 2) pixel coordinates (u right, v down; pixel centres at integers).
        K: (3, 3) intrinsics at the resolution ``uv`` refers to.
        T_ref_cam: (4, 4) camera -> reference frame (``p_ref = T_ref_cam @ p_cam``).

    Returns:
        origins (M, 3), directions (M, 3) unit, z_to_distance (M,) with ``distance = z_depth * z_to_distance``.

    Example:
        >>> K = np.array([[100., 0, 50], [0, 100., 40], [0, 0, 1]])
        >>> o, d, s = rays_from_pixels(np.array([[50., 40.]]), K, np.eye(4))
        >>> d.round(3).tolist(), s.tolist()
        ([[0.0, 0.0, 1.0]], [1.0])
    """
    if isinstance(uv, torch.Tensor):
        dtype, device = (uv.dtype if uv.is_floating_point() else torch.float32), uv.device
        uv_t = uv.to(dtype)
        K_t = torch.as_tensor(K, dtype=torch.float64, device=device)
        T_t = torch.as_tensor(T_ref_cam, dtype=torch.float64, device=device)
        if uv_t.ndim != 2 or uv_t.shape[1] != 2:
            raise ValueError(f"uv must be (M, 2), got {tuple(uv_t.shape)}")
        if K_t.shape != (3, 3) or T_t.shape != (4, 4):
            raise ValueError(f"K must be (3, 3) and T_ref_cam (4, 4), got {tuple(K_t.shape)}, {tuple(T_t.shape)}")
        pix = torch.cat([uv_t.to(torch.float64), torch.ones_like(uv_t[:, :1], dtype=torch.float64)], dim=1)
        d_cam = pix @ torch.linalg.inv(K_t).T  # (M, 3), z = 1
        norm = d_cam.norm(dim=1)
        directions = (d_cam @ T_t[:3, :3].T) / norm[:, None]
        origins = T_t[:3, 3].expand_as(directions)
        return origins.to(dtype).contiguous(), directions.to(dtype), norm.to(dtype)

    uv_n = np.asarray(uv, dtype=np.float64)
    K_n = np.asarray(K, dtype=np.float64)
    T_n = np.asarray(T_ref_cam, dtype=np.float64)
    if uv_n.ndim != 2 or uv_n.shape[1] != 2:
        raise ValueError(f"uv must be (M, 2), got {uv_n.shape}")
    if K_n.shape != (3, 3) or T_n.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_ref_cam (4, 4), got {K_n.shape}, {T_n.shape}")
    pix = np.concatenate([uv_n, np.ones((uv_n.shape[0], 1))], axis=1)
    d_cam = pix @ np.linalg.inv(K_n).T
    norm = np.linalg.norm(d_cam, axis=1)
    directions = (d_cam @ T_n[:3, :3].T) / norm[:, None]
    origins = np.broadcast_to(T_n[:3, 3], directions.shape).copy()
    return origins, directions, norm


def rays_from_cameras(uv: ArrayLike, cam_index: ArrayLike, K: ArrayLike, T_ref_cam: ArrayLike):
    """Batched :func:`rays_from_pixels` over cameras: ``uv`` (M, 2), ``cam_index`` (M,) into ``K`` (N, 3, 3)
    and ``T_ref_cam`` (N, 4, 4). Returns origins (M, 3), directions (M, 3) unit, z_to_distance (M,), in the
    type of ``uv`` (numpy in -> numpy out)."""
    is_torch = isinstance(uv, torch.Tensor)
    uv_n = uv.detach().cpu().numpy() if is_torch else np.asarray(uv)
    idx = cam_index.detach().cpu().numpy() if isinstance(cam_index, torch.Tensor) else np.asarray(cam_index)
    K_n = K.detach().cpu().numpy() if isinstance(K, torch.Tensor) else np.asarray(K)
    T_n = T_ref_cam.detach().cpu().numpy() if isinstance(T_ref_cam, torch.Tensor) else np.asarray(T_ref_cam)
    M = uv_n.shape[0]
    origins, directions, scale = np.zeros((M, 3)), np.zeros((M, 3)), np.zeros(M)
    for n in np.unique(idx):  # loop over cameras (<= a few dozen), not points
        sel = idx == n
        o, d, s = rays_from_pixels(uv_n[sel], K_n[n], T_n[n])
        origins[sel], directions[sel], scale[sel] = o, d, s
    if is_torch:
        dtype = uv.dtype if uv.is_floating_point() else torch.float32
        conv = lambda a: torch.as_tensor(a, dtype=dtype, device=uv.device)  # noqa: E731
        return conv(origins), conv(directions), conv(scale)
    return origins, directions, scale
