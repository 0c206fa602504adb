"""clean: what each repair counts, two heads in one file, untouched scans passed on as they
are, the working copy, save/load and the config's cache keys (small synthetic meshes)."""

import dataclasses

import numpy as np
import pytest
import trimesh
from clean_cases import add_debris, add_fan, add_unreferenced, duplicate_vertices, punch_hole, second_head

from headprep.errors import StageError
from headprep.geometry import mesh_repair as mr
from headprep.scan.load import Scan
from headprep.stages import clean
from headprep.stages.clean_rawdiff import RawDiff


def _sphere(radius=100.0, subdivisions=4, seam=True) -> Scan:
    """A closed sphere (mm) with per-vertex uv; ``seam``: the x < 0 half's vertices are
    copies with their own uv (a UV seam along x = 0, as scanners' atlases have)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    V, F = np.array(m.vertices), np.array(m.faces)
    uv = 0.5 + 0.4 * V[:, :2] / radius
    if seam:
        left = V[F].mean(1)[:, 0] < 0
        used = np.unique(F[left])
        copy = np.full(len(V), -1)
        copy[used] = len(V) + np.arange(len(used))
        F = F.copy()
        F[left] = copy[F[left]]
        V = np.concatenate([V, V[used]])
        uv = np.concatenate([uv, 0.5 * uv[used] + np.array([0.5, 0.0])])  # never equal to uv
        keep = np.unique(F)  # the originals only the left half used are gone
        remap = np.full(len(V), -1)
        remap[keep] = np.arange(len(keep))
        V, F, uv = V[keep], remap[F], uv[keep]
    return Scan("ball", V, F, unit="mm", uv=uv, texture=np.full((8, 8, 3), 200, np.uint8), source="ball.obj")


def _run(scan, **cfg):
    return clean.run(clean.Config(**cfg), {}, scan, rng=np.random.default_rng(0))


def test_an_untouched_scan_is_passed_on_as_it_is():
    scan = _sphere()
    out = _run(scan)
    assert not out.changed and out.mesh is None and out.working is None
    assert not any(out.counts.values())  # the seam's copies are not duplicates
    for kind in ("raw", "working", "full"):
        assert clean.scan_for(scan, out, kind) is scan
    assert out.qa_line.startswith("unchanged")
    off = _run(scan, enabled=False)
    assert not off.changed and clean.scan_for(scan, off, "full") is scan


def test_each_repair_is_counted_and_the_result_is_closed():
    base = _sphere()
    rng = np.random.default_rng(1)
    scan = punch_hole(base, np.array([0.0, 0.0, 100.0]), 10.0)  # 2 cm across, rim < 10 cm
    scan = add_debris(scan, np.array([[300.0, 0, 0], [0, 300.0, 0]]), 2.0)
    scan, n_dup = duplicate_vertices(scan, 50, rng)
    scan = add_unreferenced(scan, 4)
    scan, _ = add_fan(scan, np.array([0.0, 0.0, -100.0]))
    zero = np.array([[0, 0, 1]])  # zero area
    scan = dataclasses.replace(scan, faces=np.concatenate([scan.faces, zero, scan.faces[:2]]))  # + duplicates
    out = _run(scan)
    c = out.counts
    assert c["duplicate_vertices"] == n_dup and c["unreferenced_vertices"] >= 4
    assert c["zero_area_faces"] == 1 and c["duplicate_faces"] == 2
    assert c["non_manifold_faces"] >= 1  # the fan: its edge had 5 faces
    # the two balls (80 faces each), and what the fan repair leaves hanging by a vertex
    assert c["components_removed"] >= 2 and 160 <= c["component_faces_removed"] <= 163
    assert c["holes_closed"] >= 1 and c["hole_faces_added"] > 0
    assert out.changed and out.mesh_from_raw is not None and out.mesh is None  # an edit of the raw scan
    m = clean.full_mesh(out, scan)
    welded = trimesh.Trimesh(m.vertices, m.faces, process=False)
    welded.merge_vertices()  # the seam's copies
    edges = np.sort(welded.edges, axis=1)
    _, per_edge = np.unique(edges, axis=0, return_counts=True)
    assert (per_edge == 2).all()  # closed and manifold: no hole, no fan
    assert m.uv is not None and len(m.uv) == len(m.vertices)
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 100.0, rtol=0, atol=2.0)  # no debris
    for word in ("duplicate vertices merged", "components dropped", "holes closed"):
        assert word in out.qa_line


def test_a_hole_longer_than_the_limit_stays_open_and_auto_units_are_guessed():
    scan = punch_hole(_sphere(seam=False), np.array([0.0, 0.0, 100.0]), 30.0)  # rim 31 cm
    assert _run(scan).counts["holes_closed"] == 0
    assert _run(scan, max_hole_m=0.5).counts["holes_closed"] == 1
    auto = dataclasses.replace(scan, unit="auto")  # 200 units across: guessed mm
    out = _run(auto, max_hole_m=0.5)
    assert (
        out.size_unit == "mm"
        and out.size_unit_source.startswith("guessed")
        and out.counts["holes_closed"] == 1
    )
    metres = dataclasses.replace(scan, unit="auto", vertices=scan.vertices / 1000.0)
    assert _run(metres).size_unit == "m"
    wrong = dataclasses.replace(scan, unit="m")  # mm numbers declared m: cleaned as mm
    out = _run(wrong, max_hole_m=0.5)
    assert out.size_unit == "mm" and "m declared" in out.size_unit_source and out.counts["holes_closed"] == 1


def test_two_heads_in_one_file_fail_naming_both_components():
    scan = second_head(_sphere(seam=False), np.array([400.0, 0.0, 0.0]))
    with pytest.raises(StageError) as e:
        _run(scan)
    msg = e.value.message
    assert e.value.code == "E641" and "'ball'" in msg and "ball.obj" in msg
    assert "component 0" in msg and "component 1" in msg and "two heads" in msg
    assert "split the file" in e.value.hint and "second_head_ratio" in e.value.hint
    # a small second part is debris or an accessory, not a head; touching parts are one head
    small = second_head(_sphere(seam=False), np.array([400.0, 0.0, 0.0]))
    n = len(small.vertices) // 2
    small = dataclasses.replace(
        small, vertices=np.concatenate([small.vertices[:n], small.vertices[n:] * 0.5])
    )
    assert _run(small).counts["components_removed"] == 0
    inner = second_head(_sphere(seam=False), np.zeros(3))
    inner = dataclasses.replace(
        inner, vertices=np.concatenate([inner.vertices[:n], inner.vertices[n:] * 0.8])
    )  # a shell inside the head (hair cap, skull): one part
    assert not _run(inner).changed


def test_working_copy_above_the_budget():
    scan = _sphere(subdivisions=5)  # 20,480 faces
    out = _run(scan, face_budget=5000)
    assert not out.changed and out.mesh is None  # nothing to repair: sample keeps the raw scan
    assert out.working is not None and out.n_faces_working <= 5000 and out.n_faces == 20480
    work = clean.scan_for(scan, out, "working")
    assert (
        len(work.faces) == out.n_faces_working and work.uv is not None and len(work.uv) == len(work.vertices)
    )
    assert work.texture is scan.texture and clean.scan_for(scan, out, "full") is scan
    np.testing.assert_allclose(np.linalg.norm(work.vertices, axis=1), 100.0, rtol=0, atol=1.5)
    # uv of the working copy: the seam sides keep their own maps (u < 0.5 on x >= 0 vs mirrored)
    nv = work.vertices[work.faces].mean(1)
    assert np.isfinite(work.uv).all() and (nv[:, 0] > 0).any()
    untextured = dataclasses.replace(scan, uv=None, texture=None)
    assert _run(untextured, face_budget=5000).working.uv is None


def test_save_load_round_trip(tmp_path):
    scan = punch_hole(_sphere(), np.array([0.0, 0.0, 100.0]), 10.0)
    out = _run(scan, face_budget=2000)
    out.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh_from_raw.npz", "output.json", "working.npz"]
    back = clean.Output.load(tmp_path)
    for f in dataclasses.fields(out):
        a, b = getattr(out, f.name), getattr(back, f.name)
        if isinstance(a, clean.Mesh | RawDiff):
            for g in dataclasses.fields(a):
                x, y = getattr(a, g.name), getattr(b, g.name)
                if isinstance(x, str):
                    assert x == y, g.name
                    continue
                assert (x is None and y is None) or (np.array_equal(x, y) and x.dtype == y.dtype), g.name
        else:
            assert a == b, f.name
    assert back.qa_line == out.qa_line


@pytest.mark.parametrize(
    "field, value",
    [
        ("enabled", False),
        ("repair_non_manifold", False),
        ("min_component_ratio", 0.01),
        ("second_head_ratio", 0.8),
        ("max_hole_m", 0.05),
        ("face_budget", 100_000),
    ],
)
def test_every_clean_field_enters_the_key(field, value):
    assert clean.Config(**{field: value}).semantic_dict() != clean.Config().semantic_dict()


def test_unique_rows_matches_numpy():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 4, size=(500, 3)).astype(np.float64)
    first, inv = mr.unique_rows(a)
    assert np.array_equal(a[first][inv], a)
    assert len(first) == len(np.unique(a, axis=0)) and (np.diff(first) > 0).all()


def test_unique_rows_is_exact_under_hash_collisions(monkeypatch):
    """A hash that collides everywhere: the lexsort fallback gives the same answer."""
    rng = np.random.default_rng(1)
    a = rng.integers(0, 5, size=(2000, 3)).astype(np.float64)
    a[:, 2] = rng.random(2000) < 0.5
    want = mr.unique_rows(a)
    monkeypatch.setattr(mr, "row_hash", lambda bits: np.zeros(len(bits), dtype=np.uint64))
    got = mr.unique_rows(a)
    assert np.array_equal(want[0], got[0]) and np.array_equal(want[1], got[1])
    assert np.array_equal(a[got[0]][got[1]], a)
    # first appearance order: row 0 is distinct row 0, and the firsts increase
    assert got[1][0] == 0 and (np.diff(got[0]) > 0).all()
    _, ref_inv = np.unique(a, axis=0, return_inverse=True)
    assert len(np.unique(ref_inv)) == len(got[0])


@pytest.mark.parametrize("seam", [True, False])
def test_holes_closed_on_the_piece_near_them_equal_the_whole_mesh_closed(seam, monkeypatch):
    """pymeshlab sees only the faces near the small holes; the result (vertices, faces and
    their order, sources, wedge uv, counts) is the one of closing the whole mesh, bit for
    bit. Three holes (one on the seam, one on the far side, one too long to close)."""
    from headprep.stages import clean_meshlab as pm

    scan = _sphere(subdivisions=5, seam=seam)
    for centre, r in (([0.0, 0.0, 100.0], 8.0), ([0.0, 100.0, 0.0], 6.0), ([100.0, 0.0, 0.0], 40.0)):
        scan = punch_hole(scan, np.array(centre), r)
    m, _ = pm.repair(scan, True)
    max_rim = 80.0  # the 40 mm hole's rim is ~250 mm: it stays open
    small = [lp for lp in mr.boundary_loops(m.vertices, m.faces) if lp.length <= max_rim]
    assert len(small) == 2
    sel = np.zeros(len(m.faces), dtype=bool)
    for lp in small:
        sel[lp.faces] = True
    seen = []
    real = pm._close_selected
    monkeypatch.setattr(pm, "_close_selected", lambda p, *a: seen.append(len(p.faces)) or real(p, *a))
    c_piece, c_whole = {}, {}
    got = pm.close_holes(m, max_rim, "ball", c_piece)
    want = real(m, sel, small, "ball", c_whole)
    assert seen and seen[0] < len(m.faces) // 10  # the piece near the two rims, not the whole mesh
    assert c_piece == c_whole and c_whole["holes_closed"] == 2 and c_whole["hole_faces_added"] > 0
    for name in ("vertices", "faces", "vid", "fid", "wedge_uv"):
        a, b = getattr(got, name), getattr(want, name)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_a_piece_fill_off_the_small_rims_falls_back_to_the_whole_mesh(monkeypatch):
    """If pymeshlab's result on the piece held a fill with a vertex off the small holes' rim
    faces (say a loop of the piece's own border closed), the whole mesh is closed instead."""
    from headprep.stages import clean_meshlab as pm

    m, _ = pm.repair(punch_hole(_sphere(seam=False), np.array([0.0, 0.0, 100.0]), 8.0), True)
    real = pm._close_selected
    calls = []

    def bogus_on_the_piece(p, sel, small, sid, counts):
        out = real(p, sel, small, sid, counts)
        calls.append(len(p.faces))
        if len(calls) > 1:
            return out
        off = np.flatnonzero(~np.isin(np.arange(len(p.vertices)), p.faces[sel]))[:3]
        return pm.WorkMesh(out.vertices, np.concatenate([out.faces, off[None]]), out.vid,
                           np.concatenate([out.fid, [0.0]]), out.wedge_uv)  # fmt: skip

    monkeypatch.setattr(pm, "_close_selected", bogus_on_the_piece)
    got = pm.close_holes(m, 80.0, "ball", {})
    assert len(calls) == 2 and calls[0] < len(m.faces) and calls[1] == len(m.faces)
    monkeypatch.setattr(pm, "_close_selected", real)
    small = [lp for lp in mr.boundary_loops(m.vertices, m.faces) if lp.length <= 80.0]
    sel = np.isin(np.arange(len(m.faces)), np.concatenate([lp.faces for lp in small]))
    np.testing.assert_array_equal(got.faces, real(m, sel, small, "ball", {}).faces)
