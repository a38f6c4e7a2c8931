"""The geometric-IoU bookkeeping of the geometry check (hand-made volumes)."""
import numpy as np

from langocc.pipeline.train.geometry import GeometryReport, IoUCounts, occ3d_voxel_centres


def test_voxel_centres_follow_the_occ3d_convention():
    c = occ3d_voxel_centres()
    assert c.shape == (200 * 200 * 16, 3)
    np.testing.assert_allclose(c[0], [-39.8, -39.8, -0.8], atol=1e-5)
    np.testing.assert_allclose(c[-1], [39.8, 39.8, 5.2], atol=1e-5)
    np.testing.assert_allclose(c[1], [-39.8, -39.8, -0.4], atol=1e-5)  # z fastest: [x, y, z] C order


def test_iou_counts_sum_over_keyframes_before_dividing():
    c = IoUCounts()
    c.add(np.array([1, 1, 0, 0], bool), np.array([1, 0, 1, 0], bool))  # tp 1, fp 1, fn 1
    c.add(np.array([1, 1], bool), np.array([1, 1], bool))  # tp 2
    assert (c.tp, c.fp, c.fn) == (3, 1, 1)
    assert c.iou == 3 / 5
    assert np.isnan(IoUCounts().iou)


def test_report_picks_best_tau_and_best_baseline():
    r = GeometryReport("val", 2, [0.1, 0.5], [0.4, 0.6], 0.5, 0.6,
                       {"all_occupied": {"iou": 0.05}, "height": {"iou": 0.5, "max_z_index": 2}})
    assert r.best_model == (0.5, 0.6)
    assert r.best_baseline == ("height", 0.5)
    d = r.to_dict()
    assert d["best_baseline"] == "height" and d["sweep"] == {0.1: 0.4, 0.5: 0.6}


def test_depth_errors_on_hand_made_rays():
    from langocc.pipeline.train.geometry import depth_errors

    lidar = np.array([10.0, 10.0, 20.0, 5.0])
    opacity = np.array([1.0, 0.5, 1.0, 0.0])  # the last ray never stops: counted as wrong
    expected = np.array([10.0, 0.5 * 12.0, 30.0, 0.0])  # terminations 10 (exact), 12 (+20 %), 30 (+50 %)
    d = depth_errors(expected, opacity, lidar)
    assert d["n_rays"] == 4
    assert np.isclose(d["delta_1.25"], 2 / 4)
    assert np.isclose(d["abs_rel_median"], (0.2 + 0.5) / 2)
    assert np.isclose(d["opacity_mean"], 0.625)
