"""``langocc synth``: write a deterministic synthetic world in the nuScenes on-disk format."""
from __future__ import annotations

import time
from pathlib import Path

import click


@click.command("synth")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataroot folder to create (must not exist, be empty, or hold this same world).")
@click.option("--scenes", default=6, show_default=True, type=int, help="Number of scenes.")
@click.option("--frames", default=20, show_default=True, type=int, help="Keyframes per scene (2 Hz).")
@click.option("--seed", default=0, show_default=True, type=int, help="World seed (same seed -> same bytes).")
@click.option("--image-scale", default=0.25, show_default=True, type=float,
              help="Camera images are 1600x900 times this scale.")
@click.option("--val-scenes", default=-1.0, show_default="round(scenes/3)", type=float,
              help="Validation scenes: a count, or a fraction in (0, 1). They follow the training scenes.")
@click.option("--test-scenes", default=0, show_default=True, type=int,
              help="Test scenes: the last scenes, after the validation scenes (0 = none).")
@click.option("--version", "version", default="v1.0-synth", show_default=True,
              help="Table folder to write, v1.0-<name> (what `langocc ingest --version` reads).")
@click.option("--version-name", "version_name", default=None, hidden=True, help="Deprecated: --version v1.0-<name>.")
@click.option("--workers", default=2, show_default=True, type=int,
              help="Processes rendering scenes in parallel (does not change the output).")
def command(out: Path, scenes: int, frames: int, seed: int, image_scale: float, val_scenes: float,
            test_scenes: int, version: str, version_name: str | None, workers: int) -> None:
    """Render a procedural driving world: nuScenes tables, camera JPEGs, LiDAR, lidarseg, Occ3D gts/,
    a POP-3D retrieval benchmark and synthetic instance images (see docs/synthetic-world.md)."""
    from langocc.pipeline.synth import SynthConfig, generate_dataroot

    if version_name is None:
        version_name = version[len("v1.0-"):] if version.startswith("v1.0-") else ""
        if not version_name:
            raise click.BadParameter(f"expected v1.0-<name>, e.g. v1.0-synth, got {version!r}", param_hint="--version")
    cfg = SynthConfig(scenes=scenes, frames=frames, seed=seed, image_scale=image_scale, val_scenes=val_scenes,
                      test_scenes=test_scenes, version_name=version_name, workers=workers)
    try:
        cfg.validate()
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    t0 = time.perf_counter()
    summary = generate_dataroot(cfg, out, progress=True)
    if summary.already_complete:
        click.echo(f"{out} already holds this world (seed {seed}, {scenes} scenes x {frames} frames); nothing to do.")
    else:
        dt = time.perf_counter() - t0
        click.echo(f"wrote {summary.n_scenes} scenes, {summary.n_samples} samples, {summary.n_images} images "
                   f"to {out} ({cfg.version}) in {dt:.1f} s")
    test = f"; test scenes: {', '.join(summary.test_scenes)}" if summary.test_scenes else ""
    click.echo(f"train scenes: {', '.join(summary.train_scenes)}; val scenes: {', '.join(summary.val_scenes) or '-'}"
               f"{test}")
    click.echo(f"preview: {summary.preview}")
