"""docs/config.md, generated from the config dataclasses of :mod:`langocc.config`.

Every field of :class:`langocc.config.ExperimentConfig` and of the sections under it is listed with its type, its
default and its docstring: the string literal written right after the field in ``langocc/config.py``, read with
:mod:`ast` (dataclass fields keep no docstrings at run time). A second table lists the values the presets
(``langocc/configs/*.yaml``) set where they differ from the defaults.

    python -m langocc.pipeline.config_doc --out docs/config.md     # write the page
    python -m langocc.pipeline.config_doc --check                  # exit 1 when docs/config.md is stale
"""
from __future__ import annotations

import argparse
import ast
import inspect
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

ROOT_CLASS = "ExperimentConfig"
DEFAULT_OUT = Path("docs/config.md")
PRESETS = ("paper", "cpu", "tiny", "cpu-lidar-pretrain", "tiny-lidar-pretrain")

__all__ = ["FieldDoc", "SectionDoc", "generate", "main", "parse_config_source", "preset_values", "render_markdown"]


@dataclass(frozen=True)
class FieldDoc:
    """One config field as written in the source: ``key`` is its dotted path in a YAML file."""

    key: str
    type: str
    default: str
    doc: str


@dataclass(frozen=True)
class SectionDoc:
    """One dataclass reached from the root config: ``key`` is its YAML path ('' for the top level)."""

    key: str
    class_name: str
    doc: str
    fields: tuple[FieldDoc, ...]


def _clean(text: str) -> str:
    """A docstring as one line (indentation and line breaks collapsed)."""
    return " ".join(inspect.cleandoc(text).split())


def _yaml_literal(node: ast.expr, source: str) -> str:
    """A default value written as YAML would hold it (``true``, ``null``, ``[1, 2]``)."""
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool):
            return "true" if node.value else "false"
        if node.value is None:
            return "null"
        if isinstance(node.value, str):
            return node.value
    if isinstance(node, (ast.Tuple, ast.List)):
        return "[" + ", ".join(_yaml_literal(e, source) for e in node.elts) + "]"
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "field":
        for kw in node.keywords:
            if kw.arg == "default_factory":
                name = getattr(kw.value, "id", None)
                return {"list": "[]", "dict": "{}", "tuple": "[]"}.get(name, f"{ast.unparse(kw.value)}()")
            if kw.arg == "default":
                return _yaml_literal(kw.value, source)
    return ast.get_source_segment(source, node) or ast.unparse(node)


def _is_dataclass(node: ast.ClassDef) -> bool:
    for dec in node.decorator_list:
        target = dec.func if isinstance(dec, ast.Call) else dec
        if getattr(target, "id", None) == "dataclass" or getattr(target, "attr", None) == "dataclass":
            return True
    return False


def _class_fields(node: ast.ClassDef, source: str) -> list[tuple[str, str, Optional[ast.expr], str]]:
    """(name, annotation, default node, docstring) of every annotated field of a class body, in order."""
    out = []
    body = node.body
    for i, stmt in enumerate(body):
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        if "ClassVar" in ast.unparse(stmt.annotation):
            continue
        doc = ""
        nxt = body[i + 1] if i + 1 < len(body) else None
        if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            doc = _clean(nxt.value.value)
        out.append((stmt.target.id, ast.unparse(stmt.annotation), stmt.value, doc))
    return out


def parse_config_source(source: str, root: str = ROOT_CLASS) -> list[SectionDoc]:
    """Every section reachable from dataclass ``root`` of ``source``, depth first, fields in source order.

    A field whose annotation names another dataclass of the module is a nested section (``data.augment``), not a
    row of its parent.
    """
    tree = ast.parse(source)
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef) and _is_dataclass(n)}
    if root not in classes:
        raise ValueError(f"no dataclass {root!r} in the config source")
    sections: list[SectionDoc] = []

    def visit(class_name: str, key: str) -> None:
        node = classes[class_name]
        rows, nested = [], []
        for name, annotation, default, doc in _class_fields(node, source):
            path = f"{key}.{name}" if key else name
            if annotation in classes:
                nested.append((annotation, path))
                continue
            value = "(required)" if default is None else _yaml_literal(default, source)
            rows.append(FieldDoc(path, annotation, value, doc))
        sections.append(SectionDoc(key, class_name, _clean(ast.get_docstring(node) or ""), tuple(rows)))
        for child, path in nested:
            visit(child, path)

    visit(root, "")
    return sections


def _flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        path = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, path))
        else:
            out[path] = v
    return out


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    return str(value)


def preset_values(names: tuple[str, ...] = PRESETS) -> dict[str, dict[str, str]]:
    """For each preset, every resolved field as ``key -> YAML value`` (after ``inherit``); ``""``: the defaults."""
    from langocc.config import ExperimentConfig, config_to_dict, load_config

    def resolved(cfg: ExperimentConfig) -> dict[str, str]:
        return {k: _yaml_value(v) for k, v in _flatten(config_to_dict(cfg)).items()}

    out = {name: resolved(load_config(name)) for name in names}
    out[""] = resolved(ExperimentConfig())
    return out


def _rst_to_markdown(text: str) -> str:
    """Sphinx markup of the docstrings as Markdown: ``x`` -> `x`, :role:`~a.b.c` -> `c`, :role:`a.b` -> `a.b`."""
    text = re.sub(r":[a-z]+:`~([^`]+)`", lambda m: f"`{m.group(1).rsplit('.', 1)[-1]}`", text)
    text = re.sub(r":[a-z]+:`([^`]+)`", r"`\1`", text)
    return re.sub(r"``([^`]+)``", r"`\1`", text)


def _cell(text: str) -> str:
    return _rst_to_markdown(text).replace("|", "\\|") if text else ""


HEADER = """# Configuration reference

<!-- generated by `python -m langocc.pipeline.config_doc --out docs/config.md` from langocc/config.py;
     do not edit by hand (tests/test_config_doc.py fails when this page is stale) -->

The training configuration (`langocc train --config`, `langocc.config.load_config`) is one YAML file whose
sections are the dataclasses of `langocc/config.py`. A file may start with `inherit: <preset or path>` and set
any subset of fields; `--set key=value` overrides one field on the command line (the value parsed as YAML,
e.g. `--set grid.shape=[80,80,16]`). Unknown keys and wrong types are a one-line `ConfigError` naming the key.
The presets `paper`, `cpu` and `tiny`, and the LiDAR-assisted pretrain presets `cpu-lidar-pretrain` and
`tiny-lidar-pretrain`, live in `langocc/configs/`; the last table lists what they set.
"""


def section_lines(sec: SectionDoc) -> list[str]:
    """A section's heading, its class docstring and one table row per field."""
    lines = [f"## `{sec.key}`" if sec.key else "## top level", ""]
    if sec.doc:
        lines += [f"`{sec.class_name}`: {_rst_to_markdown(sec.doc)}", ""]
    if sec.fields:
        lines += ["| field | type | default | description |", "|---|---|---|---|"]
        lines += [f"| `{f.key}` | `{_cell(f.type)}` | `{_cell(f.default)}` | {_cell(f.doc)} |" for f in sec.fields]
        lines.append("")
    return lines


def preset_lines(sections: list[SectionDoc], presets: dict[str, dict[str, str]]) -> list[str]:
    """One row per field that some preset sets to another value than the default (``presets[""]``)."""
    defaults = presets[""]
    names = [n for n in presets if n]
    written = {f.key: f.default for sec in sections for f in sec.fields}
    changed = [k for k in written if any(presets[n].get(k) != defaults.get(k) for n in names)]
    lines = ["## Presets", "", "Values the presets set where they differ from the defaults above (`-`: the default).",
             "", "| field | default | " + " | ".join(f"`{n}`" for n in names) + " |",
             "|---|---|" + "---|" * len(names)]
    for k in changed:
        cells = [f"`{_cell(presets[n][k])}`" if presets[n].get(k) != defaults.get(k) else "-" for n in names]
        lines.append(f"| `{k}` | `{_cell(written[k])}` | " + " | ".join(cells) + " |")
    return lines + [""]


def render_markdown(sections: list[SectionDoc], presets: Optional[dict[str, dict[str, str]]] = None) -> str:
    """The page: one table per section, then (with ``presets``) what each preset changes."""
    lines = HEADER.splitlines() + [""]
    for sec in sections:
        lines += section_lines(sec)
    if presets:
        lines += preset_lines(sections, presets)
    return "\n".join(lines)


def generate() -> str:
    """docs/config.md as it should be for the current langocc/config.py and presets."""
    import langocc.config

    source = Path(langocc.config.__file__).read_text()
    return render_markdown(parse_config_source(source), preset_values())


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m langocc.pipeline.config_doc", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="page to write or check (default docs/config.md)")
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 when the page differs")
    args = ap.parse_args(argv)
    text = generate()
    if args.check:
        current = args.out.read_text() if args.out.is_file() else None
        if current != text:
            print(f"{args.out} is stale: run python -m langocc.pipeline.config_doc --out {args.out}", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
