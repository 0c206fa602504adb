"""clean's compact form: the cleaned mesh as an edit of the raw scan decodes bit-identical
to the mesh clean made, refuses other raw arrays, falls back to the full mesh where it is
no edit, and is a small fraction of the full mesh's file."""

import dataclasses

import numpy as np
import pytest
from clean_cases import add_debris, add_fan, add_unreferenced, duplicate_vertices, punch_hole
from test_clean_stage import _run, _sphere

from headprep.errors import CacheError
from headprep.stages import clean
from headprep.stages.clean_rawdiff import RawDiff, encode


def _damaged(subdivisions=4):
    rng = np.random.default_rng(3)
    scan = punch_hole(_sphere(subdivisions=subdivisions), np.array([0.0, 0.0, 100.0]), 10.0)
    scan = add_debris(scan, np.array([[300.0, 0, 0]]), 2.0)
    scan, _ = duplicate_vertices(scan, 30, rng)
    scan = add_unreferenced(scan, 3)
    scan, _ = add_fan(scan, np.array([0.0, 0.0, -100.0]))
    colours = 0.5 + 0.5 * np.sin(scan.vertices / 7.0)  # per position: seam copies alike (an OBJ's v line)
    return dataclasses.replace(scan, vertex_colors=colours)


def _fields_equal(a, b):
    for name in ("vertices", "faces", "uv", "vertex_colors"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name


@pytest.mark.parametrize("textured", [True, False])
def test_decoded_mesh_is_the_mesh_clean_made(monkeypatch, textured):
    scan = _damaged()
    if not textured:
        scan = dataclasses.replace(scan, uv=None, texture=None)
    compact = _run(scan)
    assert compact.mesh is None and isinstance(compact.mesh_from_raw, RawDiff)
    monkeypatch.setattr(clean, "encode", lambda *a: None)  # the full mesh, stored as it is
    full = _run(scan)
    assert full.mesh is not None and full.mesh_from_raw is None
    _fields_equal(clean.full_mesh(compact, scan), full.mesh)
    # what the stages see: the same scan either way
    _fields_equal(clean.scan_for(scan, compact, "full"), clean.scan_for(scan, full, "full"))
    assert len(compact.mesh_from_raw.extra) >= compact.counts["hole_faces_added"]


def test_colours_that_differ_between_seam_copies_keep_the_full_mesh():
    """clean colours a welded vertex from one raw copy, so a copy whose own colour differs
    makes a vertex no raw vertex has: the mesh is then stored as it is."""
    scan = _damaged()
    scan = dataclasses.replace(scan, vertex_colors=np.random.default_rng(0).random((len(scan.vertices), 3)))
    out = _run(scan)
    assert out.mesh is not None and out.mesh_from_raw is None


def test_other_raw_arrays_are_refused():
    scan = _damaged()
    out = _run(scan)
    moved = scan.vertices.copy()
    moved[0, 0] += 1e-9
    with pytest.raises(CacheError) as e:
        clean.full_mesh(out, dataclasses.replace(scan, vertices=moved))
    assert e.value.code == "E645" and "ball" in e.value.message and "--force" in e.value.hint


def test_a_mesh_that_is_no_edit_of_the_raw_scan_is_stored_whole():
    scan = _damaged()
    out = _run(scan)
    mesh = clean.full_mesh(out, scan)
    shifted = dataclasses.replace(mesh, vertices=mesh.vertices + 1e-6)  # no raw vertex there
    assert encode(shifted, scan, np.arange(len(mesh.faces))) is None
    # a wrong face hint costs space, not correctness: the faces go to extra
    diff = encode(mesh, scan, np.full(len(mesh.faces), -1))
    assert diff is not None and len(diff.extra) == len(mesh.faces)
    _fields_equal(diff.decode(scan), mesh)


def test_the_file_is_a_small_fraction_of_the_mesh(tmp_path, monkeypatch):
    scan = punch_hole(_sphere(subdivisions=6), np.array([0.0, 0.0, 100.0]), 10.0)  # 81,920 faces
    out = _run(scan)
    (tmp_path / "a").mkdir()
    out.save(tmp_path / "a")
    monkeypatch.setattr(clean, "encode", lambda *a: None)
    (tmp_path / "b").mkdir()
    _run(scan).save(tmp_path / "b")
    small = (tmp_path / "a" / "mesh_from_raw.npz").stat().st_size
    big = (tmp_path / "b" / "mesh.npz").stat().st_size
    print("mesh_from_raw.npz", small, "bytes; mesh.npz", big)
    assert small < 0.02 * big, (small, big)
    back = clean.Output.load(tmp_path / "a")
    _fields_equal(clean.full_mesh(back, scan), clean.full_mesh(out, scan))
