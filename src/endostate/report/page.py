"""A self-contained HTML page (and its Markdown summary) from sections and blocks.

A page is a list of :class:`Section`; each holds blocks, which are HTML
fragments made here: :func:`paragraph`, :func:`bullets`, :func:`table`,
:func:`figure` (a PNG embedded as base64, so the page needs no other file and
opens offline). :func:`render` wraps them with a title, a table of contents and
inline CSS; :func:`markdown_table` is the summary.md counterpart of
:func:`table`. No I/O here except :func:`write_page` (atomic, via
:mod:`endostate.io`).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import pandas as pd

from endostate.io import write_text


class Section(NamedTuple):
    """One section of a page: an anchor id, a heading, and HTML blocks."""

    anchor: str
    title: str
    blocks: tuple


def section(anchor: str, title: str, *blocks: str) -> Section:
    return Section(anchor=anchor, title=title, blocks=tuple(blocks))


def esc(text: object) -> str:
    return html.escape(str(text), quote=True)


_MD_SPECIAL = set("\\`*_{}[]()#+-.!|~<>&")


def md_escape(text: object) -> str:
    """Text for Markdown as literal characters: every Markdown punctuation mark
    backslash-escaped, ``< > &`` as HTML entities (no raw HTML, links or code
    spans reach a Markdown viewer), line breaks as spaces."""
    out = []
    for ch in " ".join(str(text).splitlines()):
        if ch in "<>&":
            out.append(html.escape(ch))
        elif ch in _MD_SPECIAL:
            out.append("\\" + ch)
        else:
            out.append(ch)
    return "".join(out)


def paragraph(text: str, raw: bool = False, cls: str | None = None) -> str:
    """A paragraph; ``raw`` keeps HTML markup in ``text`` (default: escaped)."""
    body = text if raw else esc(text)
    attr = f' class="{esc(cls)}"' if cls else ""
    return f"<p{attr}>{body}</p>"


def bullets(items: Sequence[str], raw: bool = False, cls: str | None = None) -> str:
    attr = f' class="{esc(cls)}"' if cls else ""
    lis = "".join(f"<li>{item if raw else esc(item)}</li>" for item in items)
    return f"<ul{attr}>{lis}</ul>"


def _fmt(value: object, digits: int) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            return "" if np.isnan(value) else str(value)
        return f"{value:.{digits}g}"
    return str(value)


def table(df: pd.DataFrame, digits: int = 4, caption: str | None = None) -> str:
    """An HTML table of a DataFrame (numbers to ``digits`` significant digits, NaN blank)."""
    head = "".join(f"<th>{esc(c)}</th>" for c in df.columns)
    rows = []
    for rec in df.itertuples(index=False):
        rows.append("<tr>" + "".join(f"<td>{esc(_fmt(v, digits))}</td>" for v in rec) + "</tr>")
    cap = f"<caption>{esc(caption)}</caption>" if caption else ""
    return (f'<div class="tablewrap"><table>{cap}<thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table></div>")


def markdown_table(df: pd.DataFrame, digits: int = 4) -> str:
    """The same table as GitHub Markdown (text cells through :func:`md_escape`)."""
    cols = [md_escape(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(" --- " for _ in cols) + "|"]

    def cell(v):
        text = _fmt(v, digits)
        return md_escape(text) if isinstance(v, str) else text.replace("|", "\\|")

    for rec in df.itertuples(index=False):
        lines.append("| " + " | ".join(cell(v) for v in rec) + " |")
    return "\n".join(lines)


def figure(png: bytes, alt: str, caption: str | None = None) -> str:
    """An embedded PNG figure (base64 data URI) with an optional caption."""
    data = base64.b64encode(png).decode("ascii")
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    return (f'<figure><img alt="{esc(alt)}" src="data:image/png;base64,{data}"/>'
            f"{cap}</figure>")


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;
margin:2em auto;padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.7em;margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;
margin-top:2em}p.sub{color:#555;margin-top:0}nav ol{columns:2}
figure{margin:1em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.9em;color:#444}
.tablewrap{overflow-x:auto}table{border-collapse:collapse;font-size:.85em;margin:.6em 0}
th,td{border:1px solid #ddd;padding:.2em .5em;text-align:right}th{background:#f4f4f4}
td:first-child,th:first-child{text-align:left}caption{text-align:left;font-weight:600;
padding:.3em 0}
ul.flags li{margin:.3em 0}.warn{color:#a40000}.ok{color:#1a6b1a}
.intro{background:#f7f7fb;border-left:4px solid #88a;padding:.5em 1em}
footer{margin-top:3em;font-size:.8em;color:#666}
"""


def render(title: str, subtitle: str, sections: Sequence[Section], footer: str = "") -> str:
    """The whole page as one HTML string (inline CSS, embedded figures, no external asset)."""
    toc = "".join(f'<li><a href="#{esc(s.anchor)}">{esc(s.title)}</a></li>' for s in sections)
    body = "".join(f'<section id="{esc(s.anchor)}"><h2>{esc(s.title)}</h2>'
                   f"{''.join(s.blocks)}</section>" for s in sections)
    foot = f"<footer>{esc(footer)}</footer>" if footer else ""
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"/>'
            f'<meta name="viewport" content="width=device-width, initial-scale=1"/>'
            f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>"
            f"<h1>{esc(title)}</h1><p class=\"sub\">{esc(subtitle)}</p>"
            f"<nav><ol>{toc}</ol></nav>{body}{foot}</body></html>\n")


def write_page(text: str, path: str | Path) -> Path:
    """Write a page (or any text) atomically."""
    return write_text(text, path)
