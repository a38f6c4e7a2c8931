"""Occ3D and POP-3D metric code against hand-built cases and sklearn."""
import numpy as np
import pytest
from sklearn.metrics import average_precision_score

from langocc.metrics import (
    FREE_CLASS,
    OCC3D_CLASS_NAMES,
    OccupancyAccumulator,
    average_precision,
    confusion_matrix,
    geometric_iou,
    geometric_iou_from_density,
    mean_average_precision,
    mean_iou,
    occupied_recall,
    per_class_iou,
    points_in_grid,
    query_ap,
    retrieval_scores,
    scores_from_confusion,
    similarity_to_score,
)


def test_confusion_matrix_rows_are_gt_and_mask_drops_voxels():
    gt = np.array([0, 1, 1, 2, 17, 17])
    pred = np.array([0, 1, 2, 2, 17, 3])
    mask = np.array([1, 1, 1, 1, 1, 0])
    conf = confusion_matrix(pred, gt, mask)
    assert conf.shape == (18, 18)
    assert conf.sum() == 5
    assert conf[1, 2] == 1  # gt 1 predicted 2
    assert conf[2, 1] == 0
    assert conf[17, 3] == 0  # masked out
    assert confusion_matrix(pred, gt)[17, 3] == 1


def test_per_class_iou_hand_computed_with_nan_classes():
    conf = np.zeros((18, 18), dtype=np.int64)
    conf[0, 0] = 3
    conf[0, 1] = 1  # gt 0 -> pred 1
    conf[1, 1] = 2
    conf[2, 0] = 2  # gt 2 never predicted: IoU 0
    conf[17, 17] = 10
    conf[17, 4] = 2  # class 4 predicted, never in GT: IoU 0 (not nan)
    ious = per_class_iou(conf)
    assert ious[0] == pytest.approx(3 / (4 + 5 - 3))
    assert ious[1] == pytest.approx(2 / (2 + 3 - 2))
    assert ious[2] == 0.0
    assert ious[4] == 0.0
    assert ious[17] == pytest.approx(10 / 12)
    absent = [c for c in range(17) if c not in (0, 1, 2, 4)]
    assert np.all(np.isnan(ious[absent]))
    expected_miou = np.mean([3 / 6, 2 / 3, 0.0, 0.0])
    assert mean_iou(conf) == pytest.approx(expected_miou)
    # geometric: occupied = 0..16. TP = 3+1+2+2 = 8, FN = gt occ predicted free = 0, FP = free predicted occ = 2
    assert geometric_iou(conf) == pytest.approx(8 / 10)


def test_occupied_recall_counts_any_occupied_label_and_is_nan_for_absent_classes():
    gt = np.array([4, 4, 4, 4, 11, 11, 17])
    pred = np.array([4, 11, 17, 17, 11, 11, 4])  # car: one right, one mislabelled, two free
    conf = confusion_matrix(pred, gt)
    rec = occupied_recall(conf)
    assert rec.shape == (17,) and rec[4] == pytest.approx(0.5) and rec[11] == 1.0
    assert np.isnan(rec[0]) and np.isnan(rec[16])
    s = scores_from_confusion(conf)
    assert s.occupied_recall["car"] == pytest.approx(0.5) and s.to_dict()["occupied_recall"]["others"] is None


def test_free_class_is_not_in_miou_but_others_is():
    conf = np.zeros((18, 18), dtype=np.int64)
    conf[0, 0] = 5
    conf[17, 0] = 5  # free predicted as others: others IoU 0.5
    assert mean_iou(conf) == pytest.approx(0.5)
    conf[17, 17] = 100
    assert mean_iou(conf) == pytest.approx(0.5)


def test_mask_camera_changes_the_scores():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 18, size=(20, 20, 4)).astype(np.uint8)
    pred = gt.copy()
    mask = np.zeros_like(gt)
    mask[:10] = 1
    pred[10:] = (pred[10:] + 1) % 18  # all wrong outside the mask
    s = scores_from_confusion(confusion_matrix(pred, gt, mask))
    assert s.miou == pytest.approx(1.0)
    assert s.geometric_iou == pytest.approx(1.0)
    assert s.n_voxels == int(mask.sum())
    s_all = scores_from_confusion(confusion_matrix(pred, gt))
    assert s_all.miou < 0.75


def test_ground_truth_against_itself_scores_one():
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 18, size=(30, 30, 8)).astype(np.uint8)
    gt[0, 0, :3] = np.arange(3)  # make sure a few classes are present
    mask = rng.random(gt.shape) > 0.3
    acc = OccupancyAccumulator()
    acc.add(gt, gt, mask)
    acc.add(gt[::-1].copy(), gt[::-1].copy(), mask)
    s = acc.scores()
    assert acc.n_samples == 2
    assert s.miou == 1.0 and s.geometric_iou == 1.0
    assert all(v == 1.0 for v in s.per_class_iou.values() if not np.isnan(v))
    d = s.to_dict()
    assert set(d["per_class_iou"]) == set(OCC3D_CLASS_NAMES[:17])


def test_accumulator_sums_before_dividing():
    # Two samples: per-sample mIoUs would average differently than the dataset-level confusion.
    gt1, pred1 = np.array([1, 1, 1, 1]), np.array([1, 1, 1, 1])
    gt2, pred2 = np.array([1]), np.array([2])
    acc = OccupancyAccumulator()
    acc.add(pred1, gt1)
    acc.add(pred2, gt2)
    ious = acc.scores().per_class_iou
    assert ious["barrier"] == pytest.approx(4 / 5)
    assert ious["bicycle"] == 0.0


def test_geometric_iou_from_density_matches_confusion_path():
    rng = np.random.default_rng(2)
    gt = rng.choice([0, 4, 11, FREE_CLASS], size=(2, 10, 10, 4), p=[0.1, 0.1, 0.1, 0.7]).astype(np.uint8)
    density = rng.random(gt.shape)
    mask = rng.random(gt.shape) > 0.2
    tau = 0.4
    pred_occ = density >= tau
    gt_occ = gt != FREE_CLASS
    tp = (pred_occ & gt_occ & mask).sum()
    fp = (pred_occ & ~gt_occ & mask).sum()
    fn = (~pred_occ & gt_occ & mask).sum()
    assert geometric_iou_from_density(density, gt, mask, tau) == pytest.approx(tp / (tp + fp + fn))
    torch = pytest.importorskip("torch")
    assert geometric_iou_from_density(torch.from_numpy(density), torch.from_numpy(gt), torch.from_numpy(mask), tau) == pytest.approx(
        tp / (tp + fp + fn)
    )
    perfect = np.where(gt_occ, 1.0, 0.0)
    assert geometric_iou_from_density(perfect, gt, mask, 0.1) == 1.0


def test_empty_confusion_is_nan_and_bad_shapes_raise():
    conf = np.zeros((18, 18), dtype=np.int64)
    assert np.isnan(mean_iou(conf)) and np.isnan(geometric_iou(conf))
    assert scores_from_confusion(conf).to_dict()["miou"] is None
    with pytest.raises(ValueError):
        confusion_matrix(np.zeros(3, int), np.zeros(4, int))
    with pytest.raises(ValueError):
        confusion_matrix(np.array([18]), np.array([0]))


def test_average_precision_matches_sklearn():
    rng = np.random.default_rng(3)
    for _ in range(5):
        labels = rng.random(500) < 0.1
        scores = rng.random(500) + 0.5 * labels
        assert average_precision(labels, scores) == pytest.approx(average_precision_score(labels, scores))
    assert average_precision(np.array([0, 1, 1]), np.array([0.1, 0.9, 0.8])) == 1.0


def test_a_query_without_positive_scores_zero_and_counts_or_with_nan_is_left_out():
    """The authors' rule (tools/eval_open_vocab.py: sklearn's AP of an all-negative query, 0, averaged with the
    others) is the default; ``no_positive="nan"`` leaves such a query out of the mean."""
    negatives, scores = np.zeros(5, bool), np.arange(5.0)
    with pytest.warns(UserWarning, match="No positive class"):
        assert average_precision_score(negatives, scores) == 0.0  # what the authors' call returns
    assert average_precision(negatives, scores) == 0.0 and average_precision(np.zeros(0), np.zeros(0)) == 0.0
    assert np.isnan(average_precision(negatives, scores, no_positive="nan"))
    hit = (np.array([1, 0, 0, 0, 0]), np.array([0.9, 0.1, 0.2, 0.3, 0.4]))  # AP 1
    grid = np.ones(5, bool)
    authors = retrieval_scores([query_ap(*hit, grid, None), query_ap(negatives, scores, grid, None)])
    assert authors.map == pytest.approx(0.5) and authors.n_without_positive == 1
    left_out = retrieval_scores([query_ap(*hit, grid, None, no_positive="nan"),
                                 query_ap(negatives, scores, grid, None, no_positive="nan")])
    assert left_out.map == pytest.approx(1.0) and left_out.n_without_positive == 1
    with pytest.raises(ValueError, match="no_positive"):
        average_precision(negatives, scores, no_positive="skip")


def test_in_grid_test_is_strict_by_default():
    bounds = [-40, -40, -1, 40, 40, 5.4]
    pts = np.array([[-40.0, 0, 0], [0, 0, -1.0], [0, 0, 0], [40.0, 0, 0], [0, 0, 5.4], [-39.99, 0, -0.99]])
    assert points_in_grid(pts, bounds).tolist() == [False, False, True, False, False, True]  # lo < p < hi
    assert points_in_grid(pts, bounds, strict=False).tolist() == [True, True, True, False, False, True]


def test_query_ap_restricts_to_grid_and_visible_points():
    points = np.array([[0, 0, 0], [1, 1, 1], [50, 0, 0], [2, 2, 2], [3, 3, 3]], dtype=float)
    labels = np.array([1, 0, 1, 1, 0])
    scores = np.array([0.9, 0.8, 0.1, 0.2, 0.95])
    in_grid = points_in_grid(points, [-40, -40, -1, 40, 40, 5.4])
    assert in_grid.tolist() == [True, True, False, True, True]
    visible = np.array([0, 1, 2])
    q = query_ap(labels, scores, in_grid, visible, token="t", query="a car")
    assert q.ap == pytest.approx(average_precision_score(labels[in_grid], scores[in_grid]))
    assert q.ap_visible == pytest.approx(1.0)  # visible & in grid: points 0 (pos, 0.9), 1 (neg, 0.8)
    assert (q.n_in_grid, q.n_visible, q.n_positive_in_grid, q.n_positive_visible) == (4, 2, 2, 1)
    r = retrieval_scores([q, query_ap(np.zeros(5), scores, in_grid, visible)])
    assert r.n_queries == 2 and r.n_without_positive == 1
    assert r.map == pytest.approx(q.ap / 2)  # the query without a positive: AP 0, counted
    assert r.to_dict()["per_query"][1]["ap"] == 0.0
    r = retrieval_scores([q, query_ap(np.zeros(5), scores, in_grid, visible, no_positive="nan")])
    assert r.map == pytest.approx(q.ap) and r.to_dict()["per_query"][1]["ap"] is None


def test_score_mapping_and_mean():
    assert similarity_to_score(np.array([-1.0, 0.0, 1.0])).tolist() == [0.0, 0.5, 1.0]
    assert mean_average_precision([0.5, float("nan"), 0.7]) == pytest.approx(0.6)
    assert np.isnan(mean_average_precision([]))
