"""The report's content model: a list of blocks, rendered once as Markdown and once as HTML.

Each section of the run report (``bench.report``, and each procedure's own in
``bench.procedures``) is a list of :class:`Block`; both documents are rendered from the
same list, so they say the same. The HTML embeds its figures as base64 PNG and loads
nothing from anywhere (no scripts, fonts or style sheets outside the file).
"""

from __future__ import annotations

import base64
import dataclasses
import html
import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bench.testdata import TestAnalysis

_CSS = """
body { font-family: sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; } figure { margin: 1em 0; } figcaption { font-size: 0.85em; color: #555; }
code { background: #f4f4f4; padding: 0 0.2em; }
"""

#: What a block may be.
KINDS: tuple[str, ...] = ("h1", "h2", "h3", "p", "ul", "table", "img")


@dataclasses.dataclass(frozen=True)
class Block:
    """One piece of a report.

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`: a heading, a paragraph, a bullet list, a table or a figure.
    text : str
        Heading or paragraph text; a figure's caption.
    items : tuple of str
        Bullet list items.
    header, rows : tuple
        Table column names and rows of cells.
    path : Path, optional
        A figure's PNG (below the run directory).

    Raises
    ------
    ValueError
        Unknown kind.
    """

    kind: str
    text: str = ""
    items: tuple[str, ...] = ()
    header: tuple[str, ...] = ()
    rows: tuple[tuple[str, ...], ...] = ()
    path: Path | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"block kind {self.kind!r}; allowed: {', '.join(KINDS)}")


def markdown(blocks: Sequence[Block], run_dir: Path) -> str:
    """The blocks as Markdown, figures linked relative to ``run_dir``."""
    out: list[str] = []
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            out.append("#" * int(b.kind[1]) + " " + b.text)
        elif b.kind == "p":
            out.append(b.text)
        elif b.kind == "ul":
            out.append("\n".join(f"- {i}" for i in b.items))
        elif b.kind == "table":
            def row(cells: Sequence[str]) -> str:
                return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

            lines = [row(b.header), "|" + "---|" * len(b.header)] + [row(r) for r in b.rows]
            out.append("\n".join(lines))
        elif b.kind == "img" and b.path is not None:
            out.append(f"![{b.text}]({b.path.relative_to(run_dir).as_posix()})\n\n*{b.text}*")
    return "\n\n".join(out) + "\n"


def _data_uri(path: Path) -> str:
    payload = base64.b64encode(path.read_bytes()).decode("ascii")
    # A base64 run may spell "http" by chance; a newline inside it keeps the file free of
    # that string while browsers ignore it (URL parsers strip ASCII newlines, and
    # forgiving-base64 decoding strips whitespace).
    payload = re.sub(r"(?i)(ht)(tp)", "\\1\n\\2", payload)
    return "data:image/png;base64," + payload


def html_page(blocks: Sequence[Block], title: str) -> str:
    """The blocks as one self-contained HTML page, figures embedded."""
    e = html.escape
    out = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">", f"<title>{e(title)}</title>",
           f"<style>{_CSS}</style></head><body>"]
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            out.append(f"<{b.kind}>{e(b.text)}</{b.kind}>")
        elif b.kind == "p":
            out.append(f"<p>{e(b.text)}</p>")
        elif b.kind == "ul":
            out.append("<ul>" + "".join(f"<li>{e(i)}</li>" for i in b.items) + "</ul>")
        elif b.kind == "table":
            head = "".join(f"<th>{e(h)}</th>" for h in b.header)
            body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in b.rows)
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif b.kind == "img" and b.path is not None:
            out.append(f"<figure><img alt=\"{e(b.text)}\" src=\"{_data_uri(b.path)}\">"
                       f"<figcaption>{e(b.text)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# -- cells -----------------------------------------------------------------------------------------


def num(x: float | None, digits: int = 4) -> str:
    """A number with ``digits`` significant digits; ``-`` for missing or not finite."""
    if x is None or not math.isfinite(float(x)):
        return "-"
    return f"{float(x):.{digits}g}"


def signed_pct(x: float | None) -> str:
    """A percentage with sign and two decimals; ``-`` for missing or not finite."""
    if x is None or not math.isfinite(float(x)):
        return "-"
    return f"{float(x):+.2f}"


def change_pct(sbds: float | None, original: float | None) -> float | None:
    """``100 (sbds / original - 1)``: negative where the SBDS lowers the output; None if undefined."""
    if sbds is None or original is None or not original:
        return None
    return 100.0 * (sbds / original - 1.0)


def on_grid(target_hz: np.ndarray, freq_hz: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` interpolated log-log onto ``target_hz`` (NaN outside their range)."""
    ok = (freq_hz > 0) & np.isfinite(values) & (values > 0)
    if ok.sum() < 2:
        return np.full(len(target_hz), np.nan)
    return np.exp(np.interp(np.log(target_hz), np.log(freq_hz[ok]), np.log(values[ok]), left=np.nan,
                            right=np.nan))


# -- pairing the two configurations ----------------------------------------------------------------


def stem(a: TestAnalysis) -> str:
    """The test name without its configuration suffix (``random_road_E40``)."""
    suffix = f"_{a.configuration}"
    return a.name[:-len(suffix)] if a.name.endswith(suffix) else a.name


def pairs(analyses: Sequence[TestAnalysis]) -> list[tuple[str, TestAnalysis | None, TestAnalysis | None]]:
    """(stem, sbds, original) per test stem, in first-seen order."""
    found: dict[str, dict[str, TestAnalysis]] = {}
    for a in analyses:
        found.setdefault(stem(a), {})[a.configuration] = a
    return [(s, d.get("sbds"), d.get("original")) for s, d in found.items()]


__all__ = ["Block", "KINDS", "change_pct", "html_page", "markdown", "num", "on_grid", "pairs", "signed_pct",
           "stem"]
