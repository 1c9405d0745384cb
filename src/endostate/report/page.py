"""Self-contained HTML pages and their Markdown summaries, rendered by Jinja2 templates.

A page is a list of :class:`Section`: an anchor, a heading, the name of the
section's template (in the package folder ``endostate/report/templates/``) and
its data (a mapping; the template reads its keys as variables). The data hold
numbers, strings, :class:`Table` and :class:`Figure` values; the templates hold
all the prose. :func:`render_page` renders every section and wraps them in
``page.html.j2`` (title, table of contents, inline CSS, figures embedded as
base64 PNG: the page needs no other file and opens offline).
:func:`render_markdown` renders a Markdown template (a ``summary.md``).

Escaping, by default rather than by remembering a filter:

- HTML templates autoescape every value (``< > & " '`` become entities);
- Markdown templates pass every value through :func:`md_escape` (Markdown
  punctuation backslash-escaped, ``< > &`` as entities, line breaks as spaces),
  except numbers and :class:`MarkdownText` (what :func:`markdown_table` and the
  number filters return);
- both use ``StrictUndefined``: a name a template reads and its data lack is an
  error, never an empty string.

Filters for templates: ``fmt`` (a number to 4 significant digits, NaN blank),
``num(spec)`` (a number through ``format``), ``pct`` (a fraction as "12.3 %",
"n/a" when not finite), ``md`` (:func:`md_escape`), ``mdtable``
(:func:`markdown_table`). Macros (``macros.html.j2``): ``table``, ``figure``,
``bullets``. No I/O here except :func:`write_page` (atomic, via
:mod:`endostate.io`).
"""

from __future__ import annotations

import base64
import html
import numbers
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import jinja2
import numpy as np
import pandas as pd
from markupsafe import Markup

from endostate.io import write_text

#: The package holding the templates (package data: ``templates/**/*.j2``).
TEMPLATE_PACKAGE = "endostate.report"


class MarkdownText(str):
    """Text that is already Markdown or holds no markup (formatted numbers, tables
    made by :func:`markdown_table`): Markdown templates show it as it is. HTML
    templates still escape it."""


class Table(NamedTuple):
    """A table for a template: a DataFrame, shown with ``digits`` significant digits
    (NaN blank), and an optional caption."""

    frame: pd.DataFrame
    caption: str | None = None
    digits: int = 4

    @property
    def header(self) -> list[str]:
        return [str(c) for c in self.frame.columns]

    def cells(self) -> list[list[str]]:
        """Every row's cells as text (:func:`fmt`)."""
        return [[fmt(v, self.digits) for v in rec]
                for rec in self.frame.itertuples(index=False)]


class Figure(NamedTuple):
    """An embedded figure: PNG bytes, the alt text and an optional caption."""

    png: bytes
    alt: str
    caption: str | None = None

    @property
    def data_uri(self) -> str:
        return "data:image/png;base64," + base64.b64encode(self.png).decode("ascii")


class Section(NamedTuple):
    """One section of a page: anchor id, heading, template name (relative to the
    templates folder) and the data the template reads."""

    anchor: str
    title: str
    template: str
    data: Mapping[str, Any]


def fmt(value: object, digits: int = 4) -> str:
    """A table cell: bools yes/no, integers as they are, floats to ``digits``
    significant digits (NaN blank, infinities as inf), anything else as str."""
    if isinstance(value, (bool, np.bool_)):
        return MarkdownText("yes" if value else "no")
    if isinstance(value, (int, np.integer)):
        return MarkdownText(str(int(value)))
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            return MarkdownText("" if np.isnan(value) else str(value))
        return MarkdownText(f"{value:.{digits}g}")
    return str(value)


def pct(x: float) -> str:
    """A fraction as a percentage with one decimal ("12.3 %"), "n/a" if not finite."""
    return MarkdownText("n/a" if not np.isfinite(x) else f"{100 * x:.1f} %")


def num(x: float, spec: str) -> str:
    """A number through ``format(x, spec)`` (e.g. ``{{ x|num('.3f') }}``)."""
    return MarkdownText(format(x, spec))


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
    return MarkdownText("".join(out))


def markdown_table(df: pd.DataFrame | Table, digits: int = 4) -> str:
    """A table as GitHub Markdown (text cells through :func:`md_escape`)."""
    if isinstance(df, Table):
        df, digits = df.frame, df.digits
    cols = [md_escape(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(" --- " for _ in cols) + "|"]

    def cell(v):
        text = fmt(v, digits)
        return md_escape(text) if isinstance(v, str) else text.replace("|", "\\|")

    for rec in df.itertuples(index=False):
        lines.append("| " + " | ".join(cell(v) for v in rec) + " |")
    return MarkdownText("\n".join(lines))


def _md_finalize(value: object) -> object:
    """Every ``{{ value }}`` of a Markdown template: numbers and MarkdownText as they
    are, anything else escaped."""
    if isinstance(value, MarkdownText):
        return value
    if isinstance(value, (numbers.Number, np.number)) and not isinstance(value, (bool, np.bool_)):
        return str(value)
    return md_escape(value)


def _environment(markdown: bool) -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.PackageLoader(TEMPLATE_PACKAGE, "templates"),
        autoescape=False if markdown else jinja2.select_autoescape(
            enabled_extensions=("html.j2", "html"), default_for_string=True, default=True),
        undefined=jinja2.StrictUndefined, finalize=_md_finalize if markdown else None,
        trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    env.filters.update(fmt=fmt, pct=pct, num=num, md=md_escape, mdtable=markdown_table)
    return env


#: The two template environments (HTML: autoescape; Markdown: md_escape by default).
HTML = _environment(markdown=False)
MARKDOWN = _environment(markdown=True)


def render_section(section: Section) -> Markup:
    """A section's body (its template rendered with its data), as safe HTML."""
    return Markup(HTML.get_template(section.template).render(**section.data))


def render_page(title: str, subtitle: str, sections: Sequence[Section], footer: str = "") -> str:
    """The whole page as one HTML string (inline CSS, embedded figures, no external asset)."""
    bodies = [(s, render_section(s)) for s in sections]
    return HTML.get_template("page.html.j2").render(title=title, subtitle=subtitle,
                                                    sections=bodies, footer=footer)


def render_markdown(template: str, **data: Any) -> str:
    """A Markdown template rendered with ``data`` (values escaped unless Markdown),
    ending in exactly one line break."""
    return MARKDOWN.get_template(template).render(**data).rstrip("\n") + "\n"


def write_page(text: str, path: str | Path) -> Path:
    """Write a page (or any text) atomically."""
    return write_text(text, path)
