"""The HTML report: one self-contained file (figures inlined as base64 PNG, no script, no CDN), works offline."""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundmap.atomic import atomic_write_text

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1200px;color:#222;
padding:0 1em}
h1{font-size:1.6em;margin-bottom:.2em} h2{font-size:1.25em;border-bottom:1px solid #ddd;padding-bottom:.2em;
margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.92em} td,th{border:1px solid #ddd;padding:.25em .6em;
text-align:left} th{background:#f4f4f4} td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1em 0} figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.88em;color:#555} .warn{color:#8a4b00} .muted{color:#777;font-size:.88em}
"""


@dataclass
class Figure:
    id: str
    png: bytes
    caption: str


@dataclass
class Section:
    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[tuple[Sequence[str], Sequence[Sequence[Any]]]] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f'<td class="num">{v:.4g}</td>'
    if isinstance(v, int):
        return f'<td class="num">{v}</td>'
    return f"<td>{html.escape(str(v))}</td>"


def render(title: str, sections: Sequence[Section], meta: Mapping[str, Any] | None = None) -> str:
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if meta:
        out.append(
            '<p class="muted">'
            + " &middot; ".join(f"{html.escape(str(k))}: {html.escape(str(v))}" for k, v in meta.items())
            + "</p>"
        )
    for s in sections:
        out.append(f"<section><h2>{html.escape(s.title)}</h2>")
        out.extend(f"<p>{p}</p>" for p in s.paragraphs)  # paragraphs are trusted, pre-escaped HTML
        for header, rows in s.tables:
            out.append("<table><tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>")
            out.extend("<tr>" + "".join(_cell(v) for v in row) + "</tr>" for row in rows)
            out.append("</table>")
        for f in s.figures:
            b64 = base64.b64encode(f.png).decode("ascii")
            out.append(
                f'<figure id="{html.escape(f.id)}"><img alt="{html.escape(f.caption)}" '
                f'data-figure="{html.escape(f.id)}" src="data:image/png;base64,{b64}">'
                f"<figcaption>{html.escape(f.caption)}</figcaption></figure>"
            )
        out.append("</section>")
    out.append("</body></html>")
    return "\n".join(out)


def write_report(path: Path, title: str, sections: Sequence[Section], meta: Mapping[str, Any] | None = None) -> None:
    atomic_write_text(Path(path), render(title, sections, meta))
