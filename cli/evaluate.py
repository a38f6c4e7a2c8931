"""``langocc evaluate``: Occ3D zero-shot semantic occupancy + POP-3D retrieval of a checkpoint."""
from __future__ import annotations

import click

DEFAULT_TAUS = "0.02,0.05,0.1,0.15,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9"
"""``--taus`` default: :data:`langocc.pipeline.evaluate.DEFAULT_TAUS` as text (a test keeps them equal; the
pipeline module is imported only when the command runs, so ``langocc --help`` does not load torch)."""


@click.command("evaluate")
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, exists=True), help="RUN_DIR/checkpoint.pt (or any checkpoint file).")
@click.option("--cache", "cache_dir", required=True, type=click.Path(file_okay=False, exists=True), help="Feature cache the model was trained on.")
@click.option("--mcap", "mcap_dir", required=True, type=click.Path(file_okay=False, exists=True), help="MCAP folder (Occ3D GT and LiDAR; ingest with --occ3d).")
@click.option("--retrieval", "retrieval_dir", default=None, type=click.Path(file_okay=False, exists=True),
              help="POP-3D-format benchmark folder (DATAROOT/retrieval); omit to skip retrieval.")
@click.option("--split", default="val", show_default=True, help="Scenes of this split (and retrieval_anns_<split>.csv).")
@click.option("--retrieval-split", default=None,
              help="retrieval_anns_<this>.csv (default: --split if all/train/val/test, else all).")
@click.option("--tau", default=0.1, show_default=True, type=float, help="Density threshold below which a voxel is free.")
@click.option("--taus", default=DEFAULT_TAUS, show_default=True, help="Thresholds of the sweep picture (comma-separated).")
@click.option("--device", default="cpu", show_default=True, help="torch device (cpu, cuda, cuda:1).")
@click.option("--max-samples", default=None, type=int, help="Evaluate at most this many keyframes.")
@click.option("--every", default=1, show_default=True, type=int,
              help="Score every N-th keyframe of each scene (keyframes with retrieval queries always).")
@click.option("--bev-pictures", default=3, show_default=True, type=int, help="BEV prediction-vs-GT pictures to draw.")
@click.option("--no-occupancy", is_flag=True,
              help="Retrieval only: score the keyframes of the benchmark's entries, not the Occ3D labels "
                   "(needs --retrieval; --every no longer matters).")
@click.option("--no-baseline", is_flag=True, help="Skip the teacher-projection (MaskCLIP row) baselines: retrieval and LiDAR-voxel occupancy.")
@click.option("--no-ema", is_flag=True, help="Use the raw weights even if the checkpoint has EMA weights.")
@click.option("--reducer", default=None, type=click.Path(dir_okay=False, exists=True),
              help="Reducer of a reduced cache (default: the copy in the cache folder).")
@click.option("--input-frames", type=click.IntRange(min=1), default=None,
              help="Keyframes the encoder sees: the current one and the previous N-1 (the paper's temporal input). "
                   "Default: the checkpoint's data.num_input_frames.")
@click.option("--name", "method_name", default=None, help="Row name in the tables (default LangOcc (Full|Reduced)).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="EVAL_DIR for eval.json, results.md and pictures/.")
def command(checkpoint, cache_dir, mcap_dir, retrieval_dir, split, retrieval_split, tau, taus, device, max_samples, every, bev_pictures,
            no_occupancy, no_baseline, no_ema, reducer, input_frames, method_name, out_dir) -> None:
    """Score a checkpoint on Occ3D-format labels (IoU, mIoU, per class) and POP-3D retrieval (mAP, mAP(v))."""
    from langocc.pipeline.evaluate import EvaluateOptions, evaluate

    try:
        tau_list = tuple(float(t) for t in taus.split(",") if t.strip())
    except ValueError:
        raise click.BadParameter(f"--taus must be comma-separated numbers, got {taus!r}") from None
    opts = EvaluateOptions(checkpoint=checkpoint, cache_dir=cache_dir, mcap_dir=mcap_dir, out_dir=out_dir,
                           retrieval_dir=retrieval_dir, split=split, retrieval_split=retrieval_split,
                           tau=tau, taus=tau_list, device=device, max_samples=max_samples, every=every,
                           n_bev_pictures=bev_pictures, occupancy=not no_occupancy, baseline=not no_baseline,
                           use_ema=not no_ema, reducer=reducer, method_name=method_name, input_frames=input_frames)
    result = evaluate(opts, progress=True)
    from langocc.pipeline.eval_report import render_markdown

    click.echo(render_markdown(result))
    click.echo(f"wrote {result.files['json']}, {result.files['markdown']} and pictures:")
    for key, path in sorted(result.files.items()):
        if key not in ("json", "markdown"):
            click.echo(f"  {key}: {path}")
