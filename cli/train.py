"""``langocc train``: stream the feature cache into the rendering-supervised LangOcc model."""
from __future__ import annotations

from pathlib import Path

import click
import yaml

from langocc.config import load_config
from langocc.errors import ConfigError


def parse_overrides(pairs: tuple[str, ...]) -> dict:
    """``("train.lr=1e-3", "grid.shape=[80,80,8]")`` -> nested dict; values are parsed as YAML scalars/lists."""
    out: dict = {}
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"--set {pair!r}: expected key=value, e.g. train.lr=1e-3")
        key, raw = pair.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ConfigError(f"--set {pair!r}: empty key")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            raise ConfigError(f"--set {pair!r}: value is not valid YAML") from None
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {pair!r}: {p} is set both as a value and as a section")
        node[parts[-1]] = value
    return out


FLAG_FIELDS = {"device": ("train", "device"), "seed": ("train", "seed"), "workers": ("data", "workers"),
               "tensorboard": ("train", "tensorboard")}
"""``langocc train`` options that set a config field (applied after ``--set``): option -> (section, key)."""


def _merge_flags(overrides: dict, **flags) -> dict:
    """``overrides`` with every flag given (not None) set at its :data:`FLAG_FIELDS` key."""
    for name, value in flags.items():
        if value is not None:
            section, key = FLAG_FIELDS[name]
            node = overrides.setdefault(section, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {section}=...: {section} is a section (--{name} sets {section}.{key})")
            node[key] = value
    return overrides


@click.command("train")
@click.option("--cache", "cache_dir", required=True, type=click.Path(file_okay=False),
              help="Feature cache folder (written by `langocc extract-features`).")
@click.option("--config", "config", default=None,
              help="Preset (cpu, paper, tiny) or a YAML file; default with --resume: RUN_DIR/config.yaml.")
@click.option("--out", "run_dir", required=True, type=click.Path(file_okay=False),
              help="Run folder: checkpoints/, checkpoint.pt, metrics.jsonl, loss.png, config.yaml.")
@click.option("--reducer", "reducer_path", default=None, type=click.Path(dir_okay=False),
              help="Reducer (.pt from `langocc fit-reducer`): train in the reduced space L' (full-L cache).")
@click.option("--resume", is_flag=True, help="Continue from RUN_DIR/checkpoints/last.pt (same losses as uninterrupted).")
@click.option("--overwrite", is_flag=True,
              help="RUN_DIR already holds a run: delete its checkpoints, metrics and config and start again.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config field, e.g. --set train.max_steps=200 --set grid.shape=[80,80,8] (repeatable).")
@click.option("--device", default=None, help="torch device: auto, cpu, cuda, cuda:1 (train.device; default: the config's).")
@click.option("--seed", default=None, type=int, help="Seed of weights, sample order and rays (train.seed).")
@click.option("--workers", default=None, type=int,
              help="Processes that build the training samples, 0 = in the loop (data.workers).")
@click.option("--no-tensorboard", is_flag=True, help="Write no TensorBoard event files (train.tensorboard=false).")
def command(cache_dir, config, run_dir, reducer_path, resume, overwrite, overrides, device, seed, workers,
            no_tensorboard) -> None:
    """Train LangOcc by volume-rendering the teacher features of the cache (torchrun for several processes)."""
    from langocc.pipeline.train.run import train_from_cache

    if resume and overwrite:
        raise click.UsageError("--resume continues the run in RUN_DIR and --overwrite deletes it: pass one")
    if config is None:
        saved = Path(run_dir) / "config.yaml"
        if not (resume and saved.is_file()):
            raise click.UsageError("--config is required (unless --resume finds RUN_DIR/config.yaml)")
        config = str(saved)
    cfg = load_config(config, _merge_flags(parse_overrides(overrides), device=device, seed=seed, workers=workers,
                                           tensorboard=False if no_tensorboard else None))
    result = train_from_cache(cfg, Path(cache_dir), Path(run_dir), reducer_path=reducer_path, resume=resume,
                              overwrite=overwrite, progress=True)
    if result.checkpoint is not None:
        click.echo(f"{result.steps} steps ({result.stopped_by}), last loss {result.last_loss:.4f}: "
                   f"{result.checkpoint}, {result.metrics_path}, {Path(run_dir) / 'loss.png'}")
