"""Experimental: the step matrix summed by gathering instead of atomics (kernels/corotated.py
gather_blocks): one thread per nonzero 3x3 block sums the tetrahedra that touch it, for large
batches whose 16 atomics per tet are most of the assembly's time on a GPU. The same matrix as
the default assembly to rounding. Not yet measured end to end on a GPU.

    ImplicitEuler(model, assembly=GatherAssembly())   # or Simulator(..., assembly=GatherAssembly())
"""
from __future__ import annotations

import copy

import numpy as np
import warp as wp


class GatherAssembly:
    """The gather assembly (see the module docstring); no options."""

    name = "gather"

    def bind(self, integrator):
        """A copy bound to one ImplicitEuler: the (tet, local pair) of each nonzero block, in order."""
        bound = copy.copy(self)
        m = bound.model = integrator.model
        bound.integrator = integrator
        bi = m.block_index.numpy().ravel()  # entry 16 e + 4 j + k: block of (tets[e, j], tets[e, k])
        order = np.argsort(bi, kind="stable").astype(np.int32)
        offsets = np.concatenate([[0], np.cumsum(np.bincount(bi, minlength=m.nnzb))]).astype(np.int32)
        bound.contrib = wp.array(order, dtype=wp.int32, device=m.device)
        bound.contrib_offsets = wp.array(offsets, dtype=wp.int32, device=m.device)
        return bound

    def assemble(self, h):
        """The step matrix's blocks from the element rotations the force kernel just wrote (mass
        and fixed nodes included)."""
        m, s = self.model, self.integrator
        S = m.scalar
        wp.launch(m.kernels["gather_blocks"], m.nnzb, device=m.device, inputs=[
            m.M.values, S(h), m.rayleigh_a, m.rayleigh_b_tet, self.contrib_offsets, self.contrib,
            m.Bm, m.vol, m.mu, m.lam, s.rot, m.block_row, m.block_col, m.fixed, s.A.values])
