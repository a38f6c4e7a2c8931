"""Ground geometry of a synthetic scene: road centre lines, (s, d) road coordinates, zones, heights, lane paint.

Curves are parametrised by arc length ``s``; the lateral offset ``d`` is positive to the left of the curve's
heading. The ground is classified and raised on a world-aligned raster over the ego corridor.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from .world import (
    HEIGHT,
    KEEP_RADIUS,
    LANES_HALF,
    MAIN_HALF_WIDTH,
    MEDIAN_HALF,
    RASTER_RES,
    SIDE_HALF_WIDTH,
    ZONE_LANES,
    ZONE_MEDIAN,
    ZONE_PARKING,
    ZONE_SIDE_ROAD,
    ZONE_SIDEWALK,
    ZONE_TERRAIN,
    Curve,
    GroundRaster,
)


@dataclass
class GroundLayout:
    """The classified ground raster before instances are assigned: cell (iy, ix) spans x0 + ix res .. +res (see
    :class:`~langocc.pipeline.synth.world.GroundRaster`); ``road`` (ny, nx) 0 main / 1 side road, ``s_main``
    (ny, nx) the cells' arc length along the main road."""

    x0: float
    y0: float
    zone: np.ndarray
    road: np.ndarray
    vertex_height: np.ndarray
    keep: np.ndarray
    s_main: np.ndarray
    paint: np.ndarray


def make_curve(rng, s_lo, s_hi, start_xy, h0, straight=False) -> Curve:
    """A road centre line over arc lengths ``s_lo .. s_hi`` (0.25 m samples) through ``start_xy`` at s = 0: heading
    ``h0`` plus two random sinusoids of the arc length (none when ``straight``)."""
    s = np.arange(s_lo, s_hi + 1e-9, 0.25)
    if straight:
        heading = np.full_like(s, h0)
    else:
        a1, l1, p1 = rng.uniform(0.0, 0.5), rng.uniform(200, 400), rng.uniform(0, 2 * np.pi)
        a2, l2, p2 = rng.uniform(0.0, 0.15), rng.uniform(80, 150), rng.uniform(0, 2 * np.pi)
        heading = h0 + a1 * np.sin(2 * np.pi * s / l1 + p1) + a2 * np.sin(2 * np.pi * s / l2 + p2)
    ds = np.diff(s)
    mid = 0.5 * (heading[1:] + heading[:-1])
    x = np.concatenate([[0.0], np.cumsum(ds * np.cos(mid))])
    y = np.concatenate([[0.0], np.cumsum(ds * np.sin(mid))])
    i0 = int(np.argmin(np.abs(s)))
    xy = np.stack([x - x[i0], y - y[i0]], axis=1) + np.asarray(start_xy)
    return Curve(s=s, xy=xy, heading=heading)


def curve_coords(curve: Curve, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s, d) of world points (N, 2) relative to a curve (nearest dense sample, projected on its tangent)."""
    step = 4  # 1 m between KD samples; projecting on the local tangent keeps d exact to ~ curvature * 0.5^2 / 2
    tree = cKDTree(curve.xy[::step])
    _, k = tree.query(pts, workers=1)
    k = k * step
    rel = pts - curve.xy[k]
    h = curve.heading[k]
    s = curve.s[k] + rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
    d = -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)
    return s, d


def curve_coords_grid(curve: Curve, vx: np.ndarray, vy: np.ndarray, step: int = 4) -> np.ndarray:
    """(s, d) of the grid points (vy x vx, row-major) as ((ny nx), 2): exact on every ``step``-th grid point,
    bilinear in between (s and signed d are smooth near the curve, where the ground classes change)."""
    cx, cy = vx[::step], vy[::step]
    if cx[-1] != vx[-1]:
        cx = np.append(cx, vx[-1])
    if cy[-1] != vy[-1]:
        cy = np.append(cy, vy[-1])
    coarse = np.stack(curve_coords(curve, np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)), 1)
    coarse = coarse.reshape(len(cy), len(cx), 2)
    fx = np.interp(vx, cx, np.arange(len(cx)))
    fy = np.interp(vy, cy, np.arange(len(cy)))
    coords = np.stack(np.meshgrid(fy, fx, indexing="ij"), 0).reshape(2, -1)
    return np.stack([map_coordinates(coarse[:, :, c], coords, order=1) for c in (0, 1)], 1)


KERB_RAMP = 0.5
"""Width (m) of the slope from the road up to a kerb top: wider than the raster cell, so the height field follows
the curved kerb line smoothly instead of in raster steps."""


def ground_height(sd_main: np.ndarray, sd_side: np.ndarray | None, side_range: tuple[float, float] | None,
                  sidewalk: float, medians: list[tuple[float, float]]) -> np.ndarray:
    """Ground height (N,) float32 of points with (s, d) on both roads: 0 on the road, a KERB_RAMP-wide slope up
    to the sidewalk (0.15 m), a slope down to the verge (0.1 m); raised medians (0.15 m) with a 0.3 m slope."""

    def profile(ad: np.ndarray, half_width: float) -> np.ndarray:
        up = HEIGHT["sidewalk"] * np.clip((ad - half_width) / KERB_RAMP, 0.0, 1.0)
        down = (HEIGHT["sidewalk"] - HEIGHT["terrain"]) * np.clip((ad - half_width - sidewalk) / KERB_RAMP, 0.0, 1.0)
        return up - down

    s, ad = sd_main[:, 0], np.abs(sd_main[:, 1])
    h = profile(ad, MAIN_HALF_WIDTH)
    if sd_side is not None:
        inside = (sd_side[:, 0] >= side_range[0] - 0.01) & (sd_side[:, 0] <= side_range[1] + 0.01)
        h = np.minimum(h, profile(np.where(inside, np.abs(sd_side[:, 1]), np.inf), SIDE_HALF_WIDTH))
    for a, b in medians:
        island = HEIGHT["median"] * np.clip((MEDIAN_HALF - ad) / 0.3, 0.0, 1.0)
        h = np.where((s >= a) & (s <= b), np.maximum(h, island), h)
    return h.astype(np.float32)


def classify_ground(sd_main: np.ndarray, sd_side: np.ndarray | None, side_range: tuple[float, float] | None,
                    sidewalk: float, medians: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """(zone uint8, road index uint8: 0 main / 1 side) of ground points given their (s, d) on both roads (N, 2)."""
    s, d = sd_main[:, 0], sd_main[:, 1]
    ad = np.abs(d)
    zone = np.full(len(s), ZONE_TERRAIN, dtype=np.uint8)
    road = np.zeros(len(s), dtype=np.uint8)
    walk = ad <= MAIN_HALF_WIDTH + sidewalk
    zone[walk] = ZONE_SIDEWALK
    on_main = ad <= MAIN_HALF_WIDTH
    junction = np.zeros(len(s), dtype=bool)
    if sd_side is not None:
        s2, d2 = sd_side[:, 0], sd_side[:, 1]
        inside_side = (s2 >= side_range[0] - 0.01) & (s2 <= side_range[1] + 0.01)
        ad2 = np.where(inside_side, np.abs(d2), np.inf)
        walk2 = (ad2 <= SIDE_HALF_WIDTH + sidewalk) & ~walk
        zone[walk2] = ZONE_SIDEWALK
        road[walk2] = 1
        on_side = ad2 <= SIDE_HALF_WIDTH
        zone[on_side & ~on_main] = ZONE_SIDE_ROAD
        road[on_side & ~on_main] = 1
        junction = on_side & on_main
    zone[on_main] = np.where(ad[on_main] <= LANES_HALF, ZONE_LANES, ZONE_PARKING)
    zone[junction] = ZONE_LANES
    for a, b in medians:
        zone[(ad <= MEDIAN_HALF) & (s >= a) & (s <= b)] = ZONE_MEDIAN
    return zone, road


def rect_cells(g: GroundRaster, x, y, yaw, l, w, margin=0.0):
    """Raster cells (iy, ix) whose centres lie in the oriented rectangle (l along yaw, w across) + margin."""
    r = 0.5 * np.hypot(l, w) + margin + g.res
    ix0, ix1 = int((x - r - g.x0) / g.res), int((x + r - g.x0) / g.res) + 1
    iy0, iy1 = int((y - r - g.y0) / g.res), int((y + r - g.y0) / g.res) + 1
    ny, nx = g.zone.shape
    if ix0 < 0 or iy0 < 0 or ix1 > nx or iy1 > ny:
        return None
    iy, ix = np.mgrid[iy0:iy1, ix0:ix1]
    cx, cy = g.x0 + (ix + 0.5) * g.res - x, g.y0 + (iy + 0.5) * g.res - y
    u = cx * np.cos(yaw) + cy * np.sin(yaw)
    v = -cx * np.sin(yaw) + cy * np.cos(yaw)
    inside = (np.abs(u) <= l / 2 + margin) & (np.abs(v) <= w / 2 + margin)
    return iy[inside], ix[inside]


def ground_layout(main: Curve, side: Curve | None, travel: float, sidewalk: float,
                  medians: list[tuple[float, float]]) -> GroundLayout:
    """Zones, road index, corner heights and lane paint of the raster over the ego corridor (the main road from
    s = -5 to ``travel`` + 5 m, plus :data:`KEEP_RADIUS`)."""
    ego_s = np.linspace(-5.0, travel + 5.0, 64)
    ego_xy, _ = main.at(ego_s)
    lo_xy = ego_xy.min(axis=0) - KEEP_RADIUS - 1
    hi_xy = ego_xy.max(axis=0) + KEEP_RADIUS + 1
    nx, ny = (np.ceil((hi_xy - lo_xy) / RASTER_RES)).astype(int)
    x0, y0 = float(lo_xy[0]), float(lo_xy[1])
    gx = x0 + (np.arange(nx) + 0.5) * RASTER_RES
    gy = y0 + (np.arange(ny) + 0.5) * RASTER_RES
    cxy = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    keep = (cKDTree(ego_xy).query(cxy, distance_upper_bound=KEEP_RADIUS, workers=1)[0] < np.inf).reshape(ny, nx)
    vx = x0 + np.arange(nx + 1) * RASTER_RES
    vy = y0 + np.arange(ny + 1) * RASTER_RES

    def corner_mean(a: np.ndarray) -> np.ndarray:  # (ny+1)(nx+1) x 2 vertex values -> (ny nx) x 2 cell centres
        a = a.reshape(ny + 1, nx + 1, 2)
        return (0.25 * (a[:-1, :-1] + a[1:, :-1] + a[:-1, 1:] + a[1:, 1:])).reshape(-1, 2)

    v_main = curve_coords_grid(main, vx, vy)
    v_side = curve_coords_grid(side, vx, vy) if side is not None else None
    side_range = (float(side.s[0]), float(side.s[-1])) if side is not None else None
    sd = corner_mean(v_main)
    zone, road = classify_ground(sd, corner_mean(v_side) if side is not None else None, side_range, sidewalk,
                                 medians)
    zone = zone.reshape(ny, nx)
    vertex_height = ground_height(v_main, v_side, side_range, sidewalk, medians).reshape(ny + 1, nx + 1)
    s_c, d_c = sd[:, 0].reshape(ny, nx), sd[:, 1].reshape(ny, nx)
    in_median = np.zeros_like(keep)
    for a, b in medians:
        in_median |= (s_c >= a - 1) & (s_c <= b + 1)
    dash = ((np.abs(d_c) < 0.13) & (np.mod(s_c, 6.0) < 3.0) & ~in_median) | (np.abs(np.abs(d_c) - LANES_HALF) < 0.13)
    paint = dash & (zone == ZONE_LANES) | (dash & (zone == ZONE_PARKING))
    return GroundLayout(x0, y0, zone, road.reshape(ny, nx), vertex_height, keep, s_c, paint)
