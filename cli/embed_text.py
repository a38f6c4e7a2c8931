"""``langocc embed-text``: embed free text with the text encoder of a cache's (or a named) teacher."""
from __future__ import annotations

import os

import click
import numpy as np


@click.command("embed-text")
@click.argument("texts", nargs=-1, required=True)
@click.option("--cache", "cache_dir", default=None, type=click.Path(file_okay=False, exists=True),
              help="Embed into this cache's space (its teacher, reduced if the cache is).")
@click.option("--teacher", default=None, type=click.Choice(["oracle", "maskclip"]),
              help="Embed with a teacher instead of a cache's.")
@click.option("--checkpoint", default=None, help="maskclip: local CLIP weights.")
@click.option("--no-templates", is_flag=True, help="Embed the texts verbatim (no prompt templates).")
@click.option("--out", default=None, type=click.Path(dir_okay=False), help="Write the (Q, L) float32 array (.npy).")
def command(texts, cache_dir, teacher, checkpoint, no_templates, out) -> None:
    """Print (or save) L2-normalised embeddings of TEXTS, templates averaged."""
    from langocc.pipeline.teachers import build_teacher
    from langocc.pipeline.text_embed import embed_texts

    if (cache_dir is None) == (teacher is None):
        raise click.UsageError("give exactly one of --cache DIR or --teacher NAME")
    t = None
    if teacher is not None:
        options = {"checkpoint": checkpoint} if teacher == "maskclip" else {}
        t = build_teacher(teacher, **options)
    emb = embed_texts(list(texts), cache_dir=cache_dir, teacher=t, templates=not no_templates)
    if out:
        tmp = f"{out}.tmp-{os.getpid()}.npy"
        np.save(tmp, emb)
        os.replace(tmp, out)
        click.echo(f"{emb.shape[0]} x {emb.shape[1]} embeddings -> {out}")
        return
    np.set_printoptions(precision=4, suppress=True, linewidth=120)
    for text, e in zip(texts, emb):
        click.echo(f"{text!r}: L={e.shape[0]} [{', '.join(f'{v:.4f}' for v in e[:8])}, ...]")
    if len(texts) > 1:
        sim = emb @ emb.T
        click.echo("cosine similarity:")
        for text, row in zip(texts, sim):
            click.echo(f"  {text[:30]:30s} " + " ".join(f"{v:6.3f}" for v in row))
