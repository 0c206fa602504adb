"""Stage-2 training items: surface samples plus one training view's pixels per scan and step.

An item key is ``(scan index, item seed)`` as in stage 1 (the same
:class:`~headprep.train.dataset.StepSampler` drives both), so a resumed run draws exactly
what an uninterrupted one draws. Per item: ``surface_points`` random surface samples
(points, normals, colours), one random view k and its supervised pixels, i.e. those the
scan covers (``view_mask``) and that have a precomputed canonical point. With
``pixels_per_view = 0`` every such pixel is used, padded to ``S^2`` rows with weight 0 (the
reference's full image); otherwise that many are drawn (with replacement when fewer exist).
Each item also carries the view's supervised fraction of its S^2 pixels and the min / max of
the scan's surface colours (the reference-code objective's whole-image mean and min-max
colour normalisation, :mod:`headprep.model.losses_fine`).
"""

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from headprep.flame.model import FlameParams
from headprep.model.batch import Stage2Batch
from headprep.train.dataset import FLAME_SIZES, LazyCache, Stage1Dataset
from headprep.train.precompute import Correspondences

CorrSource = Correspondences | Callable[[], Correspondences]


class Stage2Dataset(Dataset):
    """Map-style dataset over the scans of ``base`` with their correspondences.

    Args:
        base: the scans (must carry training views).
        correspondences: per scan, loaded or a zero-argument loader (kept ``max_cached``).
        surface_points: surface samples per item.
        pixels_per_view: supervised pixels per item (0: all, padded to S^2).
        max_cached: lazily loaded correspondence sets kept per process.
    """

    def __init__(
        self,
        base: Stage1Dataset,
        correspondences: Sequence[CorrSource],
        surface_points: int,
        pixels_per_view: int,
        max_cached: int = 64,
    ) -> None:
        self.base = base
        self.sources = list(correspondences)
        self.surface_points, self.pixels_per_view = surface_points, pixels_per_view
        self.loaded = LazyCache(max_cached)

    def __len__(self) -> int:
        return len(self.base)

    @property
    def scan_ids(self) -> list[str]:
        return self.base.scan_ids

    def key(self) -> str:
        return self.base.key()

    @staticmethod
    def collate(items: list[dict]) -> Stage2Batch:
        """Items -> a batch (the module's :func:`collate2`)."""
        return collate2(items)

    def correspondences(self, i: int) -> Correspondences:
        src = self.sources[i]
        return src if isinstance(src, Correspondences) else self.loaded.get(i, src)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        i, seed = key
        s = self.base.scan(i)
        corr = self.correspondences(i)
        rng = np.random.default_rng([seed, i, 2])
        M = len(s.surface_points)
        surf = rng.choice(M, size=self.surface_points, replace=M < self.surface_points)
        k = int(rng.integers(len(s.view_global_orient)))
        pix, pts = corr.view(k)
        keep = s.view_mask[k].reshape(-1)[pix]
        pix, pts = pix[keep], pts[keep]
        S2 = corr.size * corr.size
        n = S2 if self.pixels_per_view == 0 else self.pixels_per_view
        weight = np.zeros(n, np.float32)
        if self.pixels_per_view == 0:
            take = np.arange(len(pix))
        elif len(pix):
            take = rng.choice(len(pix), size=n, replace=len(pix) < n)
        else:
            take = np.zeros(0, np.int64)
        rows = np.zeros(n, np.int64)
        canon = np.zeros((n, 3), np.float32)
        rows[: len(take)], canon[: len(take)], weight[: len(take)] = pix[take], pts[take], 1.0
        rgb = s.view_rgb[k].reshape(-1, 3)[rows].astype(np.float32) / 255.0
        nrm = 2.0 * s.view_normal[k].reshape(-1, 3)[rows].astype(np.float32) / 255.0 - 1.0
        item = {
            "index": torch.tensor(i),
            "surf_points": torch.from_numpy(np.asarray(s.surface_points[surf], np.float32)),
            "surf_normals": torch.from_numpy(np.asarray(s.surface_normals[surf], np.float32)),
            "surf_colors": torch.from_numpy(np.asarray(s.surface_colors[surf], np.float32)),
            "view_orient": torch.from_numpy(np.array(s.view_global_orient[k], np.float64)),
            "pix_canonical": torch.from_numpy(canon),
            "pix_rgb": torch.from_numpy(rgb),
            "pix_normal": torch.from_numpy(nrm),
            "pix_weight": torch.from_numpy(weight),
            "pix_coverage": torch.tensor(len(pix) / S2, dtype=torch.float32),
            "surf_color_range": torch.tensor(_color_range(s.surface_colors), dtype=torch.float32),
        }
        item |= {f"flame.{k}": torch.tensor(np.asarray(s.flame[k], np.float64)) for k in FLAME_SIZES}
        return item


def _color_range(colors: np.ndarray) -> tuple[float, float]:
    """(min, max) over all channels of a scan's surface colours ((0, 1) when there are none)."""
    if len(colors) == 0:
        return 0.0, 1.0
    return float(np.min(colors)), float(np.max(colors))


def collate2(items: list[dict]) -> Stage2Batch:
    """Stack stage-2 items into a :class:`Stage2Batch` (FLAME parameters float64 on CPU)."""
    stack = lambda k: torch.stack([it[k] for it in items])  # noqa: E731
    return Stage2Batch(
        index=stack("index"),
        flame=FlameParams(**{k: stack(f"flame.{k}") for k in FLAME_SIZES}),
        surf_points=stack("surf_points"),
        surf_normals=stack("surf_normals"),
        surf_colors=stack("surf_colors"),
        view_orient=stack("view_orient"),
        pix_canonical=stack("pix_canonical"),
        pix_rgb=stack("pix_rgb"),
        pix_normal=stack("pix_normal"),
        pix_weight=stack("pix_weight"),
        pix_coverage=stack("pix_coverage"),
        surf_color_range=stack("surf_color_range"),
    )
