"""Host-facing evaluation of the corotated FEM operators (paper eq. 1, 4).

Each function runs the Warp kernels of `kernels/corotated.py` on a `Model` and
returns numpy / scipy objects: forces and energies [N, J], the SPD corotated
stiffness R K_e R^T and the exact tangent -df/dq [N/m], as scipy BSR/CSR
matrices over all 3N DOFs (node-major: 3 * node + axis).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import warp as wp


def _vec_array(model, q):
    return wp.array(np.asarray(q, dtype=model.np_dtype).reshape(-1, 3), dtype=model.vec3, device=model.device)


def _to_scipy(model, values) -> sp.bsr_matrix:
    N = model.num_nodes
    vals = values.numpy().astype(np.float64).reshape(-1, 3, 3)
    return sp.bsr_matrix((vals, model.columns_np, model.offsets_np), shape=(3 * N, 3 * N))


def elastic_forces(model, q, w=None, stiffness=False):
    """Elastic forces at positions q (N, 3) [m].

    Returns dict(f=(N, 3) [N], energy=(T,) [J], rotations=(T, 3, 3)) and, with
    `w` given, Kw = K_co(q) w; with `stiffness=True`, K = K_co(q) as scipy BSR.
    """
    k = model.kernels
    dev = model.device
    x = _vec_array(model, q)
    wv = _vec_array(model, np.zeros((model.num_nodes, 3)) if w is None else w)
    f = wp.zeros(model.num_nodes, dtype=model.vec3, device=dev)
    Kw = wp.zeros_like(f)
    rot = wp.zeros(model.num_tets, dtype=model.mat33, device=dev)
    energy = wp.zeros(model.num_tets, dtype=model.scalar, device=dev)
    blocks = wp.zeros(model.nnzb if stiffness else 1, dtype=model.mat33, device=dev)
    wp.launch(k["corotated_forces"], model.num_tets, device=dev, inputs=[
        x, wv, model.tets, model.Bm, model.vol, model.mu, model.lam, model.polar_iterations,
        model.scalar(0.0), model.scalar(1.0), model.rayleigh_b_tet,  # blocks scaled by 0 b_e + 1: K_co itself
        model.block_index, int(stiffness), f, Kw, rot, energy, blocks])
    out = dict(f=f.numpy().astype(np.float64), energy=energy.numpy().astype(np.float64),
               rotations=rot.numpy().astype(np.float64))
    if w is not None:
        out["Kw"] = Kw.numpy().astype(np.float64)
    if stiffness:
        out["K"] = _to_scipy(model, blocks)
    return out


def corotated_stiffness(model, q) -> sp.bsr_matrix:
    """The SPD corotated stiffness sum_e R K_e R^T at q [N/m] (3N x 3N)."""
    return elastic_forces(model, q, stiffness=True)["K"]


def tangent_stiffness(model, q) -> sp.bsr_matrix:
    """The exact tangent K_tan = -df_el/dq at q [N/m], rotation terms included (may be indefinite)."""
    k = model.kernels
    dev = model.device
    x = _vec_array(model, q)
    blocks = wp.zeros(model.nnzb, dtype=model.mat33, device=dev)
    wp.launch(k["tangent_blocks"], model.num_tets, device=dev, inputs=[
        x, model.tets, model.Bm, model.vol, model.mu, model.lam, model.polar_iterations,
        model.block_index, blocks])
    return _to_scipy(model, blocks)


def cable_forces(model, q, tensions):
    """Cable forces (N, 3) [N] and lengths (m,) [m] at q, from the Warp kernel."""
    dev = model.device
    x = _vec_array(model, q)
    f = wp.zeros(model.num_nodes, dtype=model.vec3, device=dev)
    length = wp.zeros(max(model.num_cables, 1), dtype=model.scalar, device=dev)
    u = wp.array(np.asarray(tensions, dtype=model.np_dtype).reshape(-1), dtype=model.scalar, device=dev)
    if model.num_segments:
        wp.launch(model.cable_kernels["cable_forces"], model.num_segments, device=dev, inputs=[
            x, model.seg_a, model.seg_b, model.seg_cable, model.point_nodes, model.point_weights,
            model.point_rest, u, f, length])
    return f.numpy().astype(np.float64), length.numpy()[: model.num_cables].astype(np.float64)


def mass_matrix(model) -> sp.bsr_matrix:
    """The mass matrix M [kg] (3N x 3N)."""
    return _to_scipy(model, model.M.values)
