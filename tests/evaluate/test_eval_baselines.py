"""The trivial baselines (ground height, teacher on LiDAR voxels, chance), the bootstrap intervals and the recorded
modalities."""
import numpy as np
import pytest

from langocc.config import GridConfig
from langocc.metrics import FREE_CLASS, intervals
from langocc.metrics.occupancy import confusion_matrix, geometric_iou
from langocc.metrics.retrieval import query_ap
from langocc.pipeline.eval_baselines import GROUND_CLASS, chance_ap, ground_height_prediction, teacher_lidar_occupancy
from langocc.pipeline.evaluate import figure_intervals
from langocc.pipeline.run_modalities import LIDAR_CARVING, LIDAR_RAYS, run_modalities


def test_ground_height_fills_the_layer_that_holds_z0():
    grid = GridConfig(bounds=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), shape=(200, 200, 16))
    pred = ground_height_prediction(grid)
    assert pred.shape == (200, 200, 16)
    assert (pred[:, :, 2] == GROUND_CLASS).all()  # layer 2 spans [-0.2, 0.2)
    assert (np.delete(pred, 2, axis=2) == FREE_CLASS).all()
    with pytest.raises(ValueError):
        ground_height_prediction(grid, ground_z=9.0)


def test_teacher_lidar_occupancy_labels_the_voxels_that_hold_seen_points():
    grid = GridConfig(bounds=(0.0, 0.0, 0.0, 4.0, 4.0, 2.0), shape=(4, 4, 2))
    text = np.eye(3)  # prompt q has the feature e_q
    label = np.array([4, 11, 15])  # car, driveable surface, manmade
    points = np.array([[0.5, 0.5, 0.5],   # voxel (0, 0, 0): two points, features e_0 and 0.9 e_0 + 0.44 e_2
                       [0.2, 0.9, 0.1],
                       [3.9, 3.9, 1.9],   # voxel (3, 3, 1): e_1
                       [1.5, 1.5, 1.5],   # voxel (1, 1, 1): unseen, stays free
                       [4.0, 1.0, 1.0],   # on the upper x bound: outside the grid
                       [-0.1, 1.0, 1.0]])  # below the lower x bound: outside
    f = np.array([[1, 0, 0], [0.9, 0, 0.44], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1]], dtype=np.float64)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    seen = np.array([True, True, True, False, True, True])
    pred = teacher_lidar_occupancy(points, f, seen, grid, text, label)
    assert pred.shape == (4, 4, 2) and pred.dtype == np.uint8
    assert pred[0, 0, 0] == 4 and pred[3, 3, 1] == 11
    assert (pred == FREE_CLASS).sum() == 32 - 2  # the unseen point and the two outside leave their voxels free
    # the voxel's label follows the sum of its points' features: a third point tips (0, 0, 0) to manmade
    more = teacher_lidar_occupancy(np.vstack([points, [[0.6, 0.6, 0.6]] * 3]), np.vstack([f, [[0, 0, 1.0]] * 3]),
                                   np.concatenate([seen, [True] * 3]), grid, text, label)
    assert more[0, 0, 0] == 15


def test_chance_ap_is_the_positive_rate():
    labels = np.array([1, 0, 0, 0, 1, 0, 0, 0])
    q = query_ap(labels, np.zeros(8), np.ones(8, bool), None)
    assert chance_ap(q) == pytest.approx(0.25)
    rng = np.random.default_rng(0)  # the mean AP of random rankings approaches it
    from langocc.metrics.retrieval import average_precision

    big = (rng.random(4000) < 0.1).astype(int)
    aps = [average_precision(big, rng.random(4000)) for _ in range(30)]
    assert np.mean(aps) == pytest.approx(big.mean(), abs=0.02)


def test_bootstrap_interval_covers_the_figure_and_narrows_with_more_units():
    rng = np.random.default_rng(1)

    def confusions(n):
        out = []
        for _ in range(n):
            gt = rng.integers(0, 18, 500)
            pred = np.where(rng.random(500) < 0.7, gt, rng.integers(0, 18, 500))
            out.append(confusion_matrix(pred, gt))
        return np.asarray(out)

    small, large = confusions(8), confusions(64)
    widths = []
    for c in (small, large):
        lo, hi = intervals.bootstrap(intervals.confusion_statistic(c, "geometric_iou"), len(c))
        point = geometric_iou(c.sum(axis=0))
        assert lo <= point <= hi
        widths.append(hi - lo)
    assert widths[1] < widths[0]
    same = intervals.confusion_statistic(small, "miou")
    assert intervals.paired_difference(same, same, len(small)) == (0.0, 0.0)


def test_pooled_mean_resamples_whole_units():
    stat = intervals.pooled_mean_statistic([1.0, 1.0, 0.0, float("nan")], [0, 0, 1, 1])
    assert stat(np.array([0, 0])) == 1.0 and stat(np.array([1, 1])) == 0.0
    assert stat(np.array([0, 1])) == pytest.approx(2 / 3)


def test_figure_intervals_use_scenes_when_there_are_enough():
    conf = confusion_matrix(np.array([4, 17, 11]), np.array([4, 17, 17])).tolist()
    few = [{"scene": f"s{i % 2}", "confusion": conf, "ground_height_confusion": conf} for i in range(6)]
    many = [{"scene": f"s{i}", "confusion": conf, "ground_height_confusion": conf} for i in range(6)]
    assert figure_intervals(few, [], [])["occupancy"]["unit"] == "keyframe"
    iv = figure_intervals(many, [], [])["occupancy"]
    assert iv["unit"] == "scene" and iv["n_units"] == 6
    assert iv["geometric_iou_minus_ground_height"] == (0.0, 0.0)
    assert "teacher_projection_miou" not in iv  # only when every keyframe has that confusion
    worse = confusion_matrix(np.array([17, 17, 11]), np.array([4, 17, 17])).tolist()
    both = [{**k, "teacher_projection_confusion": worse, "gt_geometry_confusion": conf} for k in many]
    iv = figure_intervals(both, [], [])["occupancy"]
    assert iv["teacher_projection_geometric_iou"] == (0.0, 0.0)  # no voxel right: IoU 0 on every resample
    assert iv["miou_minus_teacher_projection"][0] > 0  # ours finds the car, the teacher row does not
    assert iv["miou_minus_gt_geometry"] == (0.0, 0.0)


def test_modalities_follow_the_config_and_its_init_chain(tmp_path):
    pre = tmp_path / "pre.pt"
    pre.write_bytes(b"x")
    configs = {pre: {"loss": {"lidar_carving_weight": 1.0}, "data": {"ray_source": "lidar"}, "train": {}}}
    fine = {"loss": {"lidar_carving_weight": 0.0}, "data": {"ray_source": "lidar", "num_input_frames": 1},
            "train": {"init_from": str(pre)}}
    m = run_modalities(fine, read_config=configs.__getitem__)
    assert LIDAR_RAYS in m.train and LIDAR_CARVING in m.train and m.test == ["camera"]
    assert m.code("train") == "C+L" and m.code("test") == "C" and m.init_chain == [str(pre)]
    grid_rays = run_modalities({"data": {"ray_source": "grid"}, "loss": {}, "train": {}})
    assert grid_rays.code("train") == "C" and not grid_rays.train_uses_lidar
    missing = run_modalities({"data": {}, "loss": {}, "train": {"init_from": str(tmp_path / "gone.pt")}})
    assert missing.init_chain[0].startswith("(missing)")


def test_chance_ap_without_a_positive_follows_the_ap_rule():
    q = query_ap(np.zeros(8), np.zeros(8), np.ones(8, bool), None)
    assert chance_ap(q) == 0.0 and np.isnan(chance_ap(q, no_positive="nan"))
