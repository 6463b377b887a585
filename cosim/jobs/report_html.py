"""The reports' HTML: a self-contained page from the markdown they write, and its checks.

:func:`to_html` renders the small markdown the reports use (headings, paragraphs, bullet lists,
tables, images inlined as base64, `code` and **bold**): every table sits in a box that scrolls
sideways rather than widening the page, numeric columns are right-aligned, and an interval
``est [lo, hi]`` puts its interval on a second line in small type, so a method x power grid of
seven powers fits a laptop's window. :func:`html_problems` checks a page without a browser
(every row as wide as its header, every image inlined, each table's estimated width within
the page); :mod:`cosim.jobs.report_browser` checks it in a real headless browser.
"""

from __future__ import annotations

import base64
import html
import re
from html.parser import HTMLParser
from pathlib import Path

__all__ = ["to_html", "html_problems", "PAGE_WIDTH_PX"]

PAGE_WIDTH_PX = 1200  # the body's max-width
_CHAR_PX = 7.0  # average width of a character at the tables' 13 px
_CELL_PAD_PX = 14  # a cell's horizontal padding and border
_CI = re.compile(r"^(\S+) (\[[^\]]+\])$")

STYLE = (
    "body{font-family:system-ui,sans-serif;font-size:15px;line-height:1.4;max-width:"
    f"{PAGE_WIDTH_PX}px;margin:2em auto;padding:0 1em;color:#222}}"
    "h1{font-size:1.6em}h2{font-size:1.3em;border-bottom:1px solid #ddd;margin-top:1.6em}"
    "h3{font-size:1.1em;margin-bottom:.3em}"
    ".tw{overflow-x:auto;margin:.5em 0 1em}"
    "table{border-collapse:collapse;font-size:13px}"
    "td,th{border:1px solid #ccc;padding:3px 6px;vertical-align:top}"
    "th{background:#f4f4f4;text-align:center}td.n{text-align:right;white-space:nowrap}"
    "tr:nth-child(even) td{background:#fafafa}"
    ".ci{color:#666;font-size:11px}"
    "code{background:#f2f2f2;padding:0 3px;border-radius:3px}"
    "img{max-width:100%;height:auto}"
)


def _inline(text: str) -> str:
    out = html.escape(text, quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", out)


def _cell(text: str, tag: str, numeric: bool) -> str:
    bold = len(text) > 4 and text.startswith("**") and text.endswith("**")
    text = text[2:-2] if bold else text
    ci = _CI.match(text) if tag == "td" else None
    body = (f"{_inline(ci.group(1))}<br><span class=\"ci\">{_inline(ci.group(2))}</span>" if ci
            else _inline(text))
    body = f"<b>{body}</b>" if bold else body
    cls = ' class="n"' if numeric and tag == "td" else ""
    return f"<{tag}{cls}>{body}</{tag}>"


def _split_row(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def to_html(markdown: str, root: Path, title: str = "uav-cosim report") -> str:
    """A self-contained HTML page of ``markdown``; images ``![alt](path)`` are read from
    ``root / path`` and inlined."""
    out: list[str] = []
    table: list[list[str]] | None = None
    items: list[str] | None = None
    for line in [*markdown.splitlines(), ""]:
        if line.startswith("|"):
            table = (table or []) + [_split_row(line)]
            continue
        if table is not None:
            out.append(_table(table))
            table = None
        if line.startswith("- "):
            items = (items or []) + [line[2:]]
            continue
        if items is not None:
            out.append("<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in items) + "</ul>")
            items = None
        img = re.fullmatch(r"!\[(.*)\]\((.*)\)", line)
        if img:
            data = base64.b64encode((root / img.group(2)).read_bytes()).decode()
            out.append(f'<img alt="{html.escape(img.group(1))}" '
                       f'src="data:image/png;base64,{data}">')
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level}>{_inline(line.lstrip('#').strip())}</h{level}>")
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
    return (f"<!doctype html><html><head><meta charset='utf-8'>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head>"
            f"<body>{''.join(out)}</body></html>\n")


def _table(rows: list[list[str]]) -> str:
    header, rest = rows[0], rows[1:]
    align = None
    if rest and all(set(c) <= set("-: ") and c for c in rest[0]):
        align, rest = rest[0], rest[1:]
    numeric = [bool(align) and i < len(align) and align[i].endswith(":")
               for i in range(len(header))]
    lines = ["<tr>" + "".join(_cell(c, "th", False) for c in header) + "</tr>"]
    lines += ["<tr>" + "".join(_cell(c, "td", numeric[i] if i < len(numeric) else False)
                               for i, c in enumerate(r)) + "</tr>" for r in rest]
    return '<div class="tw"><table>' + "".join(lines) + "</table></div>"


# ---------------------------------------------------------------------------- checks
class _Tables(HTMLParser):
    """Every table of a page as rows of cells, each cell its lines of text (split at <br>)."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[list[list[list[str]]]] = []
        self.images: list[str] = []
        self._row: list[list[str]] | None = None
        self._cell: list[str] | None = None
        self._heads = 0

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.tables.append([])
        elif tag == "tr" and self.tables:
            self._row = []
            self.tables[-1].append(self._row)
        elif tag in ("td", "th") and self._row is not None:
            self._cell = [""]
            self._row.append(self._cell)
        elif tag == "br" and self._cell is not None:
            self._cell.append("")
        elif tag == "img":
            self.images.append(dict(attrs).get("src") or "")

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._cell = None
        elif tag == "tr":
            self._row = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[-1] += data


def estimated_width_px(table: list[list[list[str]]]) -> float:
    """A table's width as a browser lays it out at best: each column as wide as its widest
    unbreakable line (a header breaks at spaces, a number does not)."""
    widths: dict[int, float] = {}
    for r, row in enumerate(table):
        for i, cell in enumerate(row):
            words = [w for line in cell for w in (line.split() if r == 0 else [line])]
            need = max((len(w) for w in words), default=0) * _CHAR_PX + _CELL_PAD_PX
            widths[i] = max(widths.get(i, 0.0), need)
    return sum(widths.values())


def html_problems(page: str, width_px: float = PAGE_WIDTH_PX) -> list[str]:
    """What is wrong with a report page, without a browser: a table whose rows differ in
    their number of cells, a table estimated wider than ``width_px``, an image not inlined."""
    parser = _Tables()
    parser.feed(page)
    problems = []
    for t, table in enumerate(parser.tables):
        counts = {len(r) for r in table}
        if len(counts) > 1:
            problems.append(f"table {t}: rows of {sorted(counts)} cells")
        width = estimated_width_px(table)
        if width > width_px:
            head = " | ".join("".join(c) for c in table[0])[:80] if table else ""
            problems.append(f"table {t} ({head}): about {width:.0f} px wide, over {width_px} px")
    problems += [f"image {i}: not inlined ({src[:40]})" for i, src in enumerate(parser.images)
                 if not src.startswith("data:image/png;base64,")]
    return problems
