"""One training sample: the keyframe's cameras as model input, plus rays drawn over the temporal window.

A sample for keyframe t0 of a scene holds

* the model input: the 6 camera images of t0 (resized to the model's input size), their intrinsics ``K`` at that
  size and ``T_ego0_cam`` = inv(T_world_ego(t0 LiDAR)) @ T_world_ego(t_cam) @ T_ego_cam;
* ``rays_per_sample`` rays spread at random over every camera of every frame t0-H..t0+H (offsets beyond the
  scene's ends clamped to its first / last keyframe, so the end frames count more than once), each expressed in
  ego(t0) through cam(t) -> ego(t) -> world -> ego(t0) (:func:`langocc.rendering.rays.camera_to_reference`),
  with its teacher target feature.

Two ray sources (``DataConfig.ray_source``):

* ``lidar`` -- the cache's LiDAR-projected pixels (``ray_uv``) with their stored features (``ray_features``), drawn
  uniformly from the union of all rays in the window (what the paper's code does). Each ray also knows its LiDAR
  distance (``ray_distance``, metres along the ray), kept for diagnostics and never read by the loss.

* ``grid`` -- pixel centres drawn uniformly over (frame, camera, pixel) of the camera images, targets bilinearly
  sampled from the stored feature map (``features_at``); no LiDAR needed, ``ray_distance`` is NaN.

With ``carving`` (``loss.lidar_carving_weight`` > 0) a sample also holds ``occupancy_target``: the model grid
labelled free / occupied / unknown by carving along the beams of every LiDAR-projected pixel of the window
(:func:`lidar_carving_target`); no labels, only where the LiDAR returns lie. With ``depth``
(``loss.depth_supervision_weight`` > 0) it holds ``depth_target``: the LiDAR depth bin of every depth-map cell of
the centre keyframe's cameras (:func:`langocc.depth_supervision.depth_bin_targets`, BEVDepth's targets).

The model input itself (:func:`langocc.pipeline.formats.model_input.model_inputs`) is the format evaluation and
queries share.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from langocc.augmentation import augment_inputs, draw_bda, flip_pose, flip_vectors, flip_volume
from langocc.depth_supervision import depth_bin_targets
from langocc.errors import ConfigError, DataError
from langocc.lidar_carving import carve_free_until_occupied, carve_occupancy
from langocc.pipeline.formats.model_input import model_inputs
from langocc.rendering.rays import camera_to_reference, rays_from_pixels

from .stream import SampleKey

RAY_SOURCES = ("lidar", "grid")

_RAY_DTYPES = {"origins": np.float32, "directions": np.float32, "targets": np.float16, "ray_offset": np.int16,
               "ray_distance": np.float32, "ray_slot": np.int16, "ray_cam": np.int16, "ray_index": np.int64}
"""The arrays :func:`draw_rays` returns and their dtypes."""


@dataclass
class TrainSample:
    """Everything one training sample needs, in numpy (converted to torch by :func:`collate`).

    Shapes: N cameras, (H, W) model input size, R rays, L target dim.
    """

    key: SampleKey
    sample_token: str
    images: np.ndarray  # (N, H, W, 3) uint8 RGB at the model input size
    K: np.ndarray  # (N, 3, 3) float32 intrinsics at the model input size
    T_ego0_cam: np.ndarray  # (N, 4, 4) float32 camera -> ego(t0)
    origins: np.ndarray  # (R, 3) float32 ray origins in ego(t0)
    directions: np.ndarray  # (R, 3) float32 unit directions in ego(t0)
    targets: np.ndarray  # (R, L) float16 teacher features
    ray_offset: np.ndarray  # (R,) int16 frame offset in -H..H each ray was drawn from (before clamping)
    ray_distance: np.ndarray  # (R,) float32 LiDAR distance along the ray (NaN for grid rays)
    occupancy_target: Optional[np.ndarray] = None  # (X, Y, Z) int8 -1 unknown / 0 free / 1 occupied (carving)
    depth_target: Optional[np.ndarray] = None  # (N_t, h, w) int16 LiDAR depth bin of the centre's cameras, -1 none
    ida: Optional[np.ndarray] = None  # (N, 3, 3) float32 IDA affine of each camera (K = ida K_cache); None: identity
    bda: Optional[np.ndarray] = None  # (3, 3) float32 BEV flip F (T_ego0_cam = diag(F, 1) T); None: identity

    @property
    def n_rays(self) -> int:
        return int(self.origins.shape[0])


@dataclass
class Batch:
    """A collated batch (torch tensors; B samples of N cameras and R rays each)."""

    images: torch.Tensor  # (B, N, 3, H, W) float32 in [0, 1]
    K: torch.Tensor  # (B, N, 3, 3) float32
    T_ego_cam: torch.Tensor  # (B, N, 4, 4) float32, camera -> ego(t0)
    origins: torch.Tensor  # (B, R, 3)
    directions: torch.Tensor  # (B, R, 3)
    targets: torch.Tensor  # (B, R, L) float32
    sample_tokens: list[str]
    keys: list[SampleKey]
    occupancy_target: Optional[torch.Tensor] = None  # (B, X, Y, Z) int8 carving labels (-1 unknown)
    depth_target: Optional[torch.Tensor] = None  # (B, N_t, h, w) int16 depth bins of the centre's cameras (-1 none)
    ida: Optional[torch.Tensor] = None  # (B, N, 3, 3) IDA affines (None: no augmentation)
    bda: Optional[torch.Tensor] = None  # (B, 3, 3) BEV flips (None: no augmentation)

    def to(self, device: torch.device) -> "Batch":
        move = lambda t: None if t is None else t.to(device, non_blocking=True)  # noqa: E731
        return Batch(move(self.images), move(self.K), move(self.T_ego_cam), move(self.origins),
                     move(self.directions), move(self.targets), self.sample_tokens, self.keys,
                     move(self.occupancy_target), move(self.depth_target), move(self.ida), move(self.bda))

    def augmentation_kwargs(self) -> dict:
        """``ida`` / ``bda`` for :meth:`langocc.model.LangOccNet.forward` (what the camera-aware depth net reads);
        empty for a batch without augmentation."""
        return {} if self.ida is None and self.bda is None else {"ida": self.ida, "bda": self.bda}

    @property
    def n_rays(self) -> int:
        return int(self.origins.shape[0] * self.origins.shape[1])


def _split_counts(total_per_slot: np.ndarray, n_rays: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``n_rays`` flat indices into the concatenation of slots of the given sizes.

    Uniform over all entries without replacement when there are enough, with replacement otherwise.
    """
    total = int(total_per_slot.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    return np.sort(rng.choice(total, size=n_rays, replace=total < n_rays))


def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours (M, 3) in [0, 1] of an (H, W, 3) uint8 image at pixel coordinates uv (M, 2) (pixel centres
    at integers, clamped to the border)."""
    img = np.asarray(image, dtype=np.float32) / 255.0
    H, W = img.shape[:2]
    x = np.clip(uv[:, 0], 0, W - 1)
    y = np.clip(uv[:, 1], 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2 if W > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2 if H > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x1] + (1 - fx) * fy * img[y1, x0]
            + fx * fy * img[y1, x1]).astype(np.float32)


@dataclass(frozen=True)
class CameraLidar:
    """One camera's LiDAR-projected pixels (its ``ray_uv`` rows) as rays in ego(t0): origins (M, 3), unit
    directions (M, 3), the distance (M,) along each ray to its LiDAR return (NaN where the depth is not finite) and
    the returns ``points`` = origins + directions * distance (M, 3)."""

    origins: np.ndarray
    directions: np.ndarray
    distance: np.ndarray
    points: np.ndarray


def window_lidar(frames: Sequence, center) -> list[list[Optional[CameraLidar]]]:
    """Every camera's LiDAR-projected pixels of ``frames`` in ego(``center``), ``[frame][camera]`` (None for a camera
    without LiDAR pixels): ``T_ref_cam = camera_to_reference(center.T_world_ego_lidar, cam.T_world_ego,
    cam.T_ego_cam)``, rays :func:`~langocc.rendering.rays.rays_from_pixels` ``(ray_uv, K, T_ref_cam)`` and
    ``distance = ray_depth * z_to_distance``. A sample's ray draw and its carving labels both read these, so the
    points are brought into ego(t0) once per sample."""
    out = []
    for frame in frames:
        row = []
        for cam in frame.cameras:
            if cam.ray_uv is None or not len(cam.ray_uv):
                row.append(None)
                continue
            T_ref_cam = camera_to_reference(center.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
            o, d, z_to_distance = rays_from_pixels(np.asarray(cam.ray_uv, np.float64), cam.K, T_ref_cam)
            distance = np.asarray(cam.ray_depth, np.float64) * z_to_distance
            row.append(CameraLidar(o, d, distance, o + d * distance[:, None]))
        out.append(row)
    return out


def lidar_rays_kept(lidar: Optional[CameraLidar], keep_inside: Optional[Sequence[float]],
                     max_distance: Optional[float], min_distance: Optional[float] = None,
                     max_inclusive: bool = True) -> np.ndarray:
    """Rows of a camera's ``ray_uv`` (as :class:`CameraLidar`) with a finite LiDAR distance whose return lies
    inside ``keep_inside`` = (x0, y0, z0, x1, y1, z1) in ego(t0) and with ``min_distance <= distance <=
    max_distance`` (``< max_distance`` when not ``max_inclusive``) from the camera (every row when all are None;
    none without LiDAR pixels)."""
    if lidar is None:
        return np.zeros(0, dtype=np.int64)
    n = len(lidar.distance)
    if keep_inside is None and max_distance is None and min_distance is None:
        return np.arange(n)
    keep = np.isfinite(lidar.distance)
    if max_distance is not None:
        keep &= (lidar.distance <= max_distance) if max_inclusive else (lidar.distance < max_distance)
    if min_distance is not None:
        keep &= lidar.distance >= min_distance
    if keep_inside is not None:
        b = np.asarray(keep_inside, dtype=np.float64)
        p = lidar.points
        keep &= np.all((p >= b[:3]) & (p <= b[3:]), axis=1)
    return np.nonzero(keep)[0]


def draw_rays(
    frames: Sequence,
    center,
    horizon: int,
    n_rays: int,
    source: str,
    rng: np.random.Generator,
    target: str = "features",
    keep_inside: Optional[Sequence[float]] = None,
    max_distance: Optional[float] = None,
    lidar: Optional[list] = None,
    min_distance: Optional[float] = None,
    max_inclusive: bool = True,
) -> dict[str, np.ndarray]:
    """Draw ``n_rays`` rays over the temporal window ``frames`` (2H+1 keyframes, clamped), in ego(``center``).

    ``keep_inside`` = (x0, y0, z0, x1, y1, z1), ``min_distance`` / ``max_distance`` (LiDAR rays only): draw only
    among the LiDAR points that lie inside these bounds in ego(``center``) and within that distance range of the
    camera (:func:`lidar_rays_kept`; :func:`ray_limits` gives them from ``data.ray_filter``).

    ``target``: ``features`` (teacher features, L) or ``rgb`` (the pixel's colour in [0, 1], for the RGB-rendering
    geometry baseline). Returns a dict of origins (R, 3), directions (R, 3), targets (R, L or 3), ray_offset (R,),
    ray_distance (R,), and where each ray came from: ray_slot (R,) index into ``frames``, ray_cam (R,), ray_index
    (R,) row of the camera's ``ray_uv`` (-1 for grid rays).
    The reference frame is ego at the centre keyframe's LiDAR time: T_ref_cam = inv(T_world_ego_lidar(t0)) @
    T_world_ego(t_cam) @ T_ego_cam for each camera of each frame. ``lidar``: the window's
    :func:`window_lidar` when the caller has it already (LiDAR rays only; computed here otherwise).
    """
    if source not in RAY_SOURCES:
        raise ValueError(f"ray_source must be one of {RAY_SOURCES}, got {source!r}")
    if target not in ("features", "rgb"):
        raise ValueError(f"target must be features or rgb, got {target!r}")
    if len(frames) != 2 * horizon + 1:
        raise ValueError(f"expected {2 * horizon + 1} frames for horizon {horizon}, got {len(frames)}")
    slots = [(s, c) for s in range(len(frames)) for c in range(len(frames[s].cameras))]
    if source == "lidar":
        lidar = window_lidar(frames, center) if lidar is None else lidar
        kept = [lidar_rays_kept(lidar[s][c], keep_inside, max_distance, min_distance, max_inclusive)
                for s, c in slots]
        sizes = np.array([len(k) for k in kept], dtype=np.int64)
        flat = _split_counts(sizes, n_rays, rng)
        if flat.size == 0:
            raise DataError(f"sample {center.sample_token}: no LiDAR-projected rays in any camera of frames "
                            f"t-{horizon}..t+{horizon}" + (" inside the grid" if keep_inside is not None else "")
                            + ("" if max_distance is None else f" within {max_distance} m")
                            + " (use data.ray_source=grid?)")
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        slot_of = np.searchsorted(starts, flat, side="right") - 1
    else:
        slot_of = np.sort(rng.integers(len(slots), size=n_rays))
    parts = {k: [] for k in _RAY_DTYPES}
    for si in np.unique(slot_of):
        s, c = slots[si]
        cam = frames[s].cameras[c]
        sel = slot_of == si
        if source == "lidar":
            idx = kept[si][flat[sel] - starts[si]]
            uv = np.asarray(cam.ray_uv, dtype=np.float64)[idx]
            cam_lidar = lidar[s][c]
            o, d, distance = cam_lidar.origins[idx], cam_lidar.directions[idx], cam_lidar.distance[idx]
        else:
            h, w = np.asarray(cam.image).shape[:2]
            m = int(sel.sum())
            idx = np.full(m, -1)
            uv = np.stack([rng.integers(w, size=m), rng.integers(h, size=m)], axis=1).astype(np.float64)
            o, d, _ = rays_from_pixels(uv, cam.K, camera_to_reference(center.T_world_ego_lidar, cam.T_world_ego,
                                                                      cam.T_ego_cam))
            distance = np.full(m, np.nan)
        # the cache's ray_features are features_at(ray_uv); sampling only the drawn pixels avoids decoding all M
        targets = sample_image(cam.image, uv) if target == "rgb" else np.asarray(cam.features_at(uv.astype(np.float32)))
        n = len(uv)
        for k, v in (("origins", o), ("directions", d), ("targets", targets), ("ray_offset", np.full(n, s - horizon)),
                     ("ray_distance", distance), ("ray_slot", np.full(n, s)), ("ray_cam", np.full(n, c)),
                     ("ray_index", idx)):
            parts[k].append(v)
    perm = rng.permutation(sum(len(v) for v in parts["origins"]))  # rays of one slot are not contiguous in the batch
    return {k: np.concatenate(v)[perm].astype(_RAY_DTYPES[k]) for k, v in parts.items()}


def lidar_carving_target(frames: Sequence, center, grid, *, step: float, margin: float, carve_rays: int,
                         rng: np.random.Generator, pixel_stride: int = 0, max_range: float = 40.0,
                         lidar: Optional[list] = None) -> np.ndarray:
    """Carving labels (X, Y, Z) int8 of the model grid ``grid`` (a GridConfig) in ego(``center``) from the
    LiDAR-projected pixels of every camera of ``frames``: each pixel's LiDAR point ``T_ref_cam K^-1 [u, v, 1] z`` seen from that camera's centre,
    through :func:`langocc.lidar_carving.carve_occupancy` (every return marks its voxel occupied; ``carve_rays`` of
    them, drawn with ``rng``, carve free space every ``step`` metres up to ``margin`` in front of the return).

    ``pixel_stride`` > 0: then the centre keyframe's cameras look into that volume through every ``pixel_stride``-th
    pixel (:func:`langocc.lidar_carving.carve_free_until_occupied` up to ``max_range``): the air in front of the
    first occupied voxel of each ray is free, which labels the air in front of the sky that no beam crosses.

    ``lidar``: the window's :func:`window_lidar` when the caller has it already (computed here otherwise)."""
    origins, points = [], []
    for row in (window_lidar(frames, center) if lidar is None else lidar):
        for cam_lidar in row:
            if cam_lidar is None:
                continue
            ok = np.isfinite(cam_lidar.distance)
            origins.append(cam_lidar.origins[ok])
            points.append(cam_lidar.points[ok])
    if not points:
        raise DataError(f"sample {center.sample_token}: no LiDAR-projected pixels in frames of its window "
                        f"(loss.lidar_carving_weight needs LiDAR; set it to 0)")
    labels = carve_occupancy(np.concatenate(origins), np.concatenate(points), grid, step=step, margin=margin,
                             carve_rays=carve_rays, rng=rng)
    if pixel_stride > 0:
        for cam in center.cameras:
            h, w = np.asarray(cam.image).shape[:2]
            v, u = np.mgrid[pixel_stride // 2:h:pixel_stride, pixel_stride // 2:w:pixel_stride]
            uv = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
            T_ref_cam = camera_to_reference(center.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
            o, d, _ = rays_from_pixels(uv, cam.K, T_ref_cam)
            carve_free_until_occupied(labels, o, d, grid, step=step, max_range=max_range)
    return labels


def _apply_ida(images: np.ndarray, K: np.ndarray, augment, augment_rng: Optional[np.random.Generator]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The config's IDA (when ``augment.ida``) on the images and K, drawn from ``augment_rng``: images, ``A K`` and
    the affines A (the identity without IDA)."""
    if augment_rng is None:
        raise ValueError("augment needs augment_rng")
    if not augment.ida:
        return images, K, np.broadcast_to(np.eye(3), (len(K), 3, 3))
    return augment_inputs(images, K, augment_rng, resize=augment.ida_resize, rotate_deg=augment.ida_rotate_deg,
                          flip=augment.ida_flip)


def build_sample(
    key: SampleKey,
    frames: Sequence,
    *,
    horizon: int,
    n_rays: int,
    source: str,
    image_size: tuple[int, int],
    rng: np.random.Generator,
    reduce: Optional[Callable[[np.ndarray], np.ndarray]] = None,
    target: str = "features",
    keep_inside: Optional[Sequence[float]] = None,
    max_distance: Optional[float] = None,
    min_distance: Optional[float] = None,
    max_inclusive: bool = True,
    carving: Optional[dict] = None,
    augment=None,
    augment_rng: Optional[np.random.Generator] = None,
    previous: Sequence = (),
    depth: Optional[dict] = None,
) -> TrainSample:
    """A :class:`TrainSample` for the centre keyframe of ``frames`` (a temporal window of length 2H+1).

    ``previous`` keyframes (t-1, t-2, ...; ``data.num_input_frames`` > 1) add their cameras to the model input
    after the centre's (:func:`~langocc.pipeline.formats.model_input.model_inputs`); rays and carving labels stay
    the window's.

    ``reduce`` maps (R, L) teacher features to (R, L') (the reducer, applied on the fly when the cache is full-L);
    ``target="rgb"`` supervises pixel colours instead (RGB-rendering baseline); ``carving`` = the keyword arguments
    of :func:`lidar_carving_target` but ``rng`` adds the sample's ``occupancy_target``; ``depth`` = the keyword
    arguments of :func:`langocc.depth_supervision.depth_bin_targets` but the cameras (:func:`depth_options`) adds
    ``depth_target``: the centre's LiDAR returns in its own cameras, at the input size after IDA.

    ``augment`` (a :class:`langocc.config.AugmentConfig`, drawn from ``augment_rng``, a stream of its own so that the
    rays do not change with it): IDA warps the input images and K; BDA mirrors the camera poses, the
    rays and the carving labels (:mod:`langocc.augmentation`). Ray targets and distances are unchanged.
    """
    center = frames[horizon]
    images, K, T = model_inputs(center, image_size, previous)
    lidar = (window_lidar(frames, center) if source == "lidar" or carving is not None or depth is not None
             else None)  # once per sample
    rays = draw_rays(frames, center, horizon, n_rays, source, rng, target=target, keep_inside=keep_inside,
                     max_distance=max_distance, lidar=lidar, min_distance=min_distance, max_inclusive=max_inclusive)
    targets = rays["targets"]
    if reduce is not None and target == "features":
        targets = np.asarray(reduce(targets.astype(np.float32))).astype(np.float16)
    if not np.isfinite(targets.astype(np.float32)).all():
        raise DataError(f"sample {center.sample_token}: non-finite teacher features in the cache")
    occupancy = None if carving is None else lidar_carving_target(frames, center, rng=rng, lidar=lidar, **carving)
    T_before_bda = T
    origins, directions = rays["origins"], rays["directions"]
    n_now = len(center.cameras)
    ida = bda = None
    if augment is not None and augment.enabled:
        # the centre's cameras and the BDA draw first, so they do not depend on F; the previous keyframes' cameras
        # after them
        n = n_now
        now_images, now_K, ida = _apply_ida(images[:n], K[:n], augment, augment_rng)
        flip = draw_bda(augment_rng, augment.bda_flip)
        if len(images) > n:
            prev_images, prev_K, prev_ida = _apply_ida(images[n:], K[n:], augment, augment_rng)
            now_images, now_K = np.concatenate([now_images, prev_images]), np.concatenate([now_K, prev_K])
            ida = np.concatenate([ida, prev_ida])
        images, K = now_images, now_K
        ida, bda = ida.astype(np.float32), flip.matrix.astype(np.float32)
        if not flip.identity:
            T, origins, directions = flip_pose(T, flip), flip_vectors(origins, flip), flip_vectors(directions, flip)
            occupancy = None if occupancy is None else flip_volume(occupancy, flip)
    depth_target = None
    if depth is not None:  # camera coordinates are the same with or without BDA: project before it
        returns = [np.zeros((0, 3)) if c is None else c.points[np.isfinite(c.distance)] for c in lidar[horizon]]
        depth_target = depth_bin_targets(returns, K[:n_now], T_before_bda[:n_now], image_size, **depth)
    return TrainSample(key=key, sample_token=center.sample_token, images=images, K=K, T_ego0_cam=T,
                       origins=origins, directions=directions, targets=targets,
                       ray_offset=rays["ray_offset"], ray_distance=rays["ray_distance"], occupancy_target=occupancy,
                       depth_target=depth_target, ida=ida, bda=bda)


RAY_FILTERS = ("grid", "range", "none")


def ray_limits(cfg) -> dict:
    """The ray filter keyword arguments of :func:`draw_rays` from ``data.ray_filter``: ``grid`` = returns inside
    the grid bounds and at most ``render.far`` from the camera; ``range`` (the authors') = ``render.near <=
    distance < render.far``; ``none`` = no limits."""
    mode = cfg.data.ray_filter
    if mode not in RAY_FILTERS:
        raise ConfigError(f"data.ray_filter must be one of {', '.join(RAY_FILTERS)}, got {mode!r}")
    if mode == "none":
        return {"keep_inside": None, "max_distance": None}
    if mode == "range":
        return {"keep_inside": None, "min_distance": float(cfg.render.near), "max_distance": float(cfg.render.far),
                "max_inclusive": False}
    return {"keep_inside": tuple(cfg.grid.bounds), "max_distance": float(cfg.render.far)}


def carving_options(cfg) -> dict:
    """The keyword arguments of :func:`lidar_carving_target` but ``rng`` from an experiment config: the model grid,
    step and margin of one voxel (the smallest side), ``loss.carving_rays`` beams, ``loss.carving_pixel_stride``,
    and camera rays up to the farthest grid corner seen from the centre plus 5 m."""
    g = cfg.grid
    return {"grid": g, "step": min(g.voxel_size), "margin": min(g.voxel_size), "carve_rays": cfg.loss.carving_rays,
            "pixel_stride": cfg.loss.carving_pixel_stride,
            "max_range": 0.5 * float(np.linalg.norm(np.subtract(g.bounds[3:], g.bounds[:3]))) + 5.0}


def depth_options(cfg) -> dict:
    """The keyword arguments of :func:`langocc.depth_supervision.depth_bin_targets` but the cameras and the image
    size from an experiment config: the depth map of ``model.feature_stride`` (``ceil(H / s) x ceil(W / s)``, the
    backbone's padded size) and ``model.depth_bins``."""
    (H, W), s = cfg.model.image_size, int(cfg.model.feature_stride)
    return {"feat_hw": (-(-int(H) // s), -(-int(W) // s)), "depth_bins": tuple(cfg.model.depth_bins)}


def collate(samples: Sequence[TrainSample]) -> Batch:
    """Stack samples into a :class:`Batch` (images to float [0, 1] channels-first)."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    images = torch.from_numpy(np.stack([s.images for s in samples])).permute(0, 1, 4, 2, 3).float().div_(255.0)
    stack = lambda name, dtype=torch.float32: torch.from_numpy(  # noqa: E731
        np.stack([getattr(s, name) for s in samples])).to(dtype)
    eye = lambda lead: np.broadcast_to(np.eye(3, dtype=np.float32), lead + (3, 3))  # noqa: E731
    ida = bda = None
    if any(s.ida is not None or s.bda is not None for s in samples):  # samples without a draw: the identity
        ida = torch.from_numpy(np.stack([eye(s.K.shape[:1]) if s.ida is None else s.ida for s in samples]))
        bda = torch.from_numpy(np.stack([eye(()) if s.bda is None else s.bda for s in samples]))
    return Batch(images=images.contiguous(), K=stack("K"), T_ego_cam=stack("T_ego0_cam"), origins=stack("origins"),
                 directions=stack("directions"), targets=stack("targets"),
                 sample_tokens=[s.sample_token for s in samples], keys=[s.key for s in samples],
                 occupancy_target=None if samples[0].occupancy_target is None else stack("occupancy_target", torch.int8),
                 depth_target=None if samples[0].depth_target is None else stack("depth_target", torch.int16),
                 ida=ida, bda=bda)
