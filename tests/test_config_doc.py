"""docs/config.md is generated from langocc/config.py (pipeline/config_doc.py) and must not go stale."""
import dataclasses
from pathlib import Path

from langocc.config import ExperimentConfig
from langocc.pipeline.config_doc import generate, main, parse_config_source

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "config.md"

SOURCE = '''
from dataclasses import dataclass, field
from typing import Optional


@dataclass
class Inner:
    """The inner section."""

    flag: bool = False
    """Turns it on."""
    pair: tuple[int, int] = (1, 2)


@dataclass
class Root:
    """The root."""

    name: str = "x"
    """Its name
    over two lines."""
    budget: Optional[float] = None
    items: list[str] = field(default_factory=list)
    """A list."""
    inner: Inner = field(default_factory=Inner)
    """Nested."""
'''


def test_parser_reads_field_docstrings_types_defaults_and_nested_sections():
    sections = parse_config_source(SOURCE, root="Root")
    assert [s.key for s in sections] == ["", "inner"]
    top, inner = sections
    assert top.doc == "The root."
    assert [(f.key, f.type, f.default, f.doc) for f in top.fields] == [
        ("name", "str", "x", "Its name over two lines."),
        ("budget", "Optional[float]", "null", ""),
        ("items", "list[str]", "[]", "A list."),
    ]
    assert [(f.key, f.default, f.doc) for f in inner.fields] == [
        ("inner.flag", "false", "Turns it on."),
        ("inner.pair", "[1, 2]", ""),
    ]


def test_every_config_field_is_listed():
    sections = parse_config_source((ROOT / "langocc" / "config.py").read_text())
    listed = {f.key for s in sections for f in s.fields}

    def keys(cls, prefix=""):
        for f in dataclasses.fields(cls):
            path = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(f.type) or (isinstance(f.type, str) and f.type.endswith("Config")):
                yield from keys(getattr(cls(), f.name).__class__, path + ".")
            else:
                yield path

    assert set(keys(ExperimentConfig)) == listed


def test_docs_config_md_is_up_to_date():
    assert PAGE.is_file(), "run: python -m langocc.pipeline.config_doc --out docs/config.md"
    assert PAGE.read_text() == generate(), "docs/config.md is stale: python -m langocc.pipeline.config_doc --out docs/config.md"


def test_check_flag(tmp_path, capsys):
    stale = tmp_path / "config.md"
    stale.write_text("old\n")
    assert main(["--check", "--out", str(stale)]) == 1
    assert main(["--out", str(stale)]) == 0
    assert main(["--check", "--out", str(stale)]) == 0
