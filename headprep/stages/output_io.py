"""One way to store a stage ``Output``: by its dataclass fields, shapes checked on the way in.

An Output is a frozen dataclass that inherits :class:`StageOutput`. ``save(dir)`` writes

- ``output.json``: every field that is not an array (tuples as lists) plus the version under
  ``VERSION_KEY``, and what :meth:`StageOutput.encode` adds (derived keys such as QA lines,
  frames and storage notes, which ``load`` ignores);
- ``artifact.npz`` (:func:`headprep.artifacts.save_npz` with ``npz_options()``): every array
  field, after :meth:`StageOutput.encode` has put them in their compact codecs;
- one file per field named in ``SIDECARS`` (:class:`ImageStack`, :class:`Png`,
  :class:`MeshFile`): images and meshes kept in their own formats;
- what :meth:`StageOutput.write_extras` writes (QA pictures, PLYs): for people, never read.

A field whose value is None is not stored; ``load`` gives it its default (or None).
``load(dir)`` reads the same files back: the version must be ``VERSION`` or one of ``READS``
(older layouts :meth:`StageOutput.decode` still turns into the fields), and the Output is
built again, so its checks run on every load. Any failure there (another version, a field
of the wrong shape) is the coded ``[E202]`` of a corrupt cache entry.

Shapes: array fields are annotated with jaxtyping shapes (``UInt8[np.ndarray, "v s s 3"]``);
:func:`check_arrays` (run first in ``__post_init__``) checks every array field against its
annotation with beartype, in one jaxtyping context, so a dimension named in two fields must
agree; a mismatch is ``[E301]`` naming the field.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import jaxtyping
import numpy as np
from beartype.door import is_bearable

from headprep.artifacts import load_npz, read_image_stack, read_json, save_npz, write_image_stack, write_json
from headprep.errors import CacheError, ContractError
from headprep.imaging.qa import read_png, write_png

OUTPUT_JSON = "output.json"
ARTIFACT_NPZ = "artifact.npz"


# ---------------------------------------------------------------------------- sidecar files


@dataclass(frozen=True)
class ImageStack:
    """A (V, H, W, 3) uint8 field as one lossless image (:func:`write_image_stack`),
    ``<field>.webp``; V is the length of the array field ``like`` (as decoded)."""

    like: str

    def write(self, dir: Path, name: str, value: np.ndarray) -> None:
        write_image_stack(dir, name, value)

    def read(self, dir: Path, name: str, arrays: dict) -> np.ndarray:
        return read_image_stack(dir, name, len(arrays[self.like]))


@dataclass(frozen=True)
class Png:
    """An (H, W, 3) uint8 field as the PNG ``file`` at zlib ``level``; no file: None."""

    file: str
    level: int = 1

    def write(self, dir: Path, name: str, value: np.ndarray) -> None:
        write_png(dir / self.file, value, self.level)

    def read(self, dir: Path, name: str, arrays: dict) -> np.ndarray | None:
        return read_png(dir / self.file) if (dir / self.file).is_file() else None


@dataclass(frozen=True)
class MeshFile:
    """A mesh field (a class with ``save(path)`` / ``load(path)``) as ``<field>.npz``;
    no file: None."""

    mesh_cls: type

    def write(self, dir: Path, name: str, value) -> None:
        value.save(dir / f"{name}.npz")

    def read(self, dir: Path, name: str, arrays: dict):
        path = dir / f"{name}.npz"
        return self.mesh_cls.load(path) if path.is_file() else None


# ---------------------------------------------------------------------------- the base class


class StageOutput:
    """Base of the stage Outputs (frozen dataclasses): ``save(dir)`` / ``load(dir)`` by
    fields and the shape checks (module docstring)."""

    STAGE: ClassVar[str]  # stage name, for messages
    VERSION: ClassVar[int]  # of the stored layout; bump when it changes
    VERSION_KEY: ClassVar[str] = "version"  # its key in output.json
    READS: ClassVar[tuple[int, ...]] = ()  # older layouts load() still reads (decode())
    SIDECARS: ClassVar[dict[str, Any]] = {}  # field -> ImageStack | Png | MeshFile
    NPZ: ClassVar[dict] = {}  # save_npz options of artifact.npz

    def __post_init__(self) -> None:
        check_arrays(self)
        self.check()

    def check(self) -> None:
        """The Output's own contract beyond array shapes (values, ranges); ContractError."""

    @classmethod
    def array_fields(cls) -> tuple[str, ...]:
        """The fields annotated with an array shape, in order."""
        return tuple(_array_hints(cls))

    # -- hooks
    def encode(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        """Put ``arrays`` (field -> array) in their stored form and add derived keys to
        ``meta`` (output.json), in place."""

    @classmethod
    def decode(cls, arrays: dict[str, np.ndarray], meta: dict, version: int) -> None:
        """Undo :meth:`encode` in place (``version``: VERSION or one of READS)."""

    def npz_options(self) -> dict:
        return dict(self.NPZ)

    def write_extras(self, dir: Path) -> None:
        """Files for people (QA pictures, PLYs), never read back."""

    # -- I/O
    def save(self, dir: Path) -> None:
        dir = Path(dir)
        arrays, meta = {}, {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if f.name in self.SIDECARS:
                self.SIDECARS[f.name].write(dir, f.name, value)
            elif isinstance(value, np.ndarray):
                arrays[f.name] = value
            else:
                meta[f.name] = list(value) if isinstance(value, tuple) else value
        self.encode(arrays, meta)
        meta[self.VERSION_KEY] = self.VERSION
        if arrays:
            save_npz(dir / ARTIFACT_NPZ, arrays, **self.npz_options())
        write_json(dir / OUTPUT_JSON, meta)
        self.write_extras(dir)

    @classmethod
    def load(cls, dir: Path):
        dir = Path(dir)
        meta = read_json(dir / OUTPUT_JSON)
        version = meta.pop(cls.VERSION_KEY, None)
        if version != cls.VERSION and version not in cls.READS:
            raise _corrupt(cls, dir, f"layout version {version!r}, this headprep reads {cls.VERSION}")
        arrays = dict(load_npz(dir / ARTIFACT_NPZ)) if (dir / ARTIFACT_NPZ).is_file() else {}
        cls.decode(arrays, meta, version)
        values = {}
        for f in dataclasses.fields(cls):
            if f.name in arrays:  # (a sidecar field of an older layout too)
                values[f.name] = arrays[f.name]
            elif f.name in cls.SIDECARS:
                values[f.name] = cls.SIDECARS[f.name].read(dir, f.name, arrays)
            elif f.name in meta:
                v = meta[f.name]
                values[f.name] = tuple(v) if isinstance(v, list) else v
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                values[f.name] = None
        try:
            return cls(**values)
        except ContractError as exc:
            raise _corrupt(cls, dir, exc.message) from exc


def _corrupt(cls, dir: Path, why: str) -> CacheError:
    return CacheError(
        "E202",
        f"cached {cls.STAGE!r} output in {dir} does not match its contract: {why}",
        f"move it aside with 'headprep cache verify --fix' or rerun 'headprep {cls.STAGE} --force'",
    )


# ---------------------------------------------------------------------------- shape checks


def check_arrays(out) -> None:
    """Every array field of the dataclass ``out`` against its jaxtyping annotation (dtype and
    shape; a dimension named twice must agree), in field order; ContractError E301 naming
    the first field that does not match (as ``<STAGE>.<class>.<field>``)."""
    cls = type(out)
    checked: list[tuple[str, object]] = []
    with jaxtyping.jaxtyped("context"):
        for name, hint in _array_hints(cls).items():
            value = getattr(out, name)
            if not is_bearable(value, hint):
                scan = getattr(out, "scan_id", None)
                why = f"expected {_hint_text(hint)}, got {_value_text(value)}"
                with jaxtyping.jaxtyped("context"):  # fine alone: a size disagrees with a field before
                    alone = is_bearable(value, hint)
                if alone:
                    mine = _dim_names(hint)
                    shared = [n for n, h in checked if _dim_names(h) & mine and getattr(out, n) is not None]
                    why += f", a size that disagrees with {', '.join(shared)}"
                raise ContractError(
                    f"{cls.STAGE}.{cls.__name__}.{name}{f' of scan {scan!r}' if scan else ''}: {why}",
                    f"this is a bug in the {cls.STAGE} stage (or a corrupt cache entry); report it",
                )
            checked.append((name, hint))


@functools.cache
def _array_hints(cls) -> dict[str, object]:
    """field -> annotation, for the fields annotated with a jaxtyping array type."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if _arrays_of(hints[f.name])}


def _arrays_of(hint) -> list:
    """The jaxtyping array types in ``hint`` (itself, or the members of a union)."""
    if isinstance(hint, type) and issubclass(hint, jaxtyping.AbstractArray):
        return [hint]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        return [a for arg in typing.get_args(hint) for a in _arrays_of(arg)]
    return []


def _dim_names(hint) -> set[str]:
    """The named (not fixed) dimensions of an annotation, e.g. {"v", "s"} of "v s s 3"."""
    return {d for a in _arrays_of(hint) for d in a.dim_str.split() if not d.isdigit()}


def _hint_text(hint) -> str:
    parts = []
    for a in _arrays_of(hint):
        dtype = a.dtypes[0] if len(a.dtypes) == 1 else a.dtype.__name__.lower()
        parts.append(f"{dtype} ({a.dim_str})")
    if type(None) in typing.get_args(hint):
        parts.append("None")
    return " or ".join(parts)


def _value_text(value) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {value.shape}"
    return type(value).__name__
