"""Issue 12 item 6: the report's first screen is a one-row-per-scan table (unit and its
source, landmarks, fit errors, errors against the truth, flags, status); then per scan the
labelled pictures, then training, then evaluation."""

import re
from html.parser import HTMLParser

import numpy as np
from conftest import FakeScan, make_fake_cache

from headprep.artifacts import save_npz
from headprep.geometry.frames import similarity
from headprep.imaging.qa import CYAN, YELLOW
from headprep.pipeline.runner import select_rows
from headprep.report.build import build_report


class TableRows(HTMLParser):
    """The ``<tbody>`` rows of ``table#scan-table``: (tr class, [(td class, data-v, text)]),
    and its column names (header text before the unit's ``<br>``)."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.inside = self.body = False
        self.rows: list[tuple[str, list[tuple[str, str, str]]]] = []
        self.heads: list[str] = []
        self.cell: list | None = None
        self.unit = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table" and a.get("id") == "scan-table":
            self.inside = True
        elif self.inside and tag == "tbody":
            self.body = True
        elif self.inside and self.body and tag == "tr":
            self.rows.append((a.get("class") or "", []))
        elif self.inside and tag in ("td", "th"):
            self.cell = [a.get("class") or "", a.get("data-v"), ""]
            self.unit = False
        elif tag == "br":
            self.unit = True

    def handle_data(self, data):
        if self.cell is not None and not self.unit:
            self.cell[2] += data

    def handle_endtag(self, tag):
        if tag == "table":
            self.inside = False
        elif self.inside and tag in ("td", "th") and self.cell is not None:
            if tag == "td":
                self.rows[-1][1].append(tuple(self.cell))
            elif not self.body and "group" not in self.cell[0]:
                self.heads.append(self.cell[2])
            self.cell = None


def _table(text: str) -> TableRows:
    p = TableRows()
    p.feed(text)
    return p


def _row(t: TableRows, sid: str) -> tuple[str, dict[str, tuple[str, str, str]]]:
    for cls, cells in t.rows:
        if cells[1][2] == sid:
            return cls, dict(zip(t.heads, cells, strict=True))
    raise AssertionError(f"no row for {sid}")


def test_first_screen_is_the_scan_table_then_pictures_training_evaluation(fake_run, tmp_path):
    cfg, manifest, cache_root, runs = fake_run
    out = tmp_path / "report.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), out, runs_dir=runs)
    text = out.read_text()
    marks = ['id="flame-notice"', 'id="scan-table"', "<h2>Problems</h2>", 'class="scan ',
             "<h2>Training</h2>", "<h2>Evaluation", "<h2>Stage status"]  # fmt: skip
    where = [text.index(m) for m in marks]
    assert where == sorted(where), dict(zip(marks, where, strict=True))
    t = _table(text)
    assert len(t.rows) == 3  # one row per scan, problems first
    assert [c[1][1][2] for c in t.rows] == ["s1", "s2", "s0"]
    cls, s2 = _row(t, "s2")
    assert cls == "failed" and s2[""][2] == "\u2716" and s2["status"][2] == "failed at landmarks [E611]"
    assert s2["valid"][2] == "--" and s2["lmk RMS"][1] == ""  # no outputs: empty sort keys
    cls, s1 = _row(t, "s1")
    assert cls == "flagged" and s1[""][2] == "\u2691" and s1["status"][2] == "flagged fit"
    assert s1["lmk RMS"] == ("num bad", "12.0", "12.00")  # beyond fit_flame.max_lmk_rms_mm
    assert s1["flags"][2] == "implausible, landmark RMS 12.0 mm > 8.0"
    cls, s0 = _row(t, "s0")
    assert s0[""][2] == "" and s0["flags"][2] == "none"
    assert s0["unit"][2] == "mm (declared)" and s0["valid"][2] == "68/68"
    assert s0["s2m med"] == ("num", "0.4", "0.40") and s0["face cov."][2] == "0.970"
    assert "Chamfer face" in t.heads  # the evaluation's FLAME row per scan
    assert "face med" not in t.heads  # no ground truth beside this manifest
    # the sort script is inline (no external asset) and binds the table
    assert "<script>" in text and 'table class="sortable" id="scan-table"' in text
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=\"https?:", text)


def test_problem_count_is_red_only_when_there_are_problems(fake_run, tmp_path, flame):
    cfg, manifest, cache_root, _ = fake_run
    out = tmp_path / "bad.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), out)
    assert "<span class=err>2 with problems</span>" in out.read_text()
    cfg, manifest, cache_root = make_fake_cache(tmp_path / "good", flame, [FakeScan("g0")])
    out = tmp_path / "good.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), out)
    text = out.read_text()
    assert "1 scans, 0 with problems," in text and "<span class=err>0 with problems" not in text


def test_errors_against_the_truth_are_table_columns(tmp_path, flame):
    """Demo truth beside the manifest: the fit is 1 mm off every true vertex (so median =
    p95 = 1 mm); the landmarks 5 % of the inter-ocular distance off all but one point."""
    from headprep.report.build import collect_scan  # noqa: F401 (the page's data model stays importable)

    cfg, manifest, cache_root = make_fake_cache(tmp_path, flame, [FakeScan("s0"), FakeScan("s1")])
    # the fake fit: FLAME-frame template, scan = 1000 x FLAME (mm); truth 1 mm along +x
    T = similarity(1000.0, np.eye(3), np.zeros(3))
    lmk = np.tile([5.0, 0.0, 0.0], (68, 1))  # the fake landmarks all sit at 0
    lmk[45] = [5.0, 100.0, 0.0]  # inter-ocular |p36 - p45| = 100
    truth = {"flame_vertices": np.asarray(flame.v_template) * 1000.0 + [1.0, 0.0, 0.0],
             "landmarks3d": lmk, "T_flame_to_scan": T}  # fmt: skip
    (tmp_path / "ground_truth").mkdir()
    save_npz(tmp_path / "ground_truth" / "s0.npz", truth)
    out = tmp_path / "truth.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), out)
    t = _table(out.read_text())
    _, s0 = _row(t, "s0")
    assert [s0[h][2] for h in ("face med", "face p95", "lmk inner", "lmk jaw")] == ["1.00"] * 2 + ["5.00"] * 2
    np.testing.assert_allclose(float(s0["face med"][1]), 1.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(float(s0["lmk inner"][1]), 5.0, rtol=0, atol=1e-9)
    _, s1 = _row(t, "s1")  # no truth file: empty cells, empty sort keys
    assert s1["face med"] == ("num", "", "--")


def test_unit_and_its_source_come_from_the_landmarks_output(tmp_path, flame):
    choice = {"unit": "cm", "m_per_unit": 0.01, "source": "snapped", "declared": "mm", "estimate": 0.0098}
    specs = [FakeScan("s0", landmarks_json={"unit_choice": choice}), FakeScan("s1")]
    cfg, manifest, cache_root = make_fake_cache(tmp_path, flame, specs)
    out = tmp_path / "units.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), out)
    text = out.read_text()
    t = _table(text)
    assert _row(t, "s0")[1]["unit"] == ("nowrap warn", "snapped", "cm (snapped; declared mm)")
    assert _row(t, "s1")[1]["unit"] == ("nowrap", "declared", "mm (declared)")  # manifest fallback
    assert "unit cm (snapped; declared mm), 0.01 m per unit" in text


def test_qa_pictures_are_labelled(fake_run, tmp_path):
    """Scan id, what the columns are, the landmark sheet's colours, the numbers that matter."""
    from headprep.stages.landmarks import BLUE, ORANGE

    cfg, manifest, cache_root, _ = fake_run
    out = tmp_path / "labels.html"
    build_report(cfg, manifest, cache_root, select_rows(manifest), out)
    text = out.read_text()
    s0 = text[text.index('id="scan-s0"') :]
    legend = s0[s0.index('<ul class="legend">') : s0.index("</ul>", s0.index('<ul class="legend">'))]
    rgb = lambda c: f"rgb({c[0]},{c[1]},{c[2]})"  # noqa: E731
    assert f'background:{rgb(YELLOW)}"></span>predictor point' in legend
    assert f'border-color:{rgb(BLUE)}"></span>view used (box from the 3D landmarks)' in legend
    assert f'background:{rgb(CYAN)}"></span>fused 3D landmark' in legend
    assert f"border-color:{rgb(ORANGE)}" in legend
    assert "s0 · landmark sheet: one tile per rendered view (front)" in s0
    assert "valid <b>68/68</b>" in s0 and "68 points in <b>1/1 views</b>" in s0
    assert "s0 · fit: rows front (from +z) and side" in s0 and "fitted FLAME (blue)" in s0
    assert "landmark RMS <b>2.00 mm</b>" in s0 and "scan-to-model p90 <b>1.10 mm</b>" in s0
    assert "s0 · sample preview: row 1" in s0
    # pictures first in a section, then the fit numbers and the evaluation rows
    assert s0.index('class="qarow"') < s0.index("<th>plausible</th>") < s0.index("Chamfer full mm")
