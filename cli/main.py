"""The ``langocc`` console script: one click group, one module per command.

Only commands that work are registered here (add one import line per command module).
"""
from __future__ import annotations

import errno
import importlib
import logging
import os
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
    "benchmark",
]


FILE_ERRORS = {errno.EACCES: "permission denied", errno.EPERM: "permission denied",
               errno.EROFS: "read-only file system", errno.ENOSPC: "no space left on device"}
"""OSError numbers of a file or folder that cannot be written (or read): one line, exit 2, no traceback."""


def file_error_line(exc: OSError) -> str:
    """``error: PATH: REASON (folder FOLDER)``; FOLDER is the nearest existing folder on PATH's way up (for an
    ``--out`` that cannot be created, the folder that would hold it)."""
    reason = FILE_ERRORS[exc.errno]
    if exc.filename is None:
        return f"error: {reason}: {exc}"
    path = os.fsdecode(exc.filename)
    folder = os.path.abspath(path)
    while not os.path.isdir(folder) and os.path.dirname(folder) != folder:
        folder = os.path.dirname(folder)
    return f"error: {path}: {reason} (folder {folder})"


class _Group(click.Group):
    """Reports project data errors, and files or folders that cannot be written (read-only ``--out``, full disk),
    as one line on stderr with exit code 2, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except LangOccError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
        except OSError as exc:
            if exc.errno not in FILE_ERRORS:
                raise
            click.echo(file_error_line(exc), err=True)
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
