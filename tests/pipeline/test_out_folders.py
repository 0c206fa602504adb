"""Issue 15, class 5: ``export ganhead --out`` and ``demo --out`` never clobber a user's
folder, a re-export leaves no stale scan behind, and a crash mid-export leaves no
half-written scan folder."""

import json

import pytest
from robust_helpers import run_cli

from headprep.errors import HeadprepError
from headprep.out_folder import MARKER, TEMP_PREFIX

pytestmark = pytest.mark.slow


def _export(manifest, cache, out, *extra):
    return run_cli(
        "export", "ganhead", "--config", "pipelines/demo.toml", "--manifest", str(manifest),
        "--cache", str(cache), "--out", str(out), "--allow-standin", *extra,
    )  # fmt: skip


def _visible(folder):
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


def test_export_refuses_a_user_folder_and_a_file(tmp_path):
    (tmp_path / "m.csv").write_text("scan_id,mesh\n")
    user = tmp_path / "mine"
    user.mkdir()
    (user / "faceverse.csv").write_text("id,dataset\nmy_scan,faceverse\n")
    res = _export(tmp_path / "m.csv", tmp_path / "cache", user)
    assert res.returncode == 1 and "[E905]" in res.stderr and "--overwrite" in res.stderr, res.stderr
    assert (user / "faceverse.csv").read_text() == "id,dataset\nmy_scan,faceverse\n"
    assert not (user / MARKER).exists()
    (tmp_path / "a_file").write_text("x")
    res = _export(tmp_path / "m.csv", tmp_path / "cache", tmp_path / "a_file")
    assert res.returncode == 1 and "[E906]" in res.stderr and "Traceback" not in res.stderr, res.stderr
    demo_made = tmp_path / "demo_made"
    demo_made.mkdir()
    (demo_made / MARKER).write_text(json.dumps({"made_by": "headprep", "command": "demo"}))
    (demo_made / "manifest.csv").write_text("scan_id,mesh\n")
    res = _export(tmp_path / "m.csv", tmp_path / "cache", demo_made)
    assert res.returncode == 1 and "[E905]" in res.stderr and "headprep demo" in res.stderr, res.stderr


def test_export_overwrite_then_reexport_leaves_no_stale_scan(demo2, reference_cache, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "faceverse.csv").write_text("id,dataset\nmy_scan,faceverse\n")
    (out / "notes.txt").write_text("my notes")
    res = _export(demo2 / "manifest.csv", reference_cache, out, "--overwrite")
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "faceverse.csv").read_text().splitlines() == [
        "id,dataset,flame_source,flame_model",
        "demo000,faceverse,standin,standin-seed0",
        "demo001,faceverse,standin,standin-seed0",
    ]
    assert (out / "notes.txt").read_text() == "my notes"  # --overwrite replaces, never deletes
    marker = json.loads((out / MARKER).read_text())
    assert marker["command"] == "export ganhead" and marker["scans"] == ["demo000", "demo001"]
    assert marker["files"] == ["export_info.json", "faceverse.csv"]

    (out / "demo000" / "stray.txt").write_text("from an older export")
    only0 = tmp_path / "only0.csv"  # the same dataset, one scan (its #root= line confirmed by --root)
    lines = (demo2 / "manifest.csv").read_text().splitlines()
    only0.write_text(
        "\n".join([f"#root={demo2}", lines[0], *[ln for ln in lines[1:] if ln.startswith("demo000,")]])
    )
    res = _export(only0, reference_cache, out, "--root", str(demo2))  # no --overwrite: the folder is ours
    assert res.returncode == 0, res.stdout + res.stderr
    assert _visible(out) == ["demo000", "export_info.json", "faceverse.csv", "notes.txt"]
    assert not (out / "demo000" / "stray.txt").exists()  # the scan folder was replaced, not merged
    assert (out / "faceverse.csv").read_text().splitlines() == [
        "id,dataset,flame_source,flame_model",
        "demo000,faceverse,standin,standin-seed0",
    ]
    assert json.loads((out / MARKER).read_text())["scans"] == ["demo000"]
    assert not list(out.glob(f"{TEMP_PREFIX}*"))


def test_crash_mid_export_leaves_no_half_written_scan(demo2, reference_cache, tmp_path, monkeypatch):
    import headprep.export.run as export_run
    from headprep.pipeline.config import load_config
    from headprep.pipeline.runner import select_rows
    from headprep.scan.manifest import read_manifest

    cfg = load_config("pipelines/demo.toml")
    m = read_manifest(demo2 / "manifest.csv")
    rows = select_rows(m)
    out = tmp_path / "out"
    real = export_run.write_scan_obj
    calls = []

    def dies_on_the_second_scan(scan, folder, name):
        calls.append(name)
        if len(calls) == 2:
            (folder / "half.obj").write_text("v 0 0")  # part of the folder is on disk
            raise RuntimeError("killed")
        return real(scan, folder, name)

    monkeypatch.setattr(export_run, "write_scan_obj", dies_on_the_second_scan)
    with pytest.raises(RuntimeError, match="killed"):
        export_run.export_ganhead(cfg, m, reference_cache, rows, out, allow_standin=True)
    assert _visible(out) == ["demo000"]  # the first scan complete, no trace of the second, no csv
    assert (out / "demo000" / "demo000.obj").is_file()
    assert not list(out.glob(f"{TEMP_PREFIX}*"))
    # a process killed outright leaves its hidden temporary folder: the next export removes it
    (out / f"{TEMP_PREFIX}demo001-x" / "demo001").mkdir(parents=True)
    monkeypatch.setattr(export_run, "write_scan_obj", real)
    res = export_run.export_ganhead(cfg, m, reference_cache, rows, out, allow_standin=True)
    assert res.done == ["demo000", "demo001"] and not res.failed and not res.left_out
    assert _visible(out) == ["demo000", "demo001", "export_info.json", "faceverse.csv"]
    assert not list(out.glob(f"{TEMP_PREFIX}*"))


def test_demo_refuses_a_folder_with_a_users_manifest(tmp_path):
    from headprep.demo.build import build_demo

    out = tmp_path / "work"
    out.mkdir()
    (out / "manifest.csv").write_text("scan_id,mesh\nmine,mine.obj\n")
    res = run_cli("demo", "--out", str(out), "--scans", "1", "--build-only")
    assert res.returncode == 1 and "[E905]" in res.stderr and "--overwrite" in res.stderr, res.stderr
    assert (out / "manifest.csv").read_text() == "scan_id,mesh\nmine,mine.obj\n"
    with pytest.raises(HeadprepError) as e:
        build_demo(out, n_scans=1)
    assert e.value.code == "E905"
    (tmp_path / "f").write_text("x")
    res = run_cli("demo", "--out", str(tmp_path / "f"), "--build-only")
    assert res.returncode == 1 and "[E906]" in res.stderr and "Traceback" not in res.stderr, res.stderr

    build_demo(out, n_scans=1, overwrite=True)  # the user asked for it
    assert "demo000" in (out / "manifest.csv").read_text()
    build_demo(out, n_scans=1)  # now marked as the demo's folder: a rerun needs no --overwrite
    assert json.loads((out / MARKER).read_text())["command"] == "demo"
    legacy = tmp_path / "legacy"  # a demo folder from before the marker existed
    build_demo(legacy, n_scans=1)
    (legacy / MARKER).unlink()
    build_demo(legacy, n_scans=1)
    assert (legacy / MARKER).is_file()
