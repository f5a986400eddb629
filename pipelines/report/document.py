"""The report as a document: sections of blocks (paragraphs, tables, images, code), rendered
twice, as one self-contained HTML page and as its Markdown twin, plus the number formats both
print. Knows nothing of runs or scores."""
from __future__ import annotations

import base64
import html
import math
import re
from dataclasses import dataclass, field
from typing import Any, Sequence

REPORT_HTML = "report.html"
REPORT_MD = "report.md"
REPORT_FILES = "report_files"
NOT_RECORDED = "not recorded"


def fmt_score(x: Any) -> str:
    """A score in [0, 1] as the report prints it: 3 decimals (``0.734``); None/NaN -> ``not recorded``."""
    if x is None:
        return NOT_RECORDED
    x = float(x)
    return NOT_RECORDED if math.isnan(x) else f"{x:.3f}"


def fmt_seconds(s: float) -> str:
    """``12.3 s``, ``4 min 05 s``, ``2 h 03 min 04 s``."""
    s = float(s)
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m} min {sec:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min {sec:02d} s"


@dataclass
class Image:
    """A PNG (bytes) with a file name (used by the Markdown twin and the HTML's links) and a
    caption. ``full_size``: the HTML shows it at its own pixel size (one image pixel per CSS
    pixel, scrolled sideways when wider than the page) and a click opens the full-size file
    ``REPORT_FILES/NAME`` (camera frames such as the pose overlays, whose pixels matter)."""
    name: str
    png: bytes
    caption: str
    full_size: bool = False


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    caption: str = ""


@dataclass
class Section:
    """A titled list of blocks: str (a paragraph), Table, Image, ("code", text[, language]) or
    ("details", summary, text)."""
    title: str
    blocks: list[Any] = field(default_factory=list)

    def add(self, *blocks: Any) -> "Section":
        self.blocks.extend(blocks)
        return self


_NUMBER = re.compile(r"^[-+]?[0-9][0-9,]*(\.[0-9]+)?$")


def numeric_columns(table: Table) -> list[bool]:
    """Per column: True when every cell that is not empty or a "not ..." note is a number (such
    columns are right-aligned); the first column is the row label and always left-aligned."""
    out = []
    for j in range(len(table.header)):
        cells = [r[j] for r in table.rows if j < len(r) and r[j] and not r[j].startswith("not ")]
        out.append(j > 0 and bool(cells) and all(_NUMBER.match(c) for c in cells))
    return out


def not_available(reason: str) -> str:
    return f"not available: {reason}"


_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{border-bottom:2px solid #ccc;padding-bottom:.2em}h2{border-bottom:1px solid #ddd;margin-top:2em}
table{border-collapse:collapse;margin:.6em 0 1.2em 0;font-size:.92em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left}th{background:#f2f2f2}
.num{text-align:right}caption{caption-side:top;text-align:left;font-weight:bold;
padding:.2em 0}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:.9em;color:#555}
figure.full{overflow-x:auto}figure.full img{max-width:none;image-rendering:pixelated}
pre{background:#f7f7f7;border:1px solid #ddd;padding:.6em;overflow-x:auto;font-size:.85em}
.na{color:#a33;font-style:italic}details summary{cursor:pointer;font-weight:bold}
"""


def slug(text: str) -> str:
    """``text`` as lower-case words joined by ``-`` (anchors and image file names)."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def render_html(title: str, sections: Sequence[Section], files_dir: str = REPORT_FILES) -> str:
    """The self-contained HTML page (inline CSS, images as data: URIs); a ``full_size`` image is
    shown 1:1 and links to its file ``files_dir/NAME`` (written by the caller, as for the
    Markdown twin)."""
    e = html.escape
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           f"<title>{e(title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>", f"<h1>{e(title)}</h1>"]
    out.append("<nav><ul>" + "".join(f'<li><a href="#{slug(s.title)}">{e(s.title)}</a></li>' for s in sections)
               + "</ul></nav>")
    for s in sections:
        out.append(f'<h2 id="{slug(s.title)}">{e(s.title)}</h2>')
        for b in s.blocks:
            if isinstance(b, str):
                cls = ' class="na"' if b.startswith("not available:") else ""
                out.append(f"<p{cls}>{e(b)}</p>")
            elif isinstance(b, Table):
                rows = ["<table>"]
                if b.caption:
                    rows.append(f"<caption>{e(b.caption)}</caption>")
                num = [' class="num"' if n else "" for n in numeric_columns(b)]
                rows.append("<thead><tr>" + "".join(f"<th{a}>{e(h)}</th>" for h, a in zip(b.header, num))
                            + "</tr></thead><tbody>")
                rows += ["<tr>" + "".join(f"<td{a}>{e(c)}</td>" for c, a in zip(r, num)) + "</tr>" for r in b.rows]
                rows.append("</tbody></table>")
                out.append("\n".join(rows))
            elif isinstance(b, Image):
                data = base64.b64encode(b.png).decode("ascii")
                img = f'<img alt="{e(b.caption)}" src="data:image/png;base64,{data}">'
                if b.full_size:
                    out.append(f'<figure class="full"><a href="{e(files_dir)}/{e(b.name)}">{img}</a>'
                               f"<figcaption>{e(b.caption)} (full size: click the image)</figcaption></figure>")
                else:
                    out.append(f"<figure>{img}<figcaption>{e(b.caption)}</figcaption></figure>")
            elif b[0] == "code":
                out.append(f"<pre><code>{e(b[1])}</code></pre>")
            elif b[0] == "details":
                out.append(f"<details><summary>{e(b[1])}</summary><pre><code>{e(b[2])}</code></pre></details>")
            else:
                raise TypeError(f"unknown block {b!r}")
    out += ["</body>", "</html>", ""]
    return "\n".join(out)


def _md_cell(text: str) -> str:
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def _fence(text: str) -> str:
    """A code fence longer than any run of backticks in ``text``."""
    longest = max((len(m) for m in re.findall(r"`+", text)), default=0)
    return "`" * max(3, longest + 1)


def render_markdown(title: str, sections: Sequence[Section], files_dir: str = REPORT_FILES) -> str:
    """The Markdown twin; images are linked as ``files_dir/NAME`` (written by the caller)."""
    out = [f"# {title}", ""]
    for s in sections:
        out += [f"## {s.title}", ""]
        for b in s.blocks:
            if isinstance(b, str):
                out += [f"*{b}*" if b.startswith("not available:") else b, ""]
            elif isinstance(b, Table):
                if b.caption:
                    out += [f"**{b.caption}**", ""]
                out.append("| " + " | ".join(_md_cell(h) for h in b.header) + " |")
                out.append("|" + "|".join("---:" if n else "---" for n in numeric_columns(b)) + "|")
                out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in b.rows]
                out.append("")
            elif isinstance(b, Image):
                alt = b.caption.replace("[", "(").replace("]", ")")
                out += [f"![{alt}]({files_dir}/{b.name})", "", f"*{b.caption}*", ""]
            elif b[0] == "code":
                f = _fence(b[1])
                out += [f + (b[2] if len(b) > 2 else ""), b[1].rstrip("\n"), f, ""]
            elif b[0] == "details":
                f = _fence(b[2])
                out += ["<details>", f"<summary>{html.escape(b[1])}</summary>", "", f, b[2].rstrip("\n"), f, "",
                        "</details>", ""]
            else:
                raise TypeError(f"unknown block {b!r}")
    return "\n".join(out).rstrip("\n") + "\n"
