"""Training data for stage 1: the per-scan contract, a map-style dataset and the step sampler.

Everything is in the TRAINING frame (FLAME6 = FLAME x 6, template z-range centred,
:func:`headprep.geometry.frames.flame_to_train`) except the FLAME parameters, which keep
their FLAME-frame values (``transl`` in metres; :class:`headprep.model.flame6.Flame6`
converts). Errors: E711 a scan's training data violates the contract.

Determinism: the point draws of an item depend only on ``(scan index, item seed)``, and the
sampler derives the item seeds and the scan order from ``(seed, step)``, so a run resumed
at step s draws exactly what an uninterrupted run draws.
"""

import hashlib
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from headprep.errors import ContractError
from headprep.flame.model import FlameParams
from headprep.model.batch import Stage1Batch

FLAME_SIZES = {
    "betas": 100,
    "expression": 50,
    "global_orient": 3,
    "neck_pose": 3,
    "jaw_pose": 3,
    "leye_pose": 3,
    "reye_pose": 3,
    "transl": 3,
}


@dataclass(frozen=True)
class ScanTrainData:
    """One scan's stage-1 (and stage-2) training data.

    Attributes:
        scan_id: the manifest id.
        occ_points: (N, 3) float32 occupancy sample points, training frame.
        occ_labels: (N,) float32, 1 inside the scan, 0 outside.
        occ_uniform: (N,) bool, True for the uniform-box samples (the rest are near-surface).
        surface_points: (M, 3) float32 surface samples, training frame.
        surface_normals: (M, 3) float32 unit outward normals.
        surface_colors: (M, 3) float32 colours in [0, 1].
        flame: named FLAME parameters (FLAME frame; radians, metres): betas (100,),
            expression (50,), global_orient, neck_pose, jaw_pose, leye_pose, reye_pose,
            transl (3,) each.
        nn_face: (N,) int64 face of the fitted FLAME mesh nearest each occupancy point, or None.
        nn_bary: (N, 3) float32 barycentrics of that nearest surface point, or None.
        nn_dist: (N,) float32 distance to it (training-frame units), or None.
        source_key: identity of the data (upstream cache keys or generator settings);
            part of the run's dataset key.
        view_rgb: (K, S, S, 3) uint8 training views (stage 2), unlit colour, white
            background, or None. View k shows the scan turned by its yaw about the fitted
            root joint: the scan posed with global orientation ``view_global_orient[k]``.
        view_normal: (K, S, S, 3) uint8 normal maps ``0.5 n + 0.5`` (frame of the turned scan), or None.
        view_mask: (K, S, S) bool pixels that see the scan, or None.
        view_global_orient: (K, 3) float64 axis-angle global orientation of each view, or None.
        view_extent: half-width of the orthographic view window (training-frame units).
    """

    scan_id: str
    occ_points: np.ndarray
    occ_labels: np.ndarray
    occ_uniform: np.ndarray
    surface_points: np.ndarray
    surface_normals: np.ndarray
    surface_colors: np.ndarray
    flame: dict[str, np.ndarray]
    nn_face: np.ndarray | None = None
    nn_bary: np.ndarray | None = None
    nn_dist: np.ndarray | None = None
    source_key: str = field(default="")
    view_rgb: np.ndarray | None = None
    view_normal: np.ndarray | None = None
    view_mask: np.ndarray | None = None
    view_global_orient: np.ndarray | None = None
    view_extent: float = 1.0

    def __post_init__(self) -> None:
        N = self.occ_points.shape[0]
        M = self.surface_points.shape[0]
        checks = [
            (self.occ_points.shape == (N, 3) and N > 0, "occ_points (N, 3), N > 0"),
            (self.occ_labels.shape == (N,), "occ_labels (N,)"),
            (self.occ_uniform.shape == (N,) and self.occ_uniform.dtype == bool, "occ_uniform (N,) bool"),
            (np.isin(self.occ_labels, (0.0, 1.0)).all(), "occ_labels in {0, 1}"),
            (np.isfinite(self.occ_points).all(), "finite occ_points"),
            (self.surface_normals.shape == (M, 3) and self.surface_colors.shape == (M, 3), "surface (M, 3)"),
            (
                M == 0 or (self.surface_colors.min() >= 0 and self.surface_colors.max() <= 1),
                "colours in [0, 1]",
            ),
        ]
        for name, size in FLAME_SIZES.items():
            value = self.flame.get(name)
            checks.append((value is not None and np.shape(value) == (size,), f"flame[{name!r}] ({size},)"))
        nn = (self.nn_face, self.nn_bary, self.nn_dist)
        if any(a is not None for a in nn):
            checks.append((all(a is not None for a in nn), "nn_face, nn_bary and nn_dist together"))
            if all(a is not None for a in nn):
                checks.append(
                    (
                        self.nn_face.shape == (N,)
                        and self.nn_bary.shape == (N, 3)
                        and self.nn_dist.shape == (N,),
                        "nn targets per occupancy point",
                    )
                )
        views = (self.view_rgb, self.view_normal, self.view_mask, self.view_global_orient)
        if any(a is not None for a in views):
            checks.append((all(a is not None for a in views), "all four view arrays together"))
            if all(a is not None for a in views):
                K = len(self.view_global_orient)
                S = self.view_rgb.shape[1] if self.view_rgb.ndim == 4 else -1
                rgb, nrm, msk = self.view_rgb, self.view_normal, self.view_mask
                checks += [
                    (rgb.shape == (K, S, S, 3) and rgb.dtype == np.uint8, "view_rgb (K, S, S, 3) uint8"),
                    (nrm.shape == (K, S, S, 3) and nrm.dtype == np.uint8, "view_normal (K, S, S, 3) uint8"),
                    (msk.shape == (K, S, S) and msk.dtype == bool, "view_mask (K, S, S) bool"),
                    (self.view_global_orient.shape == (K, 3), "view_global_orient (K, 3)"),
                ]
        for ok, what in checks:
            if not ok:
                raise ContractError(
                    f"ScanTrainData {self.scan_id!r}: expected {what}",
                    "re-run 'headprep sample' / 'headprep skin-targets' for this scan",
                    code="E711",
                )

    @property
    def has_nn_targets(self) -> bool:
        return self.nn_face is not None

    @property
    def has_views(self) -> bool:
        return self.view_rgb is not None


ScanSource = ScanTrainData | Callable[[], ScanTrainData]


class LazyCache:
    """The ``size`` most recently used values of zero-argument loaders, by key (per process)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._values: OrderedDict = OrderedDict()

    def get(self, key, load: Callable):
        """The value of ``key``: kept, or ``load()`` (then the least recently used beyond ``size`` go)."""
        if key in self._values:
            self._values.move_to_end(key)
        else:
            self._values[key] = load()
            while len(self._values) > self.size:
                self._values.popitem(last=False)
        return self._values[key]

    def keys(self) -> list:
        """The kept keys, least recently used first."""
        return list(self._values)


class Stage1Dataset(Dataset):
    """Map-style dataset over scans; an item key is ``(scan index, item seed)``.

    Args:
        scans: in-memory :class:`ScanTrainData` or zero-argument loaders (lazy, e.g. from the
            cache); lazily loaded scans are kept per process, the ``max_cached`` most
            recently used ones.
        scan_ids: one id per scan (latent-code row order).
        points_near: near-surface points per item.
        points_uniform: uniform-box points per item.
        with_nn: also return the precomputed FLAME targets (every scan must have them).
        source_keys: per-scan data identities for :meth:`key` without loading the scans
            (default: each loaded scan's ``source_key``).
        max_cached: how many lazily loaded scans a process keeps (about 12 MB each at the
            reference sample sizes).
    """

    def __init__(
        self,
        scans: Sequence[ScanSource],
        scan_ids: Sequence[str],
        points_near: int,
        points_uniform: int,
        with_nn: bool = False,
        source_keys: Sequence[str] | None = None,
        max_cached: int = 64,
    ) -> None:
        self.sources = list(scans)
        self.scan_ids = list(scan_ids)
        self.source_keys = list(source_keys) if source_keys is not None else None
        self.points_near, self.points_uniform, self.with_nn = points_near, points_uniform, with_nn
        self.loaded = LazyCache(max_cached)

    @classmethod
    def from_scans(
        cls, scans: Sequence[ScanTrainData], points_near: int, points_uniform: int, with_nn: bool = False
    ) -> "Stage1Dataset":
        return cls(scans, [s.scan_id for s in scans], points_near, points_uniform, with_nn)

    def __len__(self) -> int:
        return len(self.sources)

    def scan(self, i: int) -> ScanTrainData:
        """Scan ``i`` (loaded on first use; least recently used lazy scans are dropped)."""
        src = self.sources[i]
        return src if isinstance(src, ScanTrainData) else self.loaded.get(i, src)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        i, seed = key
        s = self.scan(i)
        rng = np.random.default_rng([seed, i])
        uni = np.flatnonzero(s.occ_uniform)
        near = np.flatnonzero(~s.occ_uniform)
        pick = np.concatenate(
            [
                _draw(rng, near if near.size else uni, self.points_near),
                _draw(rng, uni if uni.size else near, self.points_uniform),
            ]
        )
        item = {
            "index": torch.tensor(i),
            "seed": seed,
            "points": torch.from_numpy(np.asarray(s.occ_points[pick], np.float32)),
            "labels": torch.from_numpy(np.asarray(s.occ_labels[pick], np.float32)),
        }
        item |= {f"flame.{k}": torch.tensor(np.asarray(s.flame[k], np.float64)) for k in FLAME_SIZES}
        if self.with_nn:
            if not s.has_nn_targets:
                raise ContractError(
                    f"scan {s.scan_id!r} has no precomputed FLAME targets",
                    "run 'headprep skin-targets' or set train.flame_targets = 'live'",
                    "E711",
                )
            item |= {
                "nn_face": torch.from_numpy(np.asarray(s.nn_face[pick], np.int64)),
                "nn_bary": torch.from_numpy(np.asarray(s.nn_bary[pick], np.float32)),
                "nn_dist": torch.from_numpy(np.asarray(s.nn_dist[pick], np.float32)),
            }
        return item

    @staticmethod
    def collate(items: list[dict]) -> Stage1Batch:
        """Items -> a batch (the module's :func:`collate`)."""
        return collate(items)

    def key(self) -> str:
        """Dataset key: sha256 over the sorted (scan id, source key) pairs."""
        h = hashlib.sha256()
        for i in sorted(range(len(self)), key=lambda k: self.scan_ids[k]):
            src = self.source_keys[i] if self.source_keys is not None else self.scan(i).source_key
            h.update(f"{self.scan_ids[i]}\0{src}\n".encode())
        return h.hexdigest()


def _draw(rng: np.random.Generator, pool: np.ndarray, n: int) -> np.ndarray:
    """n indices from pool, without replacement when the pool is large enough."""
    return rng.choice(pool, size=n, replace=pool.size < n)


def collate(items: list[dict]) -> Stage1Batch:
    """Stack dataset items into a :class:`Stage1Batch` (FLAME parameters float64 on CPU).

    The batch seed is the first item's seed; ``item_seeds`` keeps every item's (per-scan
    loss-side randomness).
    """
    stack = lambda k: torch.stack([it[k] for it in items])  # noqa: E731
    flame = FlameParams(**{k: stack(f"flame.{k}") for k in FLAME_SIZES})
    has_nn = "nn_face" in items[0]
    return Stage1Batch(
        index=stack("index"),
        points=stack("points"),
        labels=stack("labels"),
        flame=flame,
        seed=int(items[0]["seed"]),
        item_seeds=tuple(int(it["seed"]) for it in items),
        nn_face=stack("nn_face") if has_nn else None,
        nn_bary=stack("nn_bary") if has_nn else None,
        nn_dist=stack("nn_dist") if has_nn else None,
    )


class StepSampler(Sampler):
    """Per-step batches of item keys, a pure function of ``(seed, step)``.

    The global stream is epoch after epoch, each a permutation (seeded by ``(seed, epoch)``)
    of every scan repeated ``passes_per_epoch`` times; step s takes the global batch
    ``[s G, (s + 1) G)`` (G = batch_size x world_size) and this rank its slice of it. Item
    seeds depend on the position in the global batch, so N processes with batch b draw
    exactly the items of one process with batch N b.

    Args:
        n_scans: scans in the dataset.
        batch_size: scans per step per process.
        passes_per_epoch: visits of every scan per epoch.
        seed: run seed.
        start_step, end_step: steps [start, end) to yield.
        rank, world_size: this process in the data-parallel group.
    """

    def __init__(
        self,
        n_scans: int,
        batch_size: int,
        passes_per_epoch: int,
        seed: int,
        start_step: int,
        end_step: int,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        self.n, self.batch_size, self.passes, self.seed = n_scans, batch_size, passes_per_epoch, seed
        self.start, self.end, self.rank, self.world = start_step, end_step, rank, world_size
        self._perm_cache: dict[int, np.ndarray] = {}

    @property
    def epoch_length(self) -> int:
        return self.n * self.passes

    def steps_per_epoch(self) -> float:
        return self.epoch_length / (self.batch_size * self.world)

    def epoch_of(self, step: int) -> int:
        """Epoch of the first item of global batch ``step``."""
        return (step * self.batch_size * self.world) // self.epoch_length

    def _item(self, i: int) -> int:
        epoch, pos = divmod(i, self.epoch_length)
        if epoch not in self._perm_cache:
            self._perm_cache = {
                epoch: np.random.default_rng([self.seed, epoch]).permutation(self.epoch_length)
            }
        return int(self._perm_cache[epoch][pos] % self.n)

    def batch(self, step: int) -> list[tuple[int, int]]:
        """Item keys of this rank at ``step``."""
        slot = self.rank * self.batch_size  # position in the global batch: the same for any world size
        first = step * self.batch_size * self.world + slot
        return [
            (self._item(first + j), step_seed(self.seed, step, 0, slot + j)) for j in range(self.batch_size)
        ]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for step in range(self.start, self.end):
            yield self.batch(step)

    def __len__(self) -> int:
        return max(0, self.end - self.start)


def step_seed(seed: int, step: int, rank: int = 0, slot: int = 0) -> int:
    """A 63-bit seed from (run seed, step, rank, slot)."""
    digest = hashlib.sha256(f"{seed}:{step}:{rank}:{slot}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1
