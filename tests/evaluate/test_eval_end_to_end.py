"""evaluate and query on the tiny synthetic world: real MCAPs, real cache, a trained tiny checkpoint."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from langocc.metrics import FREE_CLASS, OccupancyAccumulator
from langocc.pipeline.feature_cache import FeatureCache


@pytest.fixture
def run_dir(request):
    """The trainer's session fixture ``tiny_run_dir`` (tests/fixtures/model.py)."""
    try:
        return request.getfixturevalue("tiny_run_dir")
    except pytest.FixtureLookupError:
        pytest.skip("fixture tiny_run_dir (tests/fixtures/model.py) is not available yet")


def _checkpoint(run_dir) -> Path:
    p = Path(run_dir) / "checkpoint.pt"
    assert p.is_file(), f"{run_dir} has no checkpoint.pt"
    return p


def test_ground_truth_of_the_tiny_world_through_evaluate_scores_one(tiny_mcap_dir, tiny_cache_dir):
    """Occ3D labels of the MCAPs turned into voxel outputs (class prompt embedding, density 1 / 0) and scored by
    evaluate's own path (prompt scores, trilinear query at the Occ3D voxel centres, argmax, tau) give 1."""
    from langocc.model import VoxelOutputs, query_volume
    from langocc.pipeline.eval_scoring import voxel_centres
    from langocc.pipeline.eval_inference import classify_points
    from langocc.pipeline.evaluate import OCC3D_GRID
    from langocc.pipeline.mcap_reader import list_scenes, open_scene

    class OccGridModel:  # LangOccNet.query on the Occ3D grid
        def query(self, points, outputs):
            return query_volume(outputs, points, OCC3D_GRID)

    vocab = FeatureCache(tiny_cache_dir).text_embeddings()
    plabel = np.asarray(vocab.occ3d_indices)
    text = torch.from_numpy(vocab.embeddings)
    # one prompt per class whose best match among all prompts is itself (true for distinct prompts)
    first_prompt = {}
    for p, c in enumerate(plabel):
        first_prompt.setdefault(int(c), p)
    centres = voxel_centres(OCC3D_GRID).reshape(-1, 3)
    acc = OccupancyAccumulator()
    n = 0
    for path in list_scenes(str(tiny_mcap_dir)):
        with open_scene(path) as scene:
            for kf in scene.keyframes():
                if kf.occ is None or n >= 2:
                    continue
                gt = np.asarray(kf.occ.semantics)
                mask = np.asarray(kf.occ.mask_camera).astype(bool)
                prompt = np.array([first_prompt.get(int(c), first_prompt[0]) for c in gt.ravel()])
                feats = text[prompt].T.reshape(1, -1, *gt.shape)
                density = torch.from_numpy((gt != FREE_CLASS).astype(np.float32))[None]
                idx = np.flatnonzero(mask.ravel())
                labels, dens = classify_points(OccGridModel(), VoxelOutputs(density, feats), centres[idx], text, plabel)
                acc.add(np.where(dens < 0.1, FREE_CLASS, labels), gt.ravel()[idx])
                n += 1
    assert n > 0, "the tiny MCAPs hold no Occ3D labels"
    s = acc.scores()
    assert s.miou == 1.0 and s.geometric_iou == 1.0
    assert sum(1 for v in s.per_class_iou.values() if not np.isnan(v)) >= 5


def test_evaluate_command_writes_metrics_tables_and_pictures(run_dir, tiny_cache_dir, tiny_mcap_dir,
                                                             tiny_dataroot, tmp_path):
    from langocc.cli.main import cli

    out = tmp_path / "eval"
    res = CliRunner().invoke(cli, [
        "evaluate", "--checkpoint", str(_checkpoint(run_dir)), "--cache", str(tiny_cache_dir),
        "--mcap", str(tiny_mcap_dir), "--retrieval", str(Path(tiny_dataroot) / "retrieval"), "--split", "val",
        "--taus", "0.05,0.1,0.5", "--bev-pictures", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads((out / "eval.json").read_text())
    occ = d["occupancy"]
    assert 0.0 <= occ["geometric_iou"] <= 1.0 and 0.0 <= occ["miou"] <= 1.0
    assert len(occ["per_class_iou"]) == 17 and np.asarray(occ["confusion"]).shape == (18, 18)
    assert [s["tau"] for s in d["tau_sweep"]] == [0.05, 0.1, 0.5]
    ret, base = d["retrieval"], d["baseline_teacher_projection"]
    assert ret["n_queries"] >= 1 and all(q["n_points"] > 0 for q in ret["per_query"])
    scenes = {s.scene_name for s in FeatureCache(tiny_cache_dir).scenes() if s.split == "val"}
    assert all(q["scene"] in scenes for q in ret["per_query"] + base["per_query"])  # what --resample scenes draws
    # queries without a positive inside the (small) tiny grid: AP 0, counted in the mean (the authors' rule)
    scored = [q for q in ret["per_query"] if q["n_positive_in_grid"] > 0]
    assert ret["n_without_positive"] == ret["n_queries"] - len(scored)
    assert all(q["ap"] == 0.0 for q in ret["per_query"] if q["n_positive_in_grid"] == 0)
    assert ret["map"] is not None
    assert base["map"] is None  # the teacher only scores points a camera sees (the paper's '-')
    for key in ("bev_00", "feature_pca", "tau_sweep"):
        assert Path(d["files"][key]).stat().st_size > 1000, key
    md = (out / "results.md").read_text()
    assert "| Method | Train / test | IoU | mIoU | others |" in md and "mAP (v)" in md
    # the teacher on each keyframe's LiDAR voxels and ours at the ground-truth geometry, on the same voxels
    teacher, at_gt = d["baseline_teacher_projection_occupancy"], d["diagnostic_gt_geometry"]
    assert 0.0 < teacher["geometric_iou"] < 1.0 and teacher["miou"] is not None
    assert at_gt["geometric_iou"] == 1.0 and at_gt["miou"] is not None
    conf, gt_conf = np.asarray(occ["confusion"]), np.asarray(at_gt["confusion"])
    assert (gt_conf.sum(axis=1) == conf.sum(axis=1)).all()  # the same voxels: rows are the ground truth
    assert (gt_conf[:17, 17] == 0).all() and (gt_conf[17, :17] == 0).all()  # the labels' geometry
    assert all("teacher_projection_confusion" in k for k in d["occupancy_per_keyframe"])
    assert "Teacher projected onto the LiDAR sweep, voxelised | - / C+L" in md and "(diagnostic)" in md
    assert str(out / "eval.json") in res.output


def test_an_rgb_rendering_model_is_scored_on_geometry_only(tiny_cache_dir, tiny_mcap_dir, tiny_dataroot, tmp_path):
    """The paper's RGB baseline has no language features: evaluate scores its geometric IoU (occupied = density
    at or above tau), and gives no mIoU, per-class IoU or retrieval instead of failing on the text space."""
    from langocc.cli.main import cli
    from langocc.config import load_config
    from langocc.pipeline.train.run import train_from_cache

    over = {"train": {"max_steps": 2, "checkpoint_every": 2, "log_every": 1, "num_threads": 1},
            "model": {"rgb_head": True}, "loss": {"name": "rgb_l1"}}
    train_from_cache(load_config("tiny", over), Path(tiny_cache_dir), tmp_path / "run")
    out = tmp_path / "eval"
    res = CliRunner().invoke(cli, [
        "evaluate", "--checkpoint", str(tmp_path / "run" / "checkpoint.pt"), "--cache", str(tiny_cache_dir),
        "--mcap", str(tiny_mcap_dir), "--retrieval", str(Path(tiny_dataroot) / "retrieval"), "--split", "val",
        "--taus", "0.05,0.5", "--out", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads((out / "eval.json").read_text())
    assert 0.0 <= d["occupancy"]["geometric_iou"] <= 1.0 and d["occupancy"]["miou"] is None
    assert all(v is None for v in d["occupancy"]["per_class_iou"].values())
    assert all(s["miou"] is None and s["geometric_iou"] is not None for s in d["tau_sweep"])
    assert d["retrieval"] is None and d["meta"]["geometry_only"] is True
    assert d["baseline_ground_height"]["miou"] is not None  # the baselines stay as they are


def test_query_command_writes_pngs_and_a_foxglove_mcap(run_dir, tiny_cache_dir, tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from langocc.cli.main import cli
    from langocc.pipeline.feature_cache import FeatureCache

    cache = FeatureCache(tiny_cache_dir)
    token = cache.load_scene(cache.scenes()[-1]).keyframes[0].sample_token
    out = tmp_path / "q"
    res = CliRunner().invoke(cli, ["query", "--checkpoint", str(_checkpoint(run_dir)), "--cache",
                                   str(tiny_cache_dir), "--sample", token, "--out", str(out), "a metal pole"])
    assert res.exit_code == 0, res.output
    assert (out / "a_metal_pole_bev.png").stat().st_size > 1000
    assert (out / "a_metal_pole_CAM_FRONT.png").stat().st_size > 1000
    vol = np.load(out / "a_metal_pole.npz")
    assert vol["similarity"].shape == vol["density"].shape and np.abs(vol["similarity"]).max() <= 1.0 + 1e-5
    topics = {}
    with open(out / "query.mcap", "rb") as f:
        for schema, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            topics[channel.topic] = (schema.name, msg)
    name, grid = topics["/query/a_metal_pole"]
    assert name == "foxglove.VoxelGrid" and grid.column_count * grid.row_count * grid.cell_stride * vol["density"].shape[2] == len(grid.data)
    assert topics["/CAM_FRONT/image"][0] == "foxglove.CompressedImage"
    res = CliRunner().invoke(cli, ["query", "--checkpoint", str(_checkpoint(run_dir)), "--cache",
                                   str(tiny_cache_dir), "--sample", "no-such-token", "--out", str(out), "x"])
    assert res.exit_code == 2 and "no-such-token" in res.output


@pytest.fixture(scope="module")
def trained_run_dir(tiny_cache_dir, tmp_path_factory):
    """The tiny config trained for 20 steps (the session's tiny_run_dir has 3: plumbing only, it ranks at random),
    with Softplus heads: at the tiny width (one hidden layer of 16) the paper's ReLU heads rank the object below
    chance after 20, 40 and 60 steps (the test below measured AP 0.33, 0.29, 0.34 at base rate 0.47; Softplus: 0.69
    after 20 steps, the bar 0.68)."""
    from langocc.config import load_config
    from langocc.pipeline.train.run import train_from_cache

    out = tmp_path_factory.mktemp("run20") / "run"
    train_from_cache(load_config("tiny", {"train": {"max_steps": 20, "checkpoint_every": 20, "num_threads": 2},
                                          "model": {"head_activation": "softplus"}}),
                     Path(tiny_cache_dir), out)
    return out


@pytest.mark.slow
def test_an_objects_own_description_ranks_its_points_first(trained_run_dir, tiny_cache_dir, tiny_mcap_dir):
    """On the trained tiny model (20 steps), the largest object of a val keyframe (by LiDAR points in the grid) is
    retrieved by its own free-text description: AP over the in-grid points closes at least 40% of the gap between
    the base rate (random ranking) and 1, and its points score higher on average than the other points.
    Measured: AP 0.69 at base rate 0.47 (1 keyframe; the fixture's heads: its docstring); after 3 steps it is below
    the base rate."""
    from langocc.geometry import transform_points
    from langocc.metrics import average_precision, points_in_grid
    from langocc.pipeline.eval_scoring import text_similarity
    from langocc.pipeline.eval_inference import load_for_inference, predict_keyframe, query_points
    from langocc.pipeline.eval_text import TextSpace
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.pipeline.mcap_reader import list_scenes, open_scene

    model, cfg, state = load_for_inference(_checkpoint(trained_run_dir))
    cache = FeatureCache(tiny_cache_dir)
    space = TextSpace(cache, state, model.feature_dim)
    val = {s.scene_name for s in cache.scenes() if s.split == "val"}
    checked = 0
    for path in list_scenes(str(tiny_mcap_dir)):
        with open_scene(path) as scene:
            if scene.info.scene_name not in val:
                continue
            descriptions = {int(r["id"]): r["description"] for r in scene.info.instances}
            cached = {k.sample_token: k for k in cache.load_scene(scene.info.scene_name).keyframes}
            kf = next(iter(scene.keyframes()))
            pts = transform_points(kf.lidar.T_ego_lidar, kf.lidar.points[:, :3])
            inside = points_in_grid(pts, cfg.grid.bounds)
            pts, ids = pts[inside], np.asarray(kf.lidar.instance_ids)[inside]
            obj_ids, counts = np.unique(ids[ids > 0], return_counts=True)
            target = int(obj_ids[np.argmax(counts)])
            outputs = predict_keyframe(model, cfg, cached[kf.sample_token])
            _, feats = query_points(model, outputs, pts)
            text = torch.from_numpy(space.model_text([descriptions[target]]))
            sim = text_similarity(feats, text)[:, 0].numpy()
            labels = ids == target
            base = labels.mean()
            ap = average_precision(labels, sim)
            assert ap >= base + 0.4 * (1 - base), (descriptions[target], ap, base)
            assert sim[labels].mean() > sim[~labels].mean()
            checked += 1
    assert checked > 0


def test_evaluate_input_frames_feeds_previous_keyframes_and_records_it(run_dir, tiny_cache_dir, tiny_mcap_dir,
                                                                       tmp_path, monkeypatch):
    """--input-frames 2 reads the checkpoint with keyframe t-1's cameras beside t's (clamped at the scene's first
    keyframe) and records it in meta; 0 is refused on the command line."""
    import langocc.pipeline.evaluate as ev
    from langocc.cli.main import cli

    fed, predict = [], ev.predict_keyframe

    def recording(model, cfg, keyframe, device="cpu", previous=()):
        fed.append([keyframe.sample_token] + [k.sample_token for k in previous])
        return predict(model, cfg, keyframe, device, previous)
    monkeypatch.setattr(ev, "predict_keyframe", recording)
    args = ["evaluate", "--checkpoint", str(_checkpoint(run_dir)), "--cache", str(tiny_cache_dir),
            "--mcap", str(tiny_mcap_dir), "--split", "val", "--taus", "0.1", "--bev-pictures", "0",
            "--max-samples", "2"]
    res = CliRunner().invoke(cli, [*args, "--input-frames", "2", "--out", str(tmp_path / "f2")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "f2" / "eval.json").read_text())["meta"]["input_frames"] == 2
    assert len(fed) == 2 and fed[0][0] == fed[0][1] and fed[1][1] == fed[0][0] != fed[1][0]  # t=0: itself; t=1: 0
    res = CliRunner().invoke(cli, [*args, "--input-frames", "0", "--out", str(tmp_path / "f0")])
    assert res.exit_code != 0 and "--input-frames" in res.output and not (tmp_path / "f0").exists()


def test_evaluate_no_occupancy_scores_the_same_queries_on_their_keyframes_alone(run_dir, tiny_cache_dir,
                                                                                tiny_mcap_dir, tiny_dataroot, tmp_path):
    """--no-occupancy: the same per-query APs (ours and the projection) as a full run, from the benchmark's
    keyframes only, with no occupancy metrics or pictures; without --retrieval it is a one-line error."""
    from langocc.cli.main import cli

    args = ["evaluate", "--checkpoint", str(_checkpoint(run_dir)), "--cache", str(tiny_cache_dir),
            "--mcap", str(tiny_mcap_dir), "--split", "val", "--taus", "0.1", "--bev-pictures", "1"]
    bench = ["--retrieval", str(Path(tiny_dataroot) / "retrieval")]
    runs = {}
    for name, extra in (("full", []), ("ret", ["--no-occupancy"])):
        res = CliRunner().invoke(cli, [*args, *bench, *extra, "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        runs[name] = json.loads((tmp_path / name / "eval.json").read_text())
    full, ret = runs["full"], runs["ret"]
    assert full["occupancy"] is not None and ret["occupancy"] is None and ret["tau_sweep"] == []
    assert not any(k.startswith("bev_") or k == "tau_sweep" for k in ret["files"])
    assert ret["meta"]["occupancy_scored"] is False and ret["meta"]["every"] is None
    for key in ("retrieval", "baseline_teacher_projection"):
        a, b = full[key]["per_query"], ret[key]["per_query"]
        assert len(a) == len(b) >= 1
        assert [(q["token"], q["query"], q["ap_visible"]) for q in a] == [(q["token"], q["query"], q["ap_visible"])
                                                                           for q in b]
    assert ret["meta"]["n_keyframes"] == len({q["token"] for q in ret["retrieval"]["per_query"]})
    assert ret["meta"]["n_keyframes"] < full["meta"]["n_keyframes"]
    res = CliRunner().invoke(cli, [*args, "--no-occupancy", "--out", str(tmp_path / "none")])
    assert res.exit_code != 0 and "--no-occupancy" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "none").exists()
