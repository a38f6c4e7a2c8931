"""Geometry of the tiny world read back through its tables: LiDAR points lie on the surfaces they claim, and the
instance images agree with LiDAR points and GT voxels projected through the calibration and ego poses."""
from __future__ import annotations

import numpy as np

from langocc.geometry import transform_points
from langocc.pipeline.synth import occ3d_labels as occ
from langocc.pipeline.synth.checks import instance_agreement
from langocc.pipeline.synth.layout import build_world
from fixtures.world import TINY_WORLD

def _keyframes(tw):
    for scene in tw.t["scene"]:
        tok = scene["first_sample_token"]
        start = tw.by_token["sample"][tok]["timestamp"]
        while tok:
            yield scene, tok, start
            tok = tw.by_token["sample"][tok]["next"]


def test_lidar_points_lie_on_the_surfaces(tiny_world):
    """World points (pcd -> calibrated_sensor -> ego_pose) are on their object's primitive surface / on the
    ground height field; checks every point of every keyframe."""
    worlds = {}
    n_checked = 0
    for scene, tok, start in _keyframes(tiny_world):
        i = int(scene["name"].split("-")[1]) - 1
        world = worlds.setdefault(i, build_world(TINY_WORLD["seed"], i, TINY_WORLD["frames"]))
        sd = tiny_world.sample_data(tok)["LIDAR_TOP"]
        t = (sd["timestamp"] - start) / 1e6
        pts, inst, _ = tiny_world.lidar(sd)
        pw = transform_points(tiny_world.T_world_lidar(sd), pts[:, :3].astype(np.float64))
        local = inst.astype(int) - i * 500
        by_id = {w.local_id: w for w in world.instances}
        g = world.ground
        ground = np.array([by_id[lid].model is None for lid in local])
        iy, ix, inside = g.cell_index(pw[ground, :2])
        assert inside.all()
        vh = g.vertex_height
        flat = (vh[iy, ix] == vh[iy + 1, ix + 1]) & (vh[iy, ix] == vh[iy, ix + 1]) & (vh[iy, ix] == vh[iy + 1, ix])
        err = np.abs(pw[ground, 2] - g.cell_height(iy, ix))
        assert err[flat].max() < 0.01 and err[~flat].max() < 0.16
        assert (g.instance[iy, ix] == local[ground]).mean() > 0.99
        for lid in np.unique(local[~ground]):
            obj = by_id[lid]
            sel = np.nonzero(local == lid)[0]
            T_world_obj = obj.T_world_obj(t)
            best = np.full(len(sel), np.inf)
            for part in obj.model.parts:
                T = T_world_obj @ part.T_obj_part
                p_local = (pw[sel] - T[:3, 3]) @ T[:3, :3]
                d = np.abs(occ.part_distance(part.kind, p_local, part.size))
                if part.kind != "box":
                    d = d / max(1.0, part.size.max())  # polygonal meshes of round parts deviate a few %
                best = np.minimum(best, d)
            assert np.quantile(best, 0.99) < 0.03, (obj.kind, np.quantile(best, 0.99))
        n_checked += len(pts)
    assert n_checked > 100_000


def test_instance_images_agree_with_geometry(tiny_world):
    agree = instance_agreement(tiny_world.root)
    print(agree)
    assert agree["n_point_projections"] > 50_000 and agree["n_voxel_projections"] > 50_000
    assert agree["lidar_points"] > 0.9
    assert agree["gt_voxels"] > 0.75
