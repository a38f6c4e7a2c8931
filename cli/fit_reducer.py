"""``langocc fit-reducer``: the paper's feature-subspace reducer U (L -> L') from a cache's vocabulary."""
from __future__ import annotations

import click


@click.command("fit-reducer")
@click.option("--cache", "cache_dir", required=True, type=click.Path(file_okay=False, exists=True),
              help="An un-reduced feature cache (written by `langocc extract-features`).")
@click.option("--dim", default=128, show_default=True, type=int, help="Reduced dimension L'.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Reducer file to write (R.pt).")
@click.option("--epochs", default=250, show_default=True, type=int, help="Maximum full-batch Adam epochs.")
@click.option("--lr", default=1e-3, show_default=True, type=float, help="Adam learning rate.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the N(0, 0.1) initialisation.")
@click.option("--stop-rule", default="authors", show_default=True, type=click.Choice(["authors", "best"]),
              help="Early stop: authors (31 epochs in a row with |d loss| < 1e-4) | best (30 epochs without a 1e-6 "
                   "improvement, cosine clamped).")
def command(cache_dir, dim, out, epochs, lr, seed, stop_rule) -> None:
    """Fit U on the vocabulary text embeddings (t' = normalize(tU), t^ = normalize(t'U^T), mean arccos loss)."""
    from langocc.pipeline.fit_reducer import FitReducerConfig, run_fit_reducer

    r = run_fit_reducer(FitReducerConfig(cache_dir=cache_dir, out=out, dim=dim, epochs=epochs, lr=lr, seed=seed,
                                          stop_rule=stop_rule))
    click.echo(f"reducer {r.reducer.reducer_id}: L={r.reducer.L} -> L'={r.reducer.dim}, {r.epochs} epochs "
               f"({r.stop_reason}) in {r.seconds:.2f} s; vocabulary reconstruction cosine mean {r.vocab_cosine_mean:.4f}"
               f" (min {r.vocab_cosine_min:.4f}) -> {r.path}")
