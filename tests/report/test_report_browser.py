"""The report in a real headless browser (Chromium): it renders, its first screen shows the
scan table, every picture loads, and the table sorts on a header click.

Skipped only when no Chromium binary is found (``scripts/install-system-deps.sh`` installs
it; CI runs that script).
"""

import base64
import io
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from headprep.pipeline.runner import select_rows
from headprep.report.build import build_report

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
WINDOW = (1280, 1000)  # px: the "first screen"
BROWSER_TIMEOUT_S = 120


def _browser() -> str | None:
    return next((p for p in map(shutil.which, BROWSERS) if p), None)


pytestmark = pytest.mark.skipif(
    _browser() is None,
    reason=f"no Chromium binary on PATH (tried {', '.join(BROWSERS)}); "
    "scripts/install-system-deps.sh installs it",
)

# Run after the page (and every picture) loaded: count the pictures that did not decode,
# note the page height and where the scan table sits, then click headers and note the order.
PROBE = """<script>
window.addEventListener("load", function () {
  var b = document.body, broken = [];
  Array.prototype.forEach.call(document.images, function (im, k) {
    if (!im.complete || im.naturalWidth === 0) { im.setAttribute("data-broken", "1"); broken.push(k); }
  });
  b.setAttribute("data-images", String(document.images.length));
  b.setAttribute("data-broken", broken.join(" "));
  b.setAttribute("data-height", String(document.documentElement.scrollHeight));
  var t = document.getElementById("scan-table");
  b.setAttribute("data-table-top", String(t.getBoundingClientRect().top));
  var heads = t.tHead.rows[t.tHead.rows.length - 1].cells;
  var ids = function () {
    return Array.prototype.map.call(t.tBodies[0].rows, function (r) { return r.cells[1].textContent; });
  };
  var col = function (name) {
    return Array.prototype.filter.call(heads, function (h) {
      return h.firstChild && h.firstChild.textContent === name;
    })[0];
  };
  col("scan").click(); b.setAttribute("data-by-id", ids().join(" "));
  col("scan").click(); b.setAttribute("data-by-id-desc", ids().join(" "));
  col("lmk RMS").click(); b.setAttribute("data-by-rms", ids().join(" "));
  col("lmk RMS").click(); b.setAttribute("data-by-rms-desc", ids().join(" "));
});
</script>"""


def _chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'chromium-profile'}", "--no-first-run",
           f"--window-size={WINDOW[0]},{WINDOW[1]}", *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=BROWSER_TIMEOUT_S, check=False)


def _probe(tmp_path: Path, page: Path) -> dict[str, str]:
    """The ``<body>`` attributes the probe script set, from Chromium's DOM after load."""
    probe = page.with_name(f"probe_{page.name}")  # beside the page: relative srcs resolve
    probe.write_text(page.read_text().replace("</body>", PROBE + "</body>"))
    res = _chromium(tmp_path, "--virtual-time-budget=10000", "--dump-dom", probe.as_uri())
    body = re.search(r"<body([^>]*)>", res.stdout)
    assert body, f"no DOM from Chromium (exit {res.returncode}): {res.stderr[-2000:]}"
    attrs = dict(re.findall(r'(data-[\w-]+)="([^"]*)"', body.group(1)))
    assert "data-images" in attrs, f"the probe did not run: {res.stderr[-2000:]}"
    return attrs


class Srcs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.srcs: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.srcs.append(dict(attrs).get("src") or "")


def _decode_all(page: Path) -> int:
    """Every ``<img>`` source decodes as a picture (data URI or file beside the page)."""
    p = Srcs()
    p.feed(page.read_text())
    for src in p.srcs:
        raw = (
            base64.b64decode(src.split(",", 1)[1])
            if src.startswith("data:")
            else (page.parent / src).read_bytes()
        )
        with Image.open(io.BytesIO(raw)) as im:
            im.load()
            assert im.width > 0 and im.height > 0, src[:80]
    return len(p.srcs)


def test_report_renders_in_chromium(fake_run, tmp_path):
    cfg, manifest, cache_root, runs = fake_run
    page = tmp_path / "embed" / "report.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), page, runs_dir=runs)
    n_img = _decode_all(page)
    # a screenshot of the first screen: written, the window's size, not blank
    shot = tmp_path / "first_screen.png"
    res = _chromium(tmp_path, f"--screenshot={shot}", page.as_uri())
    assert shot.is_file(), f"no screenshot (exit {res.returncode}): {res.stderr[-2000:]}"
    with Image.open(shot) as im:
        px = np.asarray(im.convert("RGB"))
    assert px.shape == (WINDOW[1], WINDOW[0], 3)
    colours = np.unique(px.reshape(-1, 3)[::7], axis=0)
    assert len(colours) > 50 and px.std() > 10, "the screenshot is blank"
    # after load: no picture failed, the scan table is on the first screen, the sort works
    attrs = _probe(tmp_path, page)
    assert attrs["data-images"] == str(n_img) and n_img == 9
    assert attrs["data-broken"] == ""
    assert 0 < float(attrs["data-table-top"]) < WINDOW[1] / 2
    assert int(attrs["data-height"]) > WINDOW[1]
    assert attrs["data-by-id"] == "s0 s1 s2" and attrs["data-by-id-desc"] == "s2 s1 s0"
    # numbers sort as numbers (2.0 before 12.0); the failed scan's empty cell stays last
    assert attrs["data-by-rms"] == "s0 s1 s2" and attrs["data-by-rms-desc"] == "s1 s0 s2"


def test_copied_pictures_load_and_a_missing_one_is_caught(fake_run, tmp_path):
    cfg, manifest, cache_root, runs = fake_run
    page = tmp_path / "copy" / "report.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), page, runs_dir=runs, images="copy")
    n_img = _decode_all(page)
    attrs = _probe(tmp_path, page)
    assert attrs["data-images"] == str(n_img) and attrs["data-broken"] == ""
    # the probe does see a broken picture: remove one copied file
    files = sorted((page.parent / "report_files").iterdir())
    files[0].unlink()
    attrs = _probe(tmp_path, page)
    assert len(attrs["data-broken"].split()) == 1
