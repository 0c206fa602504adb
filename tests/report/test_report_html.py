"""``headprep report`` on a fake run: pictures, failures, flags, curves, evaluation; well-formed HTML."""

import base64
import io
import json
from html.parser import HTMLParser

from PIL import Image
from typer.testing import CliRunner

from headprep.cli import app
from headprep.pipeline.runner import select_rows
from headprep.report.build import build_report

VOID = {"meta", "img", "br", "hr", "input", "link", "source", "col", "area", "base", "wbr"}
SVG_LEAF = {"polyline", "line", "rect", "circle", "path"}


class StrictPage(HTMLParser):
    """Checks nesting (every non-void tag closed in order) and collects each scan's pictures."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.scan: str | None = None
        self.scan_depth = 0
        self.images: dict[str | None, list[str]] = {}
        self.svgs = 0
        self.polylines = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "svg":
            self.svgs += 1
        if tag == "polyline":
            self.polylines += 1
        if tag == "img":
            self.images.setdefault(self.scan, []).append(a.get("src", ""))
        if tag in VOID:
            return
        self.stack.append(tag)
        if tag == "div" and (a.get("id") or "").startswith("scan-"):
            self.scan, self.scan_depth = a["id"][5:], len(self.stack)

    def handle_startendtag(self, tag, attrs):
        if tag not in VOID and tag not in SVG_LEAF:
            self.errors.append(f"self-closed <{tag}/>")
        if tag == "polyline":
            self.polylines += 1

    def handle_endtag(self, tag):
        if tag in VOID:
            self.errors.append(f"end tag of void <{tag}>")
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes <{self.stack[-1] if self.stack else None}>")
            return
        if tag == "div" and self.scan is not None and len(self.stack) == self.scan_depth:
            self.scan = None
        self.stack.pop()


def _parse(path) -> StrictPage:
    p = StrictPage()
    p.feed(path.read_text())
    p.close()
    assert p.errors == [] and p.stack == []
    return p


def _section(text: str, sid: str) -> str:
    """The HTML of one scan's section (up to the next section or the training part)."""
    i = text.index(f'id="scan-{sid}"')
    ends = [j for j in (text.find('<div class="scan ', i), text.find("<h2>Training</h2>", i)) if j > 0]
    return text[i : min(ends)]


def test_report_embeds_pictures_failures_and_flags(fake_run, tmp_path):
    cfg, manifest, cache_root, runs = fake_run
    out = tmp_path / "report.html"
    summary = build_report(cfg, manifest, cache_root, select_rows(manifest), out, runs_dir=runs)
    page = _parse(out)
    text = out.read_text()
    # each complete scan shows its three QA pictures (s0 also its fit-scan picture), decodable
    for sid, n in (("s0", 4), ("s1", 3)):
        srcs = page.images[sid]
        assert len(srcs) == n, sid
        for src in srcs:
            assert src.startswith("data:image/jpeg;base64,")
            with Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1]))) as im:
                assert im.width > 0 and im.height > 0
    # the failed scan shows its render sheet (what the detector saw), its code and hint
    assert len(page.images["s2"]) == 1 and "s2 · render sheet" in text
    assert "E611" in text and "no view has a face" in text and "is the scan a head?" in text
    assert 'class="chip failed"' in text and 'class="chip blocked"' in text
    assert 'class="scan bad" id="scan-s1"' in text and 'class="scan ok" id="scan-s0"' in text
    assert '<td class="num bad">12.00</td>' in text  # landmark RMS beyond fit_flame.max_lmk_rms_mm
    assert "marked implausible" in text
    # training curves (one SVG per metric) and the run's generated picture
    assert page.svgs == 3 and page.polylines == 3
    assert (
        len(page.images[None]) == 1
        and "<code>generate/</code>: 1 pictures" in text
        and "head_000.png" in text
    )
    # the evaluation table with its units
    assert "Full avatar" in text and "8.33 mm" in text
    assert "fit-scan: model fitted to this scan" in text
    # per-scan evaluation rows: FLAME for s0 and s1, GANHead for s0, Chamfer in mm
    ev = json.loads((cache_root / "evaluation" / "evaluation.json").read_text())
    g = next(r for r in ev["per_scan"] if r["method"] == "GANHead")
    want = [1000 / 6 * g["full"]["chamfer"], 1000 / 6 * g["face"]["chamfer"], g["full"]["fscore"]]
    cells = "".join(f'<td class="num">{v:.2f}</td>' for v in want)
    assert text.count("Chamfer full mm") == 2 and f"<tr><td>GANHead</td>{cells}" in text
    assert summary == {
        "scans": 3,
        "with_problems": 2,
        "with_warnings": 0,
        "images": 9,
        "bytes": len(text.encode()),
    }


def test_report_cli_copy_mode_writes_files(fake_run, tmp_path):
    cfg, manifest, cache_root, runs = fake_run
    out = tmp_path / "r" / "run.html"
    args = ["report", "--manifest", str(manifest.path), "--cache", str(cache_root), "--runs", str(runs)]
    res = CliRunner().invoke(app, [*args, "--out", str(out), "--images", "copy"])
    assert res.exit_code == 0, res.output
    assert "3 scans, 2 with problems" in res.output
    page = _parse(out)
    srcs = [s for v in page.images.values() for s in v]
    assert len(srcs) == 9 and all(s.startswith("run_files/") for s in srcs)
    for s in srcs:
        assert (out.parent / s).is_file()
    res = CliRunner().invoke(app, [*args[:3], "--cache", str(tmp_path / "nope"), "--out", str(out)])
    assert res.exit_code == 1 and "[E761]" in res.output


def test_report_stale_outputs_and_latest_mode(fake_run, tmp_path):
    """Another fit-flame config: exact keys call the outputs stale (amber); --latest shows them."""
    from headprep.cache import Cache
    from headprep.pipeline.config import load_config
    from headprep.report.build import collect_scan
    from headprep.stages import built_stages

    _, manifest, cache_root, _ = fake_run
    other = load_config(None, ["fit_flame.n_samples=5000"])
    row = next(r for r in manifest.rows if r.scan_id == "s0")
    exact = collect_scan(other, manifest, Cache(cache_root), row, built_stages(), latest=False)
    assert exact.status["landmarks"] == "ok" and exact.status["fit-flame"] == "stale"
    assert exact.status["sample"] == "stale" and exact.level == "warn"
    latest = collect_scan(other, manifest, Cache(cache_root), row, built_stages(), latest=True)
    assert latest.status["fit-flame"] == latest.status["sample"] == "ok" and latest.level == "ok"
    out = tmp_path / "stale.html"
    build_report(other, manifest, cache_root, select_rows(manifest), out)
    _parse(out)
    assert 'class="scan warn" id="scan-s0"' in out.read_text()


def test_report_marks_flagged_fits_and_names_the_standin(fake_run, tmp_path):
    """Issue 12: never a green "ok" beside "plausible: no"; the stand-in FLAME is announced."""
    cfg, manifest, cache_root, _ = fake_run
    out = tmp_path / "flags.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), out)
    _parse(out)
    text = out.read_text()
    s1, s0 = _section(text, "s1"), _section(text, "s0")
    assert '<span class="chip flagged">fit-flame: flagged</span>' in s1
    assert "fit-flame: ok" not in s1 and '<td class="bad">no</td>' in s1
    assert '<tr class="flagged">' in s1 and '<td class="bad">flagged</td>' in s1
    assert '<span class="chip ok">fit-flame: ok</span>' in s0 and "<td>clean</td>" in s0
    assert "1 flagged fits" in text
    notice = text[text.index('id="flame-notice"') :].split("</p>")[0]
    assert "Stand-in FLAME" in notice and "standin-seed0" in notice and "HEADPREP_FLAME_DIR" in notice
    assert text.index('id="flame-notice"') < text.index("<h2>Problems</h2>")  # at the top
