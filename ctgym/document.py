"""A report as a list of blocks (headings, paragraphs, tables, figures, bullet lists), rendered
once as Markdown and once as a self-contained HTML page (figures embedded as PNG data URIs).

Text in blocks is the Markdown the report has always written; the only inline markup it uses
is backticks for code, which the HTML renders as ``<code>``.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Bullets", "Figure", "Heading", "Paragraph", "Table", "to_html", "to_markdown"]


@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Figure:
    """A PNG at ``path``, relative to the folder the document is written to."""

    alt: str
    path: str


@dataclass(frozen=True)
class Bullets:
    items: tuple[str, ...]


Block = Heading | Paragraph | Table | Figure | Bullets


def to_markdown(blocks: list[Block]) -> str:
    """The blocks as Markdown, one blank line between blocks."""
    return "\n\n".join(_markdown(b) for b in blocks) + "\n"


def _markdown(block: Block) -> str:
    if isinstance(block, Heading):
        return f"{'#' * block.level} {block.text}"
    if isinstance(block, Paragraph):
        return block.text
    if isinstance(block, Table):
        lines = ["| " + " | ".join(block.header) + " |", "|---" * len(block.header) + "|"]
        return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in block.rows])
    if isinstance(block, Figure):
        return f"![{block.alt}]({block.path})"
    return "\n".join(f"- {item}" for item in block.items)


_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1200px; margin: 1.5em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
tr:nth-child(even) td { background: #fafafa; }
code { font-size: 0.95em; background: #f4f4f4; padding: 0 0.2em; white-space: nowrap; }
figure { margin: 1em 0; }
figure img { max-width: 100%; }
figcaption { font-size: 0.85em; color: #555; }
"""


def to_html(blocks: list[Block], folder: Path, title: str) -> str:
    """The blocks as one HTML page; each figure's PNG (read from ``folder / figure.path``) is
    embedded as a ``data:image/png;base64`` URI, so the page needs no other file."""
    body = "\n".join(_html(b, Path(folder)) for b in blocks)
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{html.escape(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n"
    )


def _inline(text: str) -> str:
    """Escaped text with the Markdown code spans (backticks) as ``<code>``."""
    parts = text.split("`")
    if len(parts) % 2 == 0:  # an unmatched backtick stays literal
        parts[-2:] = ["`".join(parts[-2:])]
    return "".join(
        f"<code>{html.escape(p)}</code>" if i % 2 else html.escape(p) for i, p in enumerate(parts) if i % 2 or p
    )


def _html(block: Block, folder: Path) -> str:
    if isinstance(block, Heading):
        return f"<h{block.level}>{_inline(block.text)}</h{block.level}>"
    if isinstance(block, Paragraph):
        return f"<p>{_inline(block.text)}</p>"
    if isinstance(block, Table):
        head = "".join(f"<th>{_inline(c)}</th>" for c in block.header)
        rows = "\n".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in block.rows)
        return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{rows}\n</tbody>\n</table>"
    if isinstance(block, Figure):
        data = base64.b64encode((folder / block.path).read_bytes()).decode("ascii")
        alt = html.escape(block.alt)
        return f'<figure><img alt="{alt}" src="data:image/png;base64,{data}"><figcaption>{alt}</figcaption></figure>'
    return "<ul>\n" + "\n".join(f"<li>{_inline(item)}</li>" for item in block.items) + "\n</ul>"
