"""Dataset manifests (``data_manifests/README.md`` documents the CSV schema).

A manifest is a CSV with one row per scan. Paths are relative to the dataset root; a path
that leaves the root (``..``, absolute, or a symlink pointing out) is refused with E111.

The root is ``--root`` when given, else the manifest's folder. A ``#root=PATH`` first line
may only *narrow* it (PATH must lie inside that root; it then becomes the root): a
manifest can never widen what it reads (E111 with the next step).

Scan ids name cache and export folders, so they are checked when the manifest is read
(E112): letters, digits, ``_``, ``-``, ``.``; not starting with ``.`` (so never ``.`` or
``..``); at most :data:`SCAN_ID_MAX` characters. The adapters (``glob``, ``faceverse``)
only generate ids that pass (:func:`safe_scan_id`).
"""

from __future__ import annotations

import csv
import hashlib
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from headprep.errors import InputError
from headprep.scan.load import MESH_SUFFIXES, path_inside
from headprep.scan.units import DECLARABLE

COLUMNS = (
    "scan_id",
    "subject",
    "expression",
    "mesh",
    "texture",
    "unit",
    "split",
    "sha256",
    "tags",
    "up",
    "forward",
)
REQUIRED = ("scan_id", "mesh")
SCAN_ID_MAX = 120  # characters; with the key folders, cache paths stay far below NAME_MAX / PATH_MAX
_ID_CHARS = re.compile(r"[A-Za-z0-9_.\-]+")
_SHA256 = re.compile(r"[0-9a-f]{64}")
AXES = {f"{s}{a}" for s in "+-" for a in "xyz"}
FACEVERSE_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
FACEVERSE_EXCLUDED_SUBJECTS = ("101",)  # wears a hat; GANHead trains on 2,289 of 2,310 scans


@dataclass(frozen=True)
class ScanRow:
    """One manifest row.

    Attributes:
        scan_id: unique id (file-system safe).
        subject / expression: dataset labels (FaceVerse ``NNN_EE``).
        mesh / texture: paths relative to the dataset root ('' = from the MTL).
        unit: mm, cm, dm, m, in, or auto (found from the face; the default).
        split: train / val / test / exclude.
        sha256: of the mesh file ('' = not pinned; checked with the key, E113).  tags: ';'-separated.
        up / forward: scan axes such as +y / +z ('' = unknown; landmarks probes them).
    """

    scan_id: str
    mesh: str
    subject: str = ""
    expression: str = ""
    texture: str = ""
    unit: str = "auto"
    split: str = "train"
    sha256: str = ""
    tags: str = ""
    up: str = ""
    forward: str = ""


@dataclass
class Manifest:
    rows: list[ScanRow]
    root: Path
    path: Path | None = None
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def resolve(self, row: ScanRow, which: str = "mesh") -> Path | None:
        """Absolute path of a row's mesh or texture, refusing paths outside the root."""
        rel = getattr(row, which)
        if not rel:
            return None
        return resolve_inside(self.root, rel, row.scan_id)

    def sorted_rows(self) -> list[ScanRow]:
        return sorted(self.rows, key=lambda r: r.scan_id)


def scan_id_problem(sid: str) -> str | None:
    """Why ``sid`` cannot be a scan id (None when it can)."""
    if not sid:
        return "is empty"
    if len(sid) > SCAN_ID_MAX:
        return f"is {len(sid)} characters long (at most {SCAN_ID_MAX})"
    if not _ID_CHARS.fullmatch(sid):
        return "has characters other than letters, digits, '_', '-' and '.'"
    if sid.startswith("."):
        return "starts with '.' ('.', '..' and hidden names would leave or hide its folders)"
    return None


def check_scan_id(sid: str, where: str = "") -> None:
    """E112 unless ``sid`` is a valid scan id (see the module docstring)."""
    problem = scan_id_problem(sid)
    if problem:
        raise InputError(
            "E112",
            f"{where + ': ' if where else ''}scan_id {sid[:160]!r} {problem}",
            f"use at most {SCAN_ID_MAX} letters, digits, '_', '-', '.', not starting with '.'",
        )


def safe_scan_id(text: str) -> str:
    """A valid scan id made from ``text`` (a relative path or a file stem): other characters
    become ``_``, a leading ``.`` becomes ``_``, and a name longer than :data:`SCAN_ID_MAX`
    keeps its start plus 16 hex digits of the sha256 of ``text`` (so it stays unique)."""
    sid = re.sub(r"[^A-Za-z0-9_.\-]", "_", text) or "_"
    if sid.startswith("."):
        sid = "_" + sid[1:]
    if len(sid) > SCAN_ID_MAX:
        sid = sid[: SCAN_ID_MAX - 17] + "-" + hashlib.sha256(text.encode()).hexdigest()[:16]
    return sid


def resolve_inside(root: Path, rel: str, scan_id: str) -> Path:
    p = Path(rel)
    hint = "manifest paths must be relative to the dataset root and stay inside it"
    if p.is_absolute() or ".." in p.parts:
        raise InputError("E111", f"scan {scan_id!r}: path {rel!r} escapes the dataset root {root}", hint)
    full = root / p
    try:
        full.resolve().relative_to(root.resolve())
    except ValueError:
        raise InputError(
            "E111",
            f"scan {scan_id!r}: path {rel!r} resolves outside the dataset root {root} (symlink?)",
            hint,
        ) from None
    return full


def read_manifest(path: str | Path, root: str | Path | None = None) -> Manifest:
    """Read and validate a manifest CSV (E112 on malformed rows or bad scan ids, E111 when a
    ``#root=`` line would widen the root: see the module docstring)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:  # missing, a folder, unreadable, a name too long, ...
        raise InputError(
            "E112",
            f"manifest {path} "
            + ("not found" if isinstance(exc, FileNotFoundError) else f"unreadable ({exc.strerror})"),
            "build one with 'headprep manifest glob ROOT PATTERN --out FILE.csv'",
        ) from exc
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(
            "E112",
            f"manifest {path} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})",
            "save the CSV as UTF-8",
        ) from exc
    declared_root = None
    with open(path, newline="", encoding="utf-8") as fh:
        first = fh.readline()
        if first.startswith("#root="):
            declared_root = Path(first[len("#root=") :].strip())
            if not declared_root.is_absolute():
                declared_root = path.parent / declared_root
        else:
            fh.seek(0)
        reader = csv.DictReader(fh)
        header = reader.fieldnames or []
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise InputError(
                "E112",
                f"manifest {path}: missing column(s) {missing}",
                f"columns: {', '.join(COLUMNS)} (see data_manifests/README.md)",
            )
        unknown = [c for c in header if c not in COLUMNS]
        if unknown:
            raise InputError(
                "E112", f"manifest {path}: unknown column(s) {unknown}", f"columns: {', '.join(COLUMNS)}"
            )
        rows, seen = [], set()
        for i, rec in enumerate(reader, start=3 if declared_root is not None else 2):
            rec = {k: (v or "").strip() for k, v in rec.items() if k}
            sid = rec.get("scan_id", "")
            check_scan_id(sid, f"manifest {path} line {i}")
            if sid in seen:
                raise InputError("E112", f"manifest {path} line {i}: duplicate scan_id {sid!r}", "")
            seen.add(sid)
            unit = rec.get("unit") or "auto"
            if unit not in DECLARABLE:
                raise InputError(
                    "E112",
                    f"manifest {path} line {i}: scan {sid!r} unit {unit!r}",
                    f"one of {', '.join(DECLARABLE)} (auto: found from the face; the default)",
                )
            for ax in ("up", "forward"):
                if rec.get(ax) and rec[ax] not in AXES:
                    raise InputError(
                        "E112",
                        f"manifest {path} line {i}: scan {sid!r} {ax}={rec[ax]!r}",
                        "axes are +x, -x, +y, -y, +z, -z",
                    )
            if rec.get("sha256"):
                rec["sha256"] = rec["sha256"].lower()
                if not _SHA256.fullmatch(rec["sha256"]):
                    raise InputError(
                        "E112",
                        f"manifest {path} line {i}: scan {sid!r} sha256 {rec['sha256']!r} is not 64 hex "
                        "digits",
                        "leave the cell empty or put the mesh file's sha256 (sha256sum FILE)",
                    )
            rows.append(ScanRow(**{k: rec[k] for k in COLUMNS if k in rec and rec[k] != ""} | {"unit": unit}))
    return Manifest(rows, _dataset_root(path, root, declared_root), path)


def _dataset_root(path: Path, root: str | Path | None, declared: Path | None) -> Path:
    """``--root`` (or the manifest's folder), narrowed by the ``#root=`` line if it has one."""
    limit = Path(root) if root else path.parent
    if declared is None:
        return limit
    if not path_inside(declared, limit):
        what = f"--root {limit}" if root else f"the manifest's folder {limit}"
        raise InputError(
            "E111",
            f"manifest {path}: its '#root={declared}' line points outside {what}",
            f"a manifest may only narrow its dataset root: pass --root {declared} on the command "
            "line to read that folder" + ("" if root else ", or move the manifest into that folder"),
        )
    return declared


def manifest_root_note(out: str | Path, root: str | Path) -> str:
    """What to tell the user after writing a manifest for ``root`` at ``out``: '' when its
    ``#root=`` line works without --root (the root lies inside the manifest's folder)."""
    out, root = Path(out), Path(root)
    if path_inside(root, out.parent):
        return ""
    return (
        f"{out} lies outside the dataset root {root.resolve()}: pass --root {root.resolve()} "
        "to the commands that read it (a manifest may only narrow its root, never widen it)"
    )


def write_manifest(rows: list[ScanRow], out: str | Path, root: str | Path | None = None) -> Path:
    """Write a manifest; when ``root`` is not the output's folder a ``#root=`` first line
    records it (absolute), so later commands find the files without ``--root``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as fh:
        if root is not None and Path(root).resolve() != out.parent.resolve():
            fh.write(f"#root={Path(root).resolve()}\n")
        w = csv.DictWriter(fh, fieldnames=COLUMNS, lineterminator="\n")
        w.writeheader()
        for r in sorted(rows, key=lambda r: r.scan_id):
            w.writerow(asdict(r))
    return out


def _sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while b := fh.read(1 << 20):
            h.update(b)
    return h.hexdigest()


def glob_manifest(
    root: str | Path,
    pattern: str,
    unit: str = "auto",
    hash_files: bool = True,
    up: str = "",
    forward: str = "",
) -> Manifest:
    """One row per file matching ``pattern`` under ``root`` (scan_id = the relative path
    without suffix, '/' as '__', made safe by :func:`safe_scan_id`)."""
    root = Path(root)
    rows, seen = [], set()
    for p in sorted(root.glob(pattern)):
        if not p.is_file() or not p.name.lower().endswith(MESH_SUFFIXES):
            continue
        rel = p.relative_to(root)
        sid = safe_scan_id(str(rel.with_suffix("")).replace("/", "__"))
        if sid in seen:  # two paths that sanitise alike: the later one gets its path's hash
            sid = sid[: SCAN_ID_MAX - 17] + "-" + hashlib.sha256(str(rel).encode()).hexdigest()[:16]
        seen.add(sid)
        resolve_inside(root, str(rel), sid)
        rows.append(
            ScanRow(
                scan_id=sid,
                mesh=str(rel),
                unit=unit,
                sha256=_sha(p) if hash_files else "",
                up=up,
                forward=forward,
            )
        )
    return Manifest(rows, root)


def faceverse_manifest(root: str | Path, hash_files: bool = False) -> Manifest:
    """FaceVerse: ``<root>/<NNN_EE>/<NNN_EE>.obj`` (GANHead's layout) or ``<root>/NNN_EE.obj``.

    Subject 101 wears a hat: its rows get split ``exclude`` (GANHead leaves it out).
    Units and axes are not documented by FaceVerse: unit is ``auto`` (found from the face by
    the landmarks stage, :mod:`headprep.scan.units`) and axes are empty (render probes them).
    Meshes: OBJ, PLY, GLB and glTF named ``NNN_EE``.
    """
    root = Path(root)
    rows, skipped, listed = [], [], {}
    candidates = sorted(
        {p for ext in FACEVERSE_SUFFIXES for p in (*root.glob(f"*/*{ext}"), *root.glob(f"*{ext}"))}
    )
    for p in candidates:
        m = re.fullmatch(r"(\d{3})_(\d{2})", p.stem)
        if not m:
            skipped.append((str(p.relative_to(root)), "name is not NNN_EE"))
            continue
        subject, expr = m.groups()
        rel = p.relative_to(root)
        if p.stem in listed:  # both layouts hold this scan
            skipped.append((str(rel), f"scan {p.stem} already listed as {listed[p.stem]}"))
            continue
        listed[p.stem] = str(rel)
        tex = next((t for t in (p.with_suffix(".jpg"), p.with_suffix(".png")) if t.is_file()), None)
        split = "exclude" if subject in FACEVERSE_EXCLUDED_SUBJECTS else "train"
        tags = "faceverse;hat" if split == "exclude" else "faceverse"
        rows.append(
            ScanRow(
                scan_id=p.stem,
                mesh=str(rel),
                subject=subject,
                expression=expr,
                texture=str(tex.relative_to(root)) if tex else "",
                unit="auto",
                split=split,
                sha256=_sha(p) if hash_files else "",
                tags=tags,
            )
        )
    return Manifest(rows, root, skipped=skipped)
