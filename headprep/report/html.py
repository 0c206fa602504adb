"""HTML building blocks of the run report: escaping, tables, images, SVG training curves.

No plotting library: curves are inline SVG (one small panel per metric), images are
either embedded (JPEG re-encoded, base64 ``data:`` URIs) or copied next to the page.
"""

from __future__ import annotations

import base64
import html
import io
import math
import shutil
from collections.abc import Sequence
from pathlib import Path

EMBED_MAX_WIDTH = 1400  # px: embedded QA pictures are scaled down to this width
EMBED_JPEG_QUALITY = 85

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:0;color:#1d1d1f;
     background:#f4f5f7}
main{max-width:1500px;margin:0 auto;padding:16px 24px 48px}
h1{font-size:22px;margin:8px 0 4px} h2{font-size:18px;margin:28px 0 8px;border-bottom:2px solid #ccd;
   padding-bottom:4px} h3{font-size:16px;margin:0 0 6px}
.meta{color:#555;font-size:13px}
table{border-collapse:collapse;font-size:13px;background:#fff;margin:6px 0}
th,td{border:1px solid #d5d8de;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#e9ecf1} td.num{text-align:right;font-variant-numeric:tabular-nums}
tr.bad td{background:#fde2e1} tr.warn td{background:#fff4d6} tr.ok td{background:#fff}
td.bad{background:#fde2e1;color:#a40000;font-weight:600} td.warn{background:#fff4d6}
.chip{display:inline-block;border-radius:10px;padding:1px 8px;margin:1px 2px;font-size:12px;
      border:1px solid #bbb;background:#eee}
.chip.ok{background:#dff3e3;border-color:#7cbf8a} .chip.failed{background:#f8c9c6;border-color:#d0463c;
      color:#7a0d05;font-weight:600} .chip.blocked{background:#e4e4e4;color:#666}
.chip.stale{background:#fff0c2;border-color:#d8b34a} .chip.missing{background:#fafafa;color:#888}
.chip.flagged{background:#ffd9a8;border-color:#d07a1c;color:#6b3600;font-weight:600}
tr.flagged td{background:#fff0e0}
.notice{background:#fff4d6;border:1px solid #e0a800;border-left:6px solid #e0a800;padding:8px 12px;
        border-radius:4px}
.scan{background:#fff;border:1px solid #d5d8de;border-left:6px solid #7cbf8a;border-radius:4px;
      padding:10px 14px;margin:14px 0}
.scan.bad{border-left-color:#d0463c} .scan.warn{border-left-color:#e0a800}
.err{color:#a40000;font-weight:600} .hint{color:#444;font-style:italic}
figure{margin:8px 0} figcaption{font-size:12px;color:#555} figcaption code{word-break:break-all}
img.qa{max-width:100%;border:1px solid #ccc;background:#222;cursor:zoom-in}
.qarow{display:flex;flex-wrap:wrap;gap:10px;align-items:flex-start}
.qarow figure{flex:1 1 40%;min-width:380px;max-width:49%} .qarow figure.wide{flex-basis:100%;max-width:100%}
.qarow figure.big{flex-basis:100%;max-width:100%} figure.big img.qa{cursor:zoom-out}
.grid{display:flex;flex-wrap:wrap;gap:10px} .grid figure{max-width:300px} .grid figure.small{max-width:230px}
.grid figure.big{max-width:100%}
.missingimg{color:#888;font-size:12px;border:1px dashed #bbb;padding:8px;display:inline-block}
code{background:#eef;padding:0 3px;border-radius:3px}
table.sortable th{cursor:pointer;user-select:none} table.sortable th.group{cursor:default;
    text-align:center;background:#dde2ea;font-weight:600} th .unit{font-weight:400;color:#555;font-size:11px}
td.nowrap{white-space:nowrap}
table.sortable th[aria-sort=ascending]::after{content:" \\25B2";font-size:10px}
table.sortable th[aria-sort=descending]::after{content:" \\25BC";font-size:10px}
tr.failed td{background:#fde2e1} tr.failed td.mark{color:#a40000;font-weight:700}
tr.flagged td.mark{color:#9a4a00;font-weight:700} td.mark{text-align:center;white-space:nowrap}
.legend{font-size:12px;color:#333;margin:4px 0 0;padding:0;list-style:none}
.legend li{display:inline-block;margin:0 12px 2px 0}
.sw{display:inline-block;width:11px;height:11px;border-radius:50%;vertical-align:-1px;margin-right:4px;
    border:1px solid #555} .sw.frame{border-radius:0;background:#fff!important;border-width:3px}
figcaption b{color:#1d1d1f} .nums{font-size:12px;color:#1d1d1f;margin:2px 0}
"""

# Click a header of a ``table.sortable`` to sort its body rows by that column (again: the
# other way). A cell's ``data-v`` is its sort key (numbers compare as numbers); empty keys
# sort last either way. No external assets: the page stays one file.
SORT_JS = """
document.querySelectorAll("table.sortable").forEach(function (t) {
  var heads = t.tHead.rows[t.tHead.rows.length - 1].cells;
  Array.prototype.forEach.call(heads, function (th, i) {
    th.addEventListener("click", function () {
      var asc = th.getAttribute("aria-sort") !== "ascending";
      Array.prototype.forEach.call(heads, function (h) { h.removeAttribute("aria-sort"); });
      th.setAttribute("aria-sort", asc ? "ascending" : "descending");
      var body = t.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var key = function (r) {
        var c = r.cells[i], v = c.getAttribute("data-v");
        return v === null ? c.textContent.trim() : v;
      };
      rows.sort(function (a, b) {
        var x = key(a), y = key(b);
        if (x === "" || y === "") { return (x === "") - (y === ""); }
        var nx = Number(x), ny = Number(y);
        var r = isNaN(nx) || isNaN(ny) ? x.localeCompare(y) : nx - ny;
        return asc ? r : -r;
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""


def esc(x: object) -> str:
    """HTML-escaped text of anything (None -> empty)."""
    return "" if x is None else html.escape(str(x), quote=True)


def num(v: object, digits: int = 2) -> str:
    """A number cell's text: ``--`` for None / NaN."""
    if v is None:
        return "--"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return esc(v)
    return "--" if not math.isfinite(f) else f"{f:.{digits}f}"


def table(
    headers: Sequence[str], rows: Sequence[Sequence[str]], row_classes: Sequence[str] | None = None
) -> str:
    """A table; cells are pre-rendered HTML (``<td>`` added unless a cell starts with ``<td``)."""
    out = ["<table><tr>", *(f"<th>{esc(h)}</th>" for h in headers), "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{row_classes[i]}"' if row_classes and row_classes[i] else ""
        cells = (c if c.startswith("<td") else f"<td>{c}</td>" for c in row)
        out.append(f"<tr{cls}>{''.join(cells)}</tr>")
    out.append("</table>")
    return "".join(out)


def chip(text: str, cls: str, title: str = "") -> str:
    t = f' title="{esc(title)}"' if title else ""
    return f'<span class="chip {esc(cls)}"{t}>{esc(text)}</span>'


class Images:
    """Puts pictures into the page: embedded (``mode="embed"``) or copied to ``files_dir``."""

    def __init__(self, mode: str, out_html: Path) -> None:
        if mode not in ("embed", "copy"):
            raise ValueError(f"image mode {mode!r}: expected 'embed' or 'copy'")
        self.mode = mode
        self.files_dir = out_html.parent / f"{out_html.stem}_files"
        self.count = 0

    def tag(
        self,
        path: Path | None,
        caption: str,
        name: str,
        cls: str = "",
        show_path: bool = True,
        extra_html: str = "",
    ) -> str:
        """A ``<figure>`` with the picture (or a dashed note when it is absent); a click on
        the picture toggles it to full width. ``extra_html`` (legend, numbers; pre-rendered
        HTML) follows the caption inside the ``<figcaption>``."""
        if path is None or not Path(path).is_file():
            return f'<figure><span class="missingimg">{esc(caption)}: not written</span></figure>'
        try:
            src = self._embed(Path(path)) if self.mode == "embed" else self._copy(Path(path), name)
        except OSError as exc:
            return f'<figure><span class="missingimg">{esc(caption)}: unreadable ({esc(exc)})</span></figure>'
        self.count += 1
        where = f" <code>{esc(path)}</code>" if show_path else ""
        return (
            f'<figure class="{esc(cls)}"><img class="qa" src="{src}" alt="{esc(caption)}" '
            "onclick=\"this.parentNode.classList.toggle('big')\">"
            f"<figcaption>{esc(caption)}{where}{extra_html}</figcaption></figure>"
        )

    def _embed(self, path: Path) -> str:
        from PIL import Image

        with Image.open(path) as im:
            im = im.convert("RGB")
            if im.width > EMBED_MAX_WIDTH:
                h = round(im.height * EMBED_MAX_WIDTH / im.width)
                im = im.resize((EMBED_MAX_WIDTH, h), Image.LANCZOS)
            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=EMBED_JPEG_QUALITY)
        return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")

    def _copy(self, path: Path, name: str) -> str:
        self.files_dir.mkdir(parents=True, exist_ok=True)
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
        dst = self.files_dir / safe
        shutil.copyfile(path, dst)
        return f"{esc(self.files_dir.name)}/{esc(safe)}"


# ---------------------------------------------------------------------------- SVG curves


def _ticks(lo: float, hi: float, n: int = 4) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    return [lo + (hi - lo) * k / n for k in range(n + 1)]


def _fmt_tick(v: float, log: bool) -> str:
    v = 10.0**v if log else v
    if v == 0:
        return "0"
    return f"{v:.3g}" if 1e-3 <= abs(v) < 1e4 else f"{v:.1e}"


def curve_panel(xs: Sequence[float], ys: Sequence[float], title: str, w: int = 330, h: int = 190) -> str:
    """One SVG line chart (log y when the values are positive and span more than 20x)."""
    pts = [(float(x), float(y)) for x, y in zip(xs, ys) if math.isfinite(float(y))]
    left, right, top, bottom = 52, 10, 22, 28
    head = f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">'
    frame = f'<rect x="0" y="0" width="{w}" height="{h}" fill="#fff" stroke="#ccd"/>'
    last = f" (last {_fmt_tick(pts[-1][1], False)})" if pts else ""
    label = f'<text x="{w / 2}" y="15" font-size="12" text-anchor="middle">{esc(title)}{esc(last)}</text>'
    if len(pts) < 1:
        msg = (
            f'<text x="{w / 2}" y="{h / 2}" font-size="12" text-anchor="middle" fill="#888">no values</text>'
        )
        return head + frame + label + msg + "</svg>"
    x0, x1 = min(p[0] for p in pts), max(p[0] for p in pts)
    ymin, ymax = min(p[1] for p in pts), max(p[1] for p in pts)
    log = ymin > 0 and ymax / ymin > 20
    tf = (lambda v: math.log10(v)) if log else (lambda v: v)
    y0, y1 = tf(ymin), tf(ymax)
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5 * (abs(y0) or 1), y1 + 0.5 * (abs(y1) or 1)
    if x1 - x0 < 1e-12:
        x0, x1 = x0 - 1, x1 + 1
    pw, ph = w - left - right, h - top - bottom
    sx = lambda x: left + (x - x0) / (x1 - x0) * pw  # noqa: E731
    sy = lambda y: top + (1 - (tf(y) - y0) / (y1 - y0)) * ph  # noqa: E731
    parts = [head, frame, label]
    for t in _ticks(y0, y1):
        yy = top + (1 - (t - y0) / (y1 - y0)) * ph
        parts.append(f'<line x1="{left}" y1="{yy:.1f}" x2="{w - right}" y2="{yy:.1f}" stroke="#eee"/>')
        tick = _fmt_tick(t, log)
        parts.append(f'<text x="{left - 4}" y="{yy + 4:.1f}" font-size="10" text-anchor="end">{tick}</text>')
    integer_x = all(float(x).is_integer() for x, _ in pts)
    for t in _ticks(x0, x1):
        xx = left + (t - x0) / (x1 - x0) * pw
        tick = f"{t:.0f}" if integer_x and abs(t) >= 10 else _fmt_tick(t, False)
        parts.append(f'<text x="{xx:.1f}" y="{h - 10}" font-size="10" text-anchor="middle">{tick}</text>')
    parts.append(f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#999"/>')
    poly = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in pts)
    parts.append(f'<polyline points="{poly}" fill="none" stroke="#1f63c6" stroke-width="1.5"/>')
    if len(pts) == 1:
        parts.append(f'<circle cx="{sx(pts[0][0]):.1f}" cy="{sy(pts[0][1]):.1f}" r="3" fill="#1f63c6"/>')
    if log:
        parts.append(
            f'<text x="{w - right - 2}" y="{top + 12}" font-size="10" text-anchor="end">log y</text>'
        )
    parts.append(f'<text x="{left + pw / 2}" y="{h - 1}" font-size="9" text-anchor="middle">step</text>')
    parts.append("</svg>")
    return "".join(parts)


def training_curves(rows: list[dict[str, str]], fields: Sequence[str]) -> str:
    """SVG panels of ``metrics.csv`` columns against ``step`` (columns without values skipped)."""
    panels = []
    for f in fields:
        xs, ys = [], []
        for r in rows:
            try:
                x, y = float(r.get("step", "")), float(r.get(f, ""))
            except ValueError:
                continue
            xs.append(x)
            ys.append(y)
        if ys:
            panels.append(curve_panel(xs, ys, f))
    return '<div class="grid">' + "".join(panels) + "</div>" if panels else "<p>no metric values</p>"
