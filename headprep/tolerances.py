"""Named numeric tolerances shared by code and tests (trimesh-style ``tol``)."""

from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    f32: float = 1e-5  # float32 arithmetic
    f64: float = 1e-10  # float64 arithmetic
    px: float = 1e-3  # pixel coordinates
    lbs64: float = 1e-8  # LBS vs smplx in float64 (smplx's 1e-8 Rodrigues epsilon)


TOL = Tolerances()


@dataclass(frozen=True)
class StorageTolerances:
    """What the compact cache storage (issue 16) may change in an array, loaded against
    computed; every other stored array round-trips exactly. Checked in
    tests/core/test_compact_storage.py."""

    depth_rel: float = 2.0**-14  # render depth on a 2^(e-13) grid: error / the largest depth
    #   (+ float32 rounding)
    color_abs: float = 2.0**-12  # sample surf_colors in [0, 1] as float16
    normal_abs: float = 1e-3  # sample surf_normals as float16, renormalised on load (per component)
    winding_abs: float = 2.0**-10  # sample occ_winding as float16 (|w| < 2)
    bary_abs: float = 1.0 / 65535 + 1e-5  # skin-targets barycentrics on a 1/65535 grid (the third
    #   weight is the remainder: two roundings plus the float32 rows' own sum error, 1e-5)
    dist_rel: float = 2.0**-11  # skin-targets distances as float16: relative error
    dist_abs: float = 2.0**-25  # ... and absolute below float16's normal range


STORE = StorageTolerances()
