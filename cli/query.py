"""``langocc query``: similarity of every voxel of a keyframe to any text (PNG + Foxglove MCAP)."""
from __future__ import annotations

import click

from langocc.pipeline.records import CAMERA_NAMES


@click.command("query")
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, exists=True), help="A training checkpoint.")
@click.option("--cache", "cache_dir", required=True, type=click.Path(file_okay=False, exists=True), help="Feature cache holding the sample.")
@click.option("--sample", "sample_token", required=True, help="Sample (keyframe) token.")
@click.option("--tau", default=0.1, show_default=True, type=float, help="Voxels with density below tau are free (not drawn).")
@click.option("--camera", default="CAM_FRONT", show_default=True, type=click.Choice(CAMERA_NAMES),
              help="Camera of the perspective picture.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--reducer", default=None, type=click.Path(dir_okay=False, exists=True),
              help="Reducer of a reduced cache (default: the copy in the cache folder).")
@click.option("--no-mcap", is_flag=True, help="Skip the Foxglove MCAP.")
@click.option("--out", "out_dir", default="query_out", show_default=True, type=click.Path(file_okay=False))
@click.argument("texts", nargs=-1, required=True)
def command(checkpoint, cache_dir, sample_token, tau, camera, device, reducer, no_mcap, out_dir, texts) -> None:
    """Write the similarity of every voxel to each TEXT (e.g. "a metal pole") as BEV and camera PNGs and an MCAP."""
    for i, text in enumerate(texts, 1):
        if not text.strip():
            raise click.BadParameter(f"text {i} of {len(texts)} is empty; give what to look for, e.g. \"a metal pole\"",
                                     param_hint="TEXTS")
    from langocc.pipeline.query import run_query

    res = run_query(checkpoint, cache_dir, sample_token, list(texts), out_dir, tau=tau, device=device, camera=camera,
                    write_mcap=not no_mcap, reducer=reducer)
    occupied = res.density >= tau
    for text, sim in res.similarity.items():
        vals = sim[occupied]
        top = f"max {vals.max():.3f}, mean {vals.mean():.3f}" if vals.size else "no occupied voxel"
        click.echo(f'"{text}": cosine similarity over {int(occupied.sum())} occupied voxels: {top}')
    click.echo(f"sample {res.sample_token} ({res.scene_name}); wrote:")
    for key, path in sorted(res.files.items()):
        click.echo(f"  {key}: {path}")
