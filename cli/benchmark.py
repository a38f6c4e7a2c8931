"""``langocc benchmark``: the pre-registered benchmark (docs/benchmark.md), resumable: val comparison, selection,
then the test runs."""
from __future__ import annotations

from pathlib import Path

import click

from langocc.pipeline.benchmark import STAGES, BenchmarkOptions, run_benchmark
from langocc.pipeline.benchmark_ablations import run_ablations


@click.command("benchmark")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for every stage's outputs (rerun to resume).")
@click.option("--small", is_flag=True, help="The 15-minute version: fewer scenes, steps, seeds and variants.")
@click.option("--tiny", is_flag=True, help="Tiny presets and a 3-scene world (tests, a few minutes).")
@click.option("--stage", "stage", type=click.Choice(STAGES + ("ablations",)), default="all", show_default=True,
              help="val: stop after the val comparison wrote DIR/selection.json; test: the test runs (refused "
              "without DIR/selection.json); all: both; ablations: the paper's ablations on the chosen recipe, on "
              "val (after the selection; writes DIR/ablations.md).")
@click.option("--device", default="cpu", show_default=True, help="Device of the teacher and evaluation (cpu, cuda).")
def command(out, small, tiny, stage, device) -> None:
    """Run the benchmark of docs/benchmark.md and print its results tables."""
    if small and tiny:
        raise click.UsageError("--small and --tiny are two sizes: give one")
    opts = BenchmarkOptions(out=out, small=small, tiny=tiny, device=device)
    if stage == "ablations":
        report = run_ablations(opts, echo=click.echo)
    else:
        report = run_benchmark(opts, stage=stage, echo=click.echo)
    click.echo("")
    table = report.results_md if report.results_md else out / "selection.md"
    if table.is_file():
        click.echo(table.read_text())
    total = sum(report.seconds.values())
    click.echo(f"stages run: {len(report.ran)} ({total:.0f} s); skipped: {len(report.skipped)}")
    click.echo(f"selection: {report.selection}" + (f"; results: {report.results_md}" if report.results_md else ""))
