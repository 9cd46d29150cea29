"""Isotropic linear-elastic material of the corotated model (SI units)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpsoft.errors import ModelError


@dataclass(frozen=True)
class Material:
    """Young's modulus `young` [Pa], Poisson ratio `poisson` [-] in (-1, 0.5),
    density `density` [kg/m^3]. Each may be a scalar or an array with one value
    per tetrahedron (multi-material robots)."""

    young: float | np.ndarray = 450e3
    poisson: float | np.ndarray = 0.45
    density: float | np.ndarray = 1080.0

    def per_element(self, num_tets: int):
        """(young, poisson, density) as (T,) float64 arrays, validated."""
        out = []
        for name in ("young", "poisson", "density"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.ndim == 0:
                a = np.full(num_tets, float(a))
            if a.shape != (num_tets,):
                raise ModelError(
                    f"Material.{name} must be a scalar or have one value per tetrahedron ({num_tets}); got shape {a.shape}"
                )
            out.append(a)
        young, poisson, density = out
        _check(young, lambda a: np.isfinite(a) & (a > 0), "young", "Young's modulus must be > 0 Pa")
        _check(poisson, lambda a: np.isfinite(a) & (a > -1) & (a < 0.5), "poisson",
               "the Poisson ratio must lie in (-1, 0.5); 0.5 (incompressible) locks linear tetrahedra")
        _check(density, lambda a: np.isfinite(a) & (a > 0), "density", "density must be > 0 kg/m^3")
        return young, poisson, density

    def lame(self, num_tets: int):
        """Lame parameters (mu, lambda) [Pa] per tetrahedron."""
        E, nu, _ = self.per_element(num_tets)
        mu = E / (2.0 * (1.0 + nu))
        lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
        return mu, lam


def _check(a, ok, name, why):
    bad = np.flatnonzero(~ok(a))
    if bad.size:
        where = "" if a.size == 1 or np.all(a == a[0]) else f" at tetrahedra {bad[:5].tolist()}{' ...' if bad.size > 5 else ''}"
        raise ModelError(f"Material.{name} = {a[bad[0]]!r}{where}: {why}")
