"""reports/index.html: one self-contained page (no network, no server, no script).

Images are inlined as base64 PNG data URIs and the style sheet is inline, so the file can be
mailed or opened from a disk. The tables are the report's Markdown (reports/results.md and
reports/ablations.md) converted by `markdown_html`, which knows the subset the report writes:
headings, paragraphs, pipe tables, bullet lists, `code`, **bold** and images.
"""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from typing import Callable

CSS = """
body { font: 14px/1.45 system-ui, -apple-system, 'Segoe UI', sans-serif; margin: 0; color: #1d1d1f; background: #fafafa; }
header { background: #202830; color: #fff; padding: 14px 24px; }
header h1 { margin: 0; font-size: 22px; }
header p { margin: 4px 0 0; color: #c8d0d8; }
nav { padding: 8px 24px; background: #e9edf1; }
nav a { margin-right: 16px; color: #234; }
main { padding: 8px 24px 40px; max-width: 1500px; }
section { margin-top: 18px; }
h1 { font-size: 20px; } h2 { font-size: 17px; margin-top: 22px; } h3 { font-size: 15px; }
table { border-collapse: collapse; margin: 8px 0; background: #fff; }
th, td { border: 1px solid #ccd; padding: 3px 7px; text-align: left; vertical-align: top; }
th { background: #eef1f4; }
code { background: #eef1f4; padding: 0 3px; border-radius: 3px; font-size: 12px; }
img { max-width: 100%; height: auto; }
figure { margin: 10px 0; }
figcaption { color: #555; font-size: 13px; }
.strip { display: grid; grid-template-columns: repeat(auto-fill, minmax(360px, 1fr)); gap: 6px; padding-bottom: 4px; }
.cell { min-width: 0; background: #fff; border: 1px solid #ccd; padding: 4px; font-size: 13px; overflow-wrap: anywhere; }
.cell img { display: block; width: 100%; height: auto; }
.wide { overflow-x: auto; max-width: 100%; }
.inside { color: #17803a; } .outside { color: #a86400; } .unknown { color: #777; }
.stop { color: #fff; background: #c0262d; padding: 0 4px; border-radius: 3px; font-weight: bold; }
.note { color: #555; }
"""


def data_uri(png: bytes) -> str:
    """A base64 `data:image/png` URI of PNG bytes."""
    if not png.startswith(b"\x89PNG\r\n\x1a\n"):
        raise ValueError("not PNG bytes")
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def img_tag(uri: str, alt: str, width: int | None = None) -> str:
    w = f' width="{int(width)}"' if width else ""
    return f'<img src="{html.escape(uri, quote=True)}" alt="{html.escape(alt, quote=True)}"{w}>'


def _inline(text: str, image: Callable[[str], str | None]) -> str:
    """Escape a line of Markdown text and render its images, `code` and **bold**."""
    out, pos = [], 0
    for m in re.finditer(r"!\[([^\]]*)\]\(([^)\s]+)\)|`([^`]+)`", text):
        out.append(_emphasis(html.escape(text[pos:m.start()], quote=False)))
        if m.group(3) is not None:
            out.append(f"<code>{html.escape(m.group(3), quote=False)}</code>")
        else:
            uri = image(m.group(2))
            out.append(img_tag(uri, m.group(1)) if uri else
                       f'<span class="note">[{html.escape(m.group(1))}: {html.escape(m.group(2))} not found]</span>')
        pos = m.end()
    out.append(_emphasis(html.escape(text[pos:], quote=False)))
    return "".join(out)


def _emphasis(escaped: str) -> str:
    return re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", escaped)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def markdown_html(md: str, image: Callable[[str], str | None] = lambda src: None, level_offset: int = 0) -> str:
    """HTML of the report's Markdown. image(src) gives the data URI of an image reference, or
    None (the reference is then shown as text); level_offset shifts heading levels down."""
    lines = md.splitlines()
    out, para, i = [], [], 0

    def flush():
        if para:
            out.append("<p>" + _inline(" ".join(para), image) + "</p>")
            para.clear()

    while i < len(lines):
        line = lines[i]
        s = line.strip()
        if not s:
            flush()
            i += 1
        elif m := re.match(r"(#{1,6})\s+(.*)", s):
            flush()
            n = min(6, len(m.group(1)) + level_offset)
            out.append(f"<h{n}>{_inline(m.group(2), image)}</h{n}>")
            i += 1
        elif s.startswith("|") and i + 1 < len(lines) and re.fullmatch(r"\|?[\s:|-]+\|?", lines[i + 1].strip()):
            flush()
            head = _cells(s)
            rows = []
            i += 2
            while i < len(lines) and lines[i].strip().startswith("|"):
                rows.append(_cells(lines[i]))
                i += 1
            out.append('<div class="wide"><table><thead><tr>' + "".join(f"<th>{_inline(c, image)}</th>" for c in head)
                       + "</tr></thead><tbody>" + "".join(
                           "<tr>" + "".join(f"<td>{_inline(c, image)}</td>" for c in r) + "</tr>" for r in rows)
                       + "</tbody></table></div>")
        elif s.startswith("- "):
            flush()
            items = []
            while i < len(lines) and lines[i].strip().startswith("- "):
                items.append(f"<li>{_inline(lines[i].strip()[2:], image)}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
        else:
            para.append(s)
            i += 1
    flush()
    return "\n".join(out)


@dataclass
class StripCell:
    """One frame of an event strip: the drawn frame (PNG) and what the monitor said."""

    png: bytes
    frame: int
    s_before_onset: float
    status: str                  # inside | outside | unknown
    distance_px: float | None
    stop: bool
    reason: str = ""
    peak: float = 0.0            # the heatmap's peak probability


@dataclass
class Strip:
    """An event's frames before its onset."""

    title: str
    cells: list = field(default_factory=list)
    note: str = ""


def strip_html(strip: Strip, width: int | None = None) -> str:
    """An event strip: its frames in a grid of columns at least 360 px wide, wrapping onto new
    rows, so the page never scrolls sideways (each image fills its column)."""
    cells = []
    for c in strip.cells:
        verdict = c.status if c.distance_px is None else f"{c.status}, {c.distance_px:.0f} px"
        stop = ' <span class="stop">STOP</span>' if c.stop else ""
        why = f'<br><span class="note">{html.escape(c.reason)}</span>' if c.reason else ""
        cells.append(f'<div class="cell">{img_tag(data_uri(c.png), f"frame {c.frame}", width)}'
                     f"frame {c.frame}, {c.s_before_onset:.2f} s before onset, peak {c.peak:.3f}<br>"
                     f'monitor: <span class="{html.escape(c.status)}">{html.escape(verdict)}</span>{stop}{why}</div>')
    note = f'<p class="note">{html.escape(strip.note)}</p>' if strip.note else ""
    return f"<h3>{html.escape(strip.title)}</h3>{note}<div class=\"strip\">{''.join(cells)}</div>"


def page(title: str, subtitle: str, sections: list[tuple[str, str, str]]) -> str:
    """The whole page: sections are (anchor id, heading, body HTML)."""
    nav = "".join(f'<a href="#{html.escape(a)}">{html.escape(h)}</a>' for a, h, _ in sections)
    body = "".join(f'<section id="{html.escape(a)}"><h1>{html.escape(h)}</h1>{b}</section>' for a, h, b in sections)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
            f"<header><h1>{html.escape(title)}</h1><p>{html.escape(subtitle)}</p></header>"
            f"<nav>{nav}</nav><main>{body}</main></body></html>\n")
