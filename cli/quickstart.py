"""``langocc quickstart``: synth -> ingest -> extract-features -> fit-reducer -> pretrain -> train -> evaluate,
resumable."""
from __future__ import annotations

from pathlib import Path

import click

from langocc.pipeline.quickstart import QuickstartOptions, run_quickstart


@click.command("quickstart")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for every stage's outputs (rerun to resume).")
@click.option("--tiny", is_flag=True, help="2 scenes x 4 keyframes and the tiny config (CI, about 2 minutes).")
@click.option("--init", "init", type=click.Choice(["lidar-carving", "none"]), default="lidar-carving",
              show_default=True, help="lidar-carving: a LiDAR space-carving pretrain stage, then the rendering-only "
              "training from its weights (LiDAR at training time only); none: train from random weights with the "
              "rendering loss alone (docs/training.md).")
@click.option("--full", is_flag=True, help="Train the Full model (teacher dim) instead of the Reduced one.")
@click.option("--reducer-dim", default=128, show_default=True, type=int, help="L' of the reducer.")
@click.option("--device", default="cpu", show_default=True, help="Device of the teacher and evaluation (cpu, cuda).")
@click.option("--seed", default=0, show_default=True, type=int, help="World seed.")
@click.option("--tau", default=0.3, show_default=True, type=float,
              help="Density threshold of the evaluation (the benchmark's val choice for the cpu preset's recipe).")
def command(out, tiny, init, full, reducer_dim, device, seed, tau) -> None:
    """Run the whole pipeline on the synthetic world and print the results table."""
    opts = QuickstartOptions(out=out, tiny=tiny, init=init, reduced=not full,
                             reducer_dim=reducer_dim, device=device, seed=seed, tau=tau)
    report = run_quickstart(opts, echo=click.echo)
    click.echo("")
    click.echo(report.results_md.read_text())
    total = sum(report.seconds.values())
    click.echo(f"stages run: {', '.join(report.ran) or 'none'} ({total:.0f} s); skipped: {', '.join(report.skipped) or 'none'}")
    click.echo(f"results: {report.eval_json}, {report.results_md}; pictures: {report.out / 'eval' / 'pictures'}")
