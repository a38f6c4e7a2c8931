"""``langocc extract-features``: MCAP scenes -> the Arrow feature cache (teacher maps, images, rays, text)."""
from __future__ import annotations

import click
import yaml
from tqdm import tqdm

from langocc.pipeline.records import CAMERA_NAMES


def parse_hw(value: str | None, what: str) -> tuple[int, int] | None:
    """'256x704' -> (256, 704)."""
    if value is None:
        return None
    try:
        h, w = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{what} must look like HxW (e.g. 256x704), got {value!r}") from None
    return h, w


@click.command("extract-features")
@click.option("--mcap", "mcap_dir", required=True, type=click.Path(file_okay=False, exists=True),
              help="Folder written by `langocc ingest`.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Cache folder to write.")
@click.option("--teacher", default="oracle", show_default=True, type=click.Choice(["oracle", "maskclip"]),
              help="oracle: synthetic worlds only; maskclip: CLIP ViT-B/16 MaskCLIP (needs --checkpoint).")
@click.option("--checkpoint", default=None, help="maskclip: local CLIP weights (e.g. ViT-B-16.pt) or open_clip tag.")
@click.option("--random-weights", is_flag=True, help="maskclip without weights (tests/benchmarks only).")
@click.option("--teacher-size", default=None, help="Teacher input HxW (maskclip default 416x736; oracle: original).")
@click.option("--stride", type=int, default=None, help="oracle: input pixels per map cell (default: image width // 50).")
@click.option("--confusion-rate", type=float, default=None, help="oracle: rate of confusions between close classes.")
@click.option("--teacher-option", "teacher_option", multiple=True, metavar="KEY=VALUE",
              help="Any other teacher config option (YAML value), repeatable.")
@click.option("--device", default=None, help="torch device of the teacher (cpu, cuda).")
@click.option("--image-size", default="256x704", show_default=True, help="Cached image HxW (the model input).")
@click.option("--reducer", default=None, type=click.Path(dir_okay=False, exists=True),
              help="Reducer from `langocc fit-reducer`: write an L'-dim cache.")
@click.option("--vocabulary", default=None, type=click.Path(dir_okay=False, exists=True),
              help="Vocabulary YAML (default: the paper's).")
@click.option("--num-shards", default=1, show_default=True, type=click.IntRange(min=1),
              help="Split the scenes across machines.")
@click.option("--shard-index", default=0, show_default=True, type=click.IntRange(min=0),
              help="This machine's share (0-based).")
@click.option("--batch-size", default=6, show_default=True, type=click.IntRange(min=1),
              help="Images per teacher forward.")
@click.option("--min-depth", default=1.0, show_default=True, type=float, help="Rays: minimum camera depth (m).")
@click.option("--jpeg-quality", default=90, show_default=True, type=int, help="Quality of the cached JPEGs.")
def command(mcap_dir, out_dir, teacher, checkpoint, random_weights, teacher_size, stride, confusion_rate,
            teacher_option, device, image_size, reducer, vocabulary, num_shards, shard_index, batch_size, min_depth,
            jpeg_quality) -> None:
    """Run a dense teacher over every camera image and write the feature cache (resumable, shardable; one run per
    share of the scenes writes into a folder at a time)."""
    from langocc.pipeline.extract_features import STAGE, ExtractConfig
    from langocc.pipeline.locks import share_lock

    options: dict = {}
    for item in teacher_option:
        if "=" not in item:
            raise click.BadParameter(f"--teacher-option wants KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        options[key.strip()] = yaml.safe_load(value)
    if teacher == "maskclip":
        if checkpoint is None and not random_weights:
            raise click.UsageError("--teacher maskclip needs --checkpoint (or --random-weights for tests)")
        options["checkpoint"] = checkpoint
    elif checkpoint is not None or random_weights:
        raise click.UsageError("--checkpoint / --random-weights apply to --teacher maskclip only")
    if teacher_size is not None:
        options["input_size"] = parse_hw(teacher_size, "--teacher-size")
    if stride is not None:
        options["stride"] = stride
    if confusion_rate is not None:
        options["confusion_rate"] = confusion_rate
    if device is not None:
        options["device"] = device
    cfg = ExtractConfig(mcap_dir=mcap_dir, out_dir=out_dir, teacher=teacher, teacher_options=options,
                        image_size=parse_hw(image_size, "--image-size"), reducer=reducer, vocabulary=vocabulary,
                        num_shards=num_shards, shard_index=shard_index, batch_size=batch_size, min_depth=min_depth,
                        jpeg_quality=jpeg_quality)
    with share_lock(out_dir, STAGE, num_shards, shard_index):  # refused at once, before the teacher is built
        _extract(cfg)


def _extract(cfg) -> None:
    from langocc.pipeline.extract_features import FeatureExtraction
    from langocc.pipeline.mcap_reader import open_scene

    paths = {}
    stage = FeatureExtraction(cfg)
    for p in stage.scene_paths:
        paths[p.rsplit("/", 1)[-1].rsplit(".", 1)[0]] = p
    todo, done = stage.todo()
    total = 0
    for name in todo:
        with open_scene(paths[name]) as scene:
            total += scene.info.n_keyframes * len(CAMERA_NAMES)
    with tqdm(total=total, unit="img", desc=f"extract-features ({stage.teacher.name})", disable=None) as bar:
        stage.on_images = bar.update
        report = stage.run()
    rate = report.images / report.seconds if report.seconds > 0 else 0.0
    click.echo(f"{len(report.written)} scene(s) written, {len(report.skipped)} already done; {report.images} images, "
               f"{rate:.1f} images/s")
    if report.manifest:
        click.echo(f"cache complete: {report.manifest}")
    else:
        click.echo("other shards still missing: manifest.json is written by the run that completes the last scene")
