"""Shared pieces of the HTML reports: the page shell, table cells, and the atomic report directory."""

from __future__ import annotations

import html
import math
import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from monaco4d.errors import Monaco4DError

CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em auto; max-width: 1400px; padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
th, td { border: 1px solid #ddd; padding: 2px 8px; vertical-align: top; }
th { background: #f3f3f3; position: sticky; top: 0; }
table.sortable th { cursor: pointer; } table.sortable th:hover { background: #e6e6e6; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
td.below { background: #dbeafe; } td.in { background: #dcfce7; } td.above { background: #fee2e2; }
td.none { color: #999; } td.id { white-space: nowrap; }
tr.fail td.status { background: #fecaca; font-weight: bold; } tr.pass td.status { background: #dcfce7; }
.banner { padding: 0.6em 1em; border-radius: 4px; font-weight: bold; display: inline-block; }
.banner.pass { background: #dcfce7; } .banner.fail { background: #fecaca; }
.legend span { padding: 1px 8px; margin-right: 6px; border: 1px solid #ddd; }
.legend .below { background: #dbeafe; } .legend .in { background: #dcfce7; } .legend .above { background: #fee2e2; }
img.plot { max-width: 100%; border: 1px solid #eee; }
img.strip { width: 100%; image-rendering: pixelated; border: 1px solid #eee; }
figure { margin: 1em 0; } figcaption { color: #555; font-size: 0.9em; }
ul.problems { margin: 0; padding-left: 1.2em; font-size: 0.9em; }
pre { background: #f7f7f7; padding: 0.5em; overflow-x: auto; font-size: 12px; }
"""

# Click a header to sort its table (numbers by the cells' data-v, NaN last); the page reads without it.
SORT_JS = """
document.querySelectorAll('table.sortable th').forEach((th, i) => th.addEventListener('click', () => {
  const tb = th.closest('table').tBodies[0], rows = Array.from(tb.rows);
  const dir = th.dataset.dir = th.dataset.dir === 'asc' ? 'desc' : 'asc';
  const key = r => { const c = r.cells[i]; return c.dataset.v !== undefined ? parseFloat(c.dataset.v)
                                                                             : c.textContent; };
  rows.sort((a, b) => {
    const x = key(a), y = key(b);
    if (typeof x === 'number') {
      if (isNaN(x) || isNaN(y)) return isNaN(x) - isNaN(y);
      return dir === 'asc' ? x - y : y - x;
    }
    return dir === 'asc' ? String(x).localeCompare(y) : String(y).localeCompare(x);
  });
  rows.forEach(r => tb.appendChild(r));
}));
"""


def esc(x: object) -> str:
    return html.escape(str(x), quote=True)


def num_cell(value: float | int | None, decimals: int = 1, cls: str = "", suffix: str = "",
             scale: float = 1.0) -> str:
    """A right-aligned table cell showing ``value * scale`` rounded, with the exact ``value`` in
    ``data-v`` (sorting, and machine reading); ``–`` for a missing or non-finite value."""
    if value is None or not math.isfinite(float(value)):
        return '<td class="num none" data-v="NaN">–</td>'
    text = f"{float(value) * scale:.{decimals}f}{suffix}"
    classes = f"num {cls}" if cls else "num"
    return f'<td class="{classes}" data-v="{float(value)!r}">{text}</td>'


def document(title: str, body: str) -> str:
    """A complete HTML page: inline CSS, the body, the table-sort script."""
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{esc(title)}</title>\n'
            f"<style>{CSS}</style>\n</head>\n<body>\n{body}\n<script>{SORT_JS}</script>\n</body>\n</html>\n")


def check_report_dir(out: Path) -> None:
    """Refuse a report directory that exists and is not empty (or is not a directory): checked before
    the work that fills it, and again when it is put in place."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise Monaco4DError(f"{out}: report directory exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        raise Monaco4DError(f"{out}: report directory exists and is not empty")


@contextmanager
def report_dir(out: Path) -> Iterator[Path]:
    """A fresh temporary directory beside ``out``, renamed to ``out`` when the block completes and
    removed when it fails: a reader never sees a half-written report."""
    out = Path(out)
    check_report_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # mkdir (not mkdtemp): the report gets the umask's permissions, not 0700
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        yield tmp
        try:
            os.replace(tmp, out)  # POSIX rename: replaces an empty directory, refuses a non-empty one
        except OSError:
            check_report_dir(out)
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
