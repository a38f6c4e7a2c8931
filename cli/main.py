"""The ``langocc`` console script: one click group, one module per command.

Only commands that work are registered here (add one import line per command module).
"""
from __future__ import annotations

import importlib
import logging
import sys

import click

from langocc.errors import LangOccError

# Each module defines a click command called ``command``.
COMMAND_MODULES = [
    "synth",
    "ingest",
    "extract_features",
    "fit_reducer",
    "embed_text",
    "train",
    "evaluate",
    "query",
    "quickstart",
]


class _Group(click.Group):
    """Reports project data errors as one line on stderr with exit code 2, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except LangOccError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", is_flag=True, help="Log debug messages.")
@click.version_option(package_name="langocc")
def cli(verbose: bool) -> None:
    """LangOcc: open-vocabulary occupancy from cameras, trained by volume rendering."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


for _name in COMMAND_MODULES:
    cli.add_command(importlib.import_module(f"langocc.cli.{_name}").command)


if __name__ == "__main__":  # pragma: no cover
    cli()
