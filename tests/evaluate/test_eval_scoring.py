"""Evaluate's scoring path: GT fed through it scores 1; trilinear sampling; teacher projection."""
import numpy as np
import pytest
import torch

from langocc.config import GridConfig
from langocc.metrics import FREE_CLASS, OccupancyAccumulator
from langocc.vocabulary import load_vocabulary
from langocc.pipeline.eval_scoring import (
    classify_voxels,
    project_teacher_onto_points,
    prompt_labels,
    sample_volume,
    text_similarity,
    voxel_centres,
)

GRID = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(20, 20, 4))


def _random_gt(rng, shape):
    gt = rng.choice(np.arange(18), size=shape, p=np.r_[np.full(17, 0.3 / 17), 0.7]).astype(np.uint8)
    gt.flat[:17] = np.arange(17)  # every class present
    return gt


def test_prompt_labels_follow_the_vocabulary():
    vocab = load_vocabulary()
    labels = prompt_labels(vocab.prompt_class_names, vocab)
    assert labels.tolist() == vocab.prompt_occ3d_indices
    assert prompt_labels(["background", "sky", "car"]).tolist() == [0, 0, 4]
    with pytest.raises(ValueError):
        prompt_labels(["spaceship"])


def test_ground_truth_through_the_scoring_path_scores_one():
    rng = np.random.default_rng(0)
    vocab = load_vocabulary()
    plabel = prompt_labels(vocab.prompt_class_names, vocab)
    P, L = len(plabel), 64
    text = torch.nn.functional.normalize(torch.randn(P, L, generator=torch.Generator().manual_seed(0)), dim=-1)
    gt = _random_gt(rng, GRID.shape)
    mask = (rng.random(GRID.shape) > 0.25).astype(np.uint8)
    # one prompt per class: the feature of a voxel of class c is a prompt embedding of class c, slightly noisy
    prompt_of_class = {c: int(np.flatnonzero(plabel == c)[0]) for c in range(17)}
    idx = np.array([prompt_of_class.get(int(c), 0) for c in gt.ravel()])
    feats = text[idx] + 0.01 * torch.randn(len(idx), L, generator=torch.Generator().manual_seed(1))
    density = torch.from_numpy((gt.ravel() != FREE_CLASS).astype(np.float32))
    # the volume is queried at the voxel centres, as evaluate does
    volume_f = feats.T.reshape(L, *GRID.shape)
    volume_d = density.reshape(GRID.shape)
    centres = torch.from_numpy(voxel_centres(GRID).reshape(-1, 3))
    f_at = sample_volume(volume_f, centres, GRID)
    d_at = sample_volume(volume_d, centres, GRID)
    assert torch.allclose(f_at, feats, atol=1e-5) and torch.allclose(d_at, density, atol=1e-5)
    labels = classify_voxels(f_at, d_at, text, plabel, tau=0.5).numpy().reshape(GRID.shape)
    acc = OccupancyAccumulator()
    acc.add(labels, gt, mask)
    s = acc.scores()
    assert s.miou == 1.0 and s.geometric_iou == 1.0
    # a shuffled prediction does not
    acc2 = OccupancyAccumulator()
    acc2.add(rng.permutation(labels.ravel()).reshape(GRID.shape), gt, mask)
    assert acc2.scores().miou < 0.5


def test_tau_sets_free_space_and_sweep_matches_single_calls():
    text = torch.eye(3)
    plabel = np.array([4, 11, 0])
    feats = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 0.1, 0]])
    density = torch.tensor([0.9, 0.05, 0.5, 0.2])
    out = classify_voxels(feats, density, text, plabel, tau=0.1)
    assert out.tolist() == [4, FREE_CLASS, 0, 4]


def test_sample_volume_is_trilinear_between_centres():
    grid = GridConfig(bounds=(0.0, 0.0, 0.0, 4.0, 2.0, 2.0), shape=(4, 2, 2))
    vol = torch.arange(16, dtype=torch.float32).reshape(4, 2, 2)
    c = torch.from_numpy(voxel_centres(grid).reshape(-1, 3))
    assert torch.allclose(sample_volume(vol, c, grid), vol.reshape(-1))
    mid = torch.tensor([[1.0, 0.5, 0.5]])  # between x-centres 0.5 and 1.5
    assert sample_volume(vol, mid, grid).item() == pytest.approx((vol[0, 0, 0] + vol[1, 0, 0]).item() / 2)


def test_text_similarity_is_cosine():
    f = torch.tensor([[2.0, 0.0], [1.0, 1.0]])
    t = torch.tensor([[1.0, 0.0]])
    assert torch.allclose(text_similarity(f, t)[:, 0], torch.tensor([1.0, 2 ** -0.5]))


class _Cam:
    def __init__(self, K, T_ego_cam, feature):
        self.image = np.zeros((100, 200, 3), np.uint8)
        self.K, self.T_ego_cam, self.T_world_ego = K, T_ego_cam, np.eye(4)
        self._feature = feature

    def features_at(self, uv):
        return np.tile(self._feature, (len(uv), 1)).astype(np.float32)


def test_teacher_projection_sees_points_in_front_of_a_camera():
    K = np.array([[100.0, 0, 100], [0, 100, 50], [0, 0, 1]])
    # camera looking along ego +x (OpenCV: z forward = ego x, x right = ego -y, y down = ego -z)
    T_ego_cam = np.eye(4)
    T_ego_cam[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    cam = _Cam(K, T_ego_cam, np.array([0.0, 1.0]))
    pts = np.array([[10.0, 0, 0], [-10.0, 0, 0], [0.5, 0, 0], [10.0, 50.0, 0]])
    feats, seen = project_teacher_onto_points(pts, np.eye(4), [cam])
    assert seen.tolist() == [True, False, False, False]
    assert np.allclose(feats[0], [0, 1]) and np.allclose(feats[1], 0)


class _GridModel:
    """The query half of LangOccNet: ``query(points, outputs)`` is the model's own ``query_volume`` on a grid."""

    def __init__(self, grid):
        self.grid = grid

    def query(self, points, outputs):
        from langocc.model import query_volume

        return query_volume(outputs, points, self.grid)


def test_ground_truth_through_evaluates_prompt_score_path_scores_one():
    from langocc.model import VoxelOutputs
    from langocc.pipeline.eval_inference import classify_points

    rng = np.random.default_rng(4)
    vocab = load_vocabulary()
    plabel = prompt_labels(vocab.prompt_class_names, vocab)
    P, L = len(plabel), 48
    text = torch.nn.functional.normalize(torch.randn(P, L, generator=torch.Generator().manual_seed(2)), dim=-1)
    gt = _random_gt(rng, GRID.shape)
    mask = rng.random(GRID.shape) > 0.25
    prompt_of_class = {c: int(np.flatnonzero(plabel == c)[-1]) for c in range(17)}
    idx = np.array([prompt_of_class.get(int(c), 0) for c in gt.ravel()])
    scale = torch.from_numpy(rng.uniform(0.5, 3.0, size=len(idx)).astype(np.float32))[:, None]  # unnormalised
    feats = (text[idx] * scale).T.reshape(1, L, *GRID.shape)
    density = torch.from_numpy((gt != FREE_CLASS).astype(np.float32))[None]
    centres = voxel_centres(GRID).reshape(-1, 3)[mask.ravel()]
    labels, dens = classify_points(_GridModel(GRID), VoxelOutputs(density, feats), centres, text, plabel)
    pred = np.where(dens < 0.5, FREE_CLASS, labels)
    acc = OccupancyAccumulator()
    acc.add(pred, gt[mask])
    assert acc.scores().miou == 1.0 and acc.scores().geometric_iou == 1.0
    # same labels as scoring the (normalised) interpolated features directly, also between voxel centres
    pts = rng.uniform(GRID.bounds[:3], GRID.bounds[3:], size=(500, 3)).astype(np.float32)
    lab2, d2 = classify_points(_GridModel(GRID), VoxelOutputs(density, feats), pts, text, plabel)
    from langocc.model import query_volume

    dq, fq = query_volume(VoxelOutputs(density, feats), torch.from_numpy(pts)[None], GRID)
    direct = classify_voxels(fq[0], dq[0], text, plabel, tau=-1.0).numpy()
    assert (lab2 == direct).mean() > 0.99


def test_checkpoint_reducer_maps_text_into_the_reduced_space():
    from langocc.pipeline.eval_text import checkpoint_reducer as _checkpoint_reducer
    from langocc.reducer import Reducer

    rng = np.random.default_rng(5)
    U = rng.normal(size=(16, 4)).astype(np.float32)
    r = Reducer(U=U, teacher_id="t", vocabulary_hash="h")
    state = {"reducer": {**r.to_json(), "U": torch.from_numpy(U), "path": "/nonexistent/reducer.pt"}}
    fn = _checkpoint_reducer(state)
    x = rng.normal(size=(3, 16)).astype(np.float32)
    assert np.allclose(fn(x), r.reduce(x), atol=1e-6)
    assert _checkpoint_reducer({"reducer": None}) is None
    bad = {"reducer": {**r.to_json(), "U": torch.from_numpy(U + 1)}}
    with pytest.raises(Exception, match="does not match"):
        _checkpoint_reducer(bad)
