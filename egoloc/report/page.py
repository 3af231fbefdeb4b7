"""An HTML report page (:class:`ReportPage`): a headline, warnings, rows of figures, galleries
of thumbnails, tables and links, self-contained (styles inline, images by relative path) and
written atomically."""

from __future__ import annotations

import html
import os
from dataclasses import dataclass, field
from pathlib import Path

from egoloc.utils.io import atomic_write

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;background:#f4f5f7;
color:#1d2330}
main{max-width:1180px;margin:0 auto;padding:24px}
h1{font-size:26px;margin:0 0 12px}
h2{font-size:18px;margin:28px 0 10px}
.headline{background:#fff;border-left:6px solid #2f7d4f;padding:16px 20px;font-size:21px;
line-height:1.45;border-radius:6px;box-shadow:0 1px 3px #0002}
.headline.failed{border-left-color:#b3261e}
.sub{color:#505a6b;font-size:15px;margin-top:6px}
.warn{background:#fff6d6;border:1px solid #e6c65c;border-radius:6px;padding:10px 14px;
margin:12px 0;font-size:15px}
.row{display:flex;flex-wrap:wrap;gap:16px}
figure{margin:0;background:#fff;border-radius:6px;padding:8px;box-shadow:0 1px 3px #0002}
figure img{display:block;max-width:100%;height:auto}
figcaption{font-size:13px;color:#505a6b;margin-top:6px}
.big{flex:1 1 520px}
.gallery figure{flex:0 1 260px}
table{border-collapse:collapse;background:#fff;box-shadow:0 1px 3px #0002;border-radius:6px;
font-size:14px}
td,th{padding:6px 12px;border-bottom:1px solid #e3e6eb;text-align:left;vertical-align:top}
th{background:#eef0f4}
a{color:#1f5fbf}
"""


@dataclass
class ReportPage:
    """An HTML report page; images are referred to by paths relative to the page.

    Attributes:
        title: the page title.
        headline: the answer in one or two sentences (plain text).
        subline: a smaller line under it (plain text).
        failed: draw the headline as a failure.
        warnings: plain-text notes shown in yellow boxes.
        figures: rows of ``(image path, caption)`` shown large, side by side.
        galleries: ``(heading, [(image path, caption), ...])`` grids of thumbnails.
        tables: ``(heading, [(name, value), ...])`` tables.
        links: ``(href, text)`` links to the other files of the report.
    """

    title: str
    headline: str
    subline: str = ""
    failed: bool = False
    warnings: list[str] = field(default_factory=list)
    figures: list[list[tuple[str, str]]] = field(default_factory=list)
    galleries: list[tuple[str, list[tuple[str, str]]]] = field(default_factory=list)
    tables: list[tuple[str, list[tuple[str, str]]]] = field(default_factory=list)
    links: list[tuple[str, str]] = field(default_factory=list)

    def to_html(self) -> str:
        """The page as a self-contained HTML document (styles inline, images by path)."""
        e = html.escape

        def fig(src: str, caption: str, cls: str = "") -> str:
            klass = f' class="{cls}"' if cls else ""
            return (
                f'<figure{klass}><img src="{e(src)}" alt="{e(caption)}">'
                f"<figcaption>{e(caption)}</figcaption></figure>"
            )

        out = [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<title>{e(self.title)}</title><style>{_CSS}</style></head><body><main>",
            f"<h1>{e(self.title)}</h1>",
            f'<div class="headline{" failed" if self.failed else ""}">{e(self.headline)}'
            + (f'<div class="sub">{e(self.subline)}</div>' if self.subline else "")
            + "</div>",
        ]
        out += [f'<div class="warn">{e(w)}</div>' for w in self.warnings]
        for row in self.figures:
            out.append('<div class="row" style="margin-top:16px">')
            out += [fig(src, cap, "big") for src, cap in row]
            out.append("</div>")
        for heading, items in self.galleries:
            out.append(f'<h2>{e(heading)}</h2><div class="row gallery">')
            out += [fig(src, cap) for src, cap in items]
            out.append("</div>")
        for heading, rows in self.tables:
            out.append(f"<h2>{e(heading)}</h2><table>")
            out += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in rows]
            out.append("</table>")
        if self.links:
            out.append("<h2>Files</h2><ul>")
            out += [f'<li><a href="{e(href)}">{e(text)}</a></li>' for href, text in self.links]
            out.append("</ul>")
        out.append("</main></body></html>")
        return "\n".join(out) + "\n"

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write the page atomically; returns ``path``."""
        with atomic_write(path) as f:
            f.write(self.to_html())
        return Path(path)
