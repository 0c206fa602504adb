"""Named numeric tolerances shared by code and tests (trimesh-style ``tol``)."""

from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    f32: float = 1e-5  # float32 arithmetic
    f64: float = 1e-10  # float64 arithmetic
    px: float = 1e-3  # pixel coordinates
    lbs64: float = 1e-8  # LBS vs smplx in float64 (smplx's 1e-8 Rodrigues epsilon)


TOL = Tolerances()
