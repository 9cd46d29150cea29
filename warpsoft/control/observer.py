r"""Reduced observer + reduced feedback, certified on the full-order augmented sampled loop.

The loop that runs at the control step h (the simulator's dt), linearised at the equilibrium
(deviations: x = (v, d) of the free DOFs, u - u0, y - y0):

    plant     T x_{k+1} = x_k + h B u_k,         T = I - h A       (implicit Euler, u held)
    sensors   y_k = C x_k                                          (lin.C, p x 2n)
    observer  xi_{k+1} = A_d xi_k + B_d u_k + G (y_k - C_r xi_k)
    control   u_k = L xi_k                                         (L: the state feedback's gain)

The observer's model is the reduced model of the projection V = blkdiag(Vv, Vd), W = blkdiag(Wv,
Wd) (W^T V = I): A_r = W^T A V, B_r = W^T B (warpsoft.control.design.reduced_model, M^-1 applied
to a few columns only), C_r = C V, discretised as the plant is: A_d = (I - h A_r)^-1,
B_d = h (I - h A_r)^-1 B_r. All of them are small (r x r, r x m, p x r) and dense.

The error and its equation. With e = xi - W^T x (the estimate's error in the reduced
coordinates), u = L W^T x + L e, so with w = x_{k+1}

    T w = J x + h B L e,            J = I + h B L W^T,
    e_{k+1} = N (x, e, w),          N = [G C + F W^T,  F,  -W^T],   F = A_d + B_d L - G C_r.

On the step's pairs, N z = N_Z z := N z + Q^-1 Z W^T (T w - J x - h B L e) for any r x r Z (a
Finsler multiplier of the error equation). Z = Q A_d gives
e_{k+1} = (A_d - G C_r) e + G C (I - V W^T) x - h A_d W^T A (I - V W^T) w: the error is driven by
what the basis leaves out only (zero for an invariant, e.g. modal, subspace); with Z = 0 the
estimate's W^T x_{k+1} and the model's prediction A_d W^T x_k must cancel through the inequality
instead, which the trunk's modal basis showed to be infeasible at every rate. Z is a design
unknown (and saved: the check needs it).

Certificate. V(x, e) = x^T P x + e^T Q e, P the state feedback's Lyapunov member
(warpsoft.control.lyapunov), Q > 0 (r x r). V(x_{k+1}, e_{k+1}) < rho^2 V(x_k, e_k),
rho^2 = exp(-lambda h), on all pairs of one step follows (Finsler, the multiplier [0; 0; -P] on the
plant's constraint [-J, -h B L, T] z = 0, as in warpsoft.control.sampled) from

    Psi_aug = [[-rho^2 P, 0, J^T P], [0, -rho^2 Q, h (P B L)^T], [P J, h P B L, -P + h sym(P A)]]
              + N_Z^T Q N_Z  <  0,

and, by a Schur complement with Y = Q G (r x p), from the LMI, affine in (Q, Y, Z),

    [[Psi_aug - N_Z^T Q N_Z, (Q N_Z)^T], [Q N_Z, -Q]] < 0,
    Q N_Z = [Y C + (E - Z) W^T,  E,  (Z - Q) W^T - h Z W^T A],    E = Q F_0 - Y C_r - h Z W^T B L,

F_0 = A_d + B_d L. Order its rows (x, w | e, s), s the Schur complement's r rows. The (x, w) block
is the state feedback's sampled matrix Psi(L) at rho: it is < 0 at every rate up to the state
feedback's certified one (Psi grows with lambda only through -rho^2 P), so the observer's rate is
at most the state feedback's. Its coupling to (e, s) lives in fixed columns:

    x rows: [0, C^T Y^T + W (E - Z)^T]              in span [C^T, W];
    w rows: [h P B L, W (Z - Q)^T - h A^T W Z^T]    in span [P B, W, A^T W];

so coupling = U Theta with U = blkdiag([C^T, W], [P B, W, A^T W]) (4n x k, k = p + r + m + 2r) and

    Theta = [[0, Y^T], [0, (E - Z)^T], [h L, 0], [0, (Z - Q)^T], [0, -h Z^T]]   (k x 2r, affine),

while the (e, s) block, which does not pass through the big one, is

    D = [[-rho^2 Q, E^T], [E, -Q]].

A^T W = [-D M^-1 W_v + W_d; -K M^-1 W_v] and W^T B = W_v^T M^-1 H^T take M^-1 on r columns only.
Haynsworth: the (4n + 2r) LMI holds iff Psi(L) < 0 and D - Theta^T R Theta < 0, R = U^T Psi(L)^-1 U
(k x k, R <= 0). One sparse factorisation of Psi_0 (in the coordinates x = a + b, w = b of
sampled.py: U' = [[U_x, 0], [U_x, U_w]] there) gives R_0 = U'^T Psi_0'^-1 U' (refined solves); the
feedback Psi(L)' = Psi_0' + U' C_L U'^T (C_L: h L between the P B and the x-side W columns, both
already in U') gives R = R_0 (I + C_L R_0)^-1 (push-through: no inverse of R_0 or C_L, so U may be
rank deficient). With -R = F_R^T F_R the condition is the small LMI

    [[D, (F_R Theta)^T], [F_R Theta, -I]] < 0        (size 2r + rank R <= 2r + k),

solved by cvxpy + Clarabel in scaled coordinates (AugmentedCondition.sdp). G = Q^-1 Y.

The independent check (:func:`certify_output_feedback`) re-assembles the condition from the
observer's matrices as they are (F, N and Z W^T [-J, -h B L, T] as explicit 2n-row blocks, no U or
Theta; P A from P[:, v] M^-1 [-D, -K] + P[:, d] [I, 0]): -Psi(L) > 0 by inertia.pd_minus_feedback
(sparse LDL^T inertia count plus the bordered low-rank feedback update), then the small Schur
complement -D - B^T (-Psi(L))^-1 B > 0 with the explicit 4n x 2r coupling B, solved through the
lifted factorisation with a Woodbury border for the feedback, refined once on the whole operator,
and decided against an error bound. For small models it is cross-checked by the dense augmented
loop z = (x, xi) built from the simulator's step matrices E, F, G (lyapunov.sampled_system): its
spectral radius and the rate of V along it (a certificate may not claim more than the dense truth).

The steady-state Kalman gain of the reduced discrete model (:func:`kalman_observer`) is the
baseline; it is certified at the largest rate its full-order loop passes (the same small SDP over
(Q, Z) with Y = Q G fixed) or refused. Sensors that make (A_d, C_r) unobservable are refused
(:class:`warpsoft.errors.Unobservable` names the modes). The observer records dt and its sensors
(names, signature); :func:`check_observer` refuses it for another dt or other sensors.
The derivation is in docs/theory.md ("Output feedback: a reduced observer").
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpsoft.control import lmi, sampled
from warpsoft.control.design import Certificate, _jsonable, _proj_parts, reduced_model
from warpsoft.control.inertia import _U, _unit_scale, factor_symmetric, pd_minus_feedback
from warpsoft.control.lyapunov import Lyapunov, sampled_system, system_matrices
from warpsoft.errors import CertificateFailed, InvalidEps, LMIInfeasible, ModelError, Undecided, Unobservable

__all__ = ["OutputFeedback", "AugmentedCondition", "design_observer", "kalman_observer",
           "certify_output_feedback", "check_observer", "discrete_reduced_model", "unobservable_modes",
           "dense_augmented_loop"]

KIND = "output feedback (sampled)"
FALLBACK_BACKOFFS = (0.7, 0.5, 0.3)


# ----------------------------------------------------------------------------------------------
# The object
# ----------------------------------------------------------------------------------------------
@dataclass
class OutputFeedback:
    """u_k = u0 + L xi_k,  xi_{k+1} = A_d xi_k + B_d (u_k - u0) + G (y_k - y0 - C_r xi_k).

    xi: the reduced coordinates (W^T x, x = (v - 0, q - q0) of the free DOFs); y: the sensors'
    readings (SI units, lin.output_names order). Matrices plain numpy: A_d (r x r), B_d (r x m),
    C_r (p x r), G (r x p), L (m x r), W and V (2n x r). ``dt`` [s]: the step the observer runs at
    and its certificate is for; ``output_names`` / ``sensor_signature``: the sensors it was designed
    for (:func:`check_observer`). ``lyapunov``: the state feedback's member P (Lyapunov.as_dict()).
    ``Q``: the error weight of V(x, e) = x^T P x + e^T Q e and ``Z`` the error equation's multiplier
    of the proof (module docstring; None if unknown: the check then searches them). ``kind``: "lmi"
    (designed) or "kalman" (the baseline).
    """

    A_d: np.ndarray
    B_d: np.ndarray
    C_r: np.ndarray
    G: np.ndarray
    L: np.ndarray
    u0: np.ndarray
    y0: np.ndarray
    W: np.ndarray
    V: np.ndarray
    dt: float
    lyapunov: dict
    certificate: Certificate | None = None
    Q: np.ndarray | None = None
    Z: np.ndarray | None = None
    output_names: list | None = None
    sensor_signature: str | None = None
    kind: str = "lmi"
    info: dict = field(default_factory=dict)

    @property
    def r(self):
        return self.A_d.shape[0]

    @property
    def m(self):
        return self.B_d.shape[1]

    @property
    def p(self):
        return self.C_r.shape[0]

    def lyapunov_member(self):
        """The state feedback's Lyapunov member P of V (a :class:`Lyapunov`)."""
        return Lyapunov(**self.lyapunov)

    def initial_estimate(self, x=None):
        """xi_0 = W^T x (x = (v, d), 2n), or 0 (the equilibrium) when x is None."""
        return np.zeros(self.r) if x is None else self.W.T @ np.asarray(x, float)

    def tensions(self, xi):
        """u_k = u0 + L xi_k [N]."""
        return self.u0 + self.L @ np.asarray(xi, float)

    def update(self, xi, y):
        """xi_{k+1} from xi_k and the reading y_k (the reading at the start of step k)."""
        xi = np.asarray(xi, float)
        y = np.asarray(y, float).reshape(self.p)
        return self.A_d @ xi + self.B_d @ (self.L @ xi) + self.G @ (y - self.y0 - self.C_r @ xi)

    def feedback_for(self, simulator, **options):
        """The observer in `simulator`'s loop as per-step device kernels (so that ``simulator.run(T,
        tensions=ofb)`` runs it): a :class:`warpsoft.control.output_feedback.ObserverFeedback`; options (xi0,
        u_min, u_max, noisy, history) go to it. Refused (ModelError) for another dt or other sensors."""
        from warpsoft.control.output_feedback import ObserverFeedback

        return ObserverFeedback(simulator, self, **options)


def check_observer(ofb, dt, output_names=None, sensor_signature=None):
    """Refuse (ModelError) an observer run at another step or on other sensors than it was designed
    and certified for: its A_d, B_d and certificate belong to its dt, its G and C_r to its sensors."""
    if not (np.isfinite(dt) and dt > 0):
        raise ModelError(f"the sampling time must be a finite number > 0 [s] (got {dt!r})")
    if abs(float(dt) - ofb.dt) > 1e-9 * ofb.dt:
        raise ModelError(f"this observer runs at dt = {ofb.dt:g} s (its discrete model and certificate are for that "
                         f"step), and the loop steps at dt = {float(dt):g} s: design it for this dt "
                         "(design_controller(..., dt=) and design_observer)")
    if output_names is not None and ofb.output_names is not None and list(output_names) != list(ofb.output_names):
        raise ModelError(f"this observer was designed for the outputs {ofb.output_names}, and the robot's are "
                         f"{list(output_names)}: its gain G and C_r do not apply; design it for these sensors")
    if output_names is not None and ofb.output_names is None and len(output_names) != ofb.p:
        raise ModelError(f"this observer reads {ofb.p} outputs, and the robot has {len(output_names)}")
    if (sensor_signature is not None and ofb.sensor_signature is not None
            and sensor_signature != ofb.sensor_signature):
        raise ModelError(f"this observer was designed for sensors with signature {ofb.sensor_signature}, and the "
                         f"robot's are {sensor_signature} (same names, other attachment): design it for these sensors")


# ----------------------------------------------------------------------------------------------
# The reduced model, the outputs, observability
# ----------------------------------------------------------------------------------------------
def _V_W(proj):
    Vv, Vd, Wv, Wd = _proj_parts(proj)
    n, rv, rd = Vv.shape[0], Vv.shape[1], Vd.shape[1]
    V = np.zeros((2 * n, rv + rd))
    W = np.zeros_like(V)
    V[:n, :rv], V[n:, rv:] = Vv, Vd
    W[:n, :rv], W[n:, rv:] = Wv, Wd
    return V, W, rv


def discrete_reduced_model(lin, proj, h):
    """(A_d, B_d): the reduced model A_r = W^T A V, B_r = W^T B stepped by implicit Euler at h [s]:
    A_d = (I - h A_r)^-1, B_d = h (I - h A_r)^-1 B_r (the same discretisation as the plant's)."""
    sampled_system(lin, h)                       # validates h
    Ar, Br = reduced_model(lin, proj)
    T = np.eye(Ar.shape[0]) - h * Ar
    return np.linalg.solve(T, np.eye(Ar.shape[0])), h * np.linalg.solve(T, Br)


def _outputs(lin, C):
    """(C dense p x 2n, output names or None, sensor signature or None) of the model / the given C."""
    n = system_matrices(lin)[0].shape[0]
    names = signature = None
    if C is None:
        C = getattr(lin, "C", None)
        if C is None:
            raise ValueError("the model has no output matrix: pass C= (p x 2n over x = (v, d)) or add sensors to the "
                             "robot (docs/sensors.md)")
        names = getattr(lin, "output_names", None)
        signature = (getattr(lin, "info", None) or {}).get("sensor_signature")
    C = C.toarray() if sp.issparse(C) else np.asarray(C, float)
    if C.ndim != 2 or C.shape[1] != 2 * n or C.shape[0] < 1:
        raise ValueError(f"C must be p x 2n = p x {2 * n} (the outputs over x = (v, d) of the {n} free DOFs), got "
                         f"shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError("C has non-finite entries")
    if names is not None and len(names) != C.shape[0]:
        names = None
    return C, (None if names is None else list(names)), signature


def unobservable_modes(A_d, C_r, h=None, tol=1e-8, coordinate_names=None, row_scale=None):
    """The modes of A_d that C_r does not see (PBH): for each eigenvalue mu of A_d, the smallest
    singular value of [A_d - mu I; C_hat] relative to max(||A_d||, 1), C_hat = diag(1 / row_scale)
    C_r (row_scale: what each output would read at most, e.g. ||C_i|| ||V||, so that an output
    blind to the basis is a zero row and not amplified rounding; default each row's own norm).
    Below `tol` the mode is unobservable. Returns a list of dicts (eigenvalue mu, its continuous
    equivalent s = (1 - 1/mu) / h when h is given, the sigma, the reduced coordinates the mode lives
    on), empty if (A_d, C_r) is observable."""
    A_d, C_r = np.asarray(A_d, float), np.atleast_2d(np.asarray(C_r, float))
    r = A_d.shape[0]
    nrm = np.linalg.norm(C_r, axis=1) if row_scale is None else np.asarray(row_scale, float)
    live = nrm > 0
    Ch = C_r[live] / nrm[live, None]
    scale = max(np.linalg.norm(A_d, 2), 1.0)
    mus, X = np.linalg.eig(A_d)
    names = coordinate_names or [f"xi[{i}]" for i in range(r)]
    out = []
    seen = []
    for mu, x in zip(mus, X.T):
        if mu.imag != 0 and any(abs(mu.conjugate() - s) <= 1e-12 * scale for s in seen):
            continue                                 # report a complex pair once
        Mpbh = np.vstack([A_d - mu * np.eye(r), Ch.astype(complex)])
        sig = float(np.linalg.svd(Mpbh, compute_uv=False)[-1]) / scale
        if sig < tol:
            seen.append(mu)
            w = np.abs(x) / np.abs(x).max()
            coords = [names[i] for i in np.flatnonzero(w > 0.1)]
            d = dict(eigenvalue=complex(mu), sigma=sig, coordinates=coords)
            if h is not None and mu != 0:
                d["continuous"] = complex((1.0 - 1.0 / mu) / h)
            out.append(d)
    return out


def _require_observable(A_d, C_r, h, rv, C, V):
    r = A_d.shape[0]
    names = [f"v{i + 1}" for i in range(rv)] + [f"d{i + 1}" for i in range(r - rv)]
    modes = unobservable_modes(A_d, C_r, h, coordinate_names=names,
                               row_scale=np.linalg.norm(C, axis=1) * np.linalg.norm(V, 2))
    if not modes:
        return
    desc = "; ".join(
        f"mu = {m['eigenvalue'].real:.6g}{m['eigenvalue'].imag:+.6g}j"
        + (f" (s = {m['continuous'].real:.4g}{m['continuous'].imag:+.4g}j 1/s)" if "continuous" in m else "")
        + f" on {', '.join(m['coordinates'])}" for m in modes)
    raise Unobservable(f"the sensors do not see {len(modes)} mode(s) of the reduced model (A_d, C_r = C V): {desc}. "
                       "No observer gain can estimate them, so the design refuses: add a sensor that moves with these "
                       "modes (a marker where they have displacement) or change the basis", modes)


# ----------------------------------------------------------------------------------------------
# The augmented condition and its exact small reduction (design side)
# ----------------------------------------------------------------------------------------------
@dataclass
class Reduction:
    """The reduction at one rate: R_h = diag(1/su) R diag(1/su) (R = U'^T Psi(L)'^-1 U', k x k),
    F_R with -R_h = F_R^T F_R; `ok` False (with `reason`) when Psi(L) is not < 0 there."""

    lam: float
    rho2: float
    ok: bool
    reason: str
    R_h: np.ndarray | None = None
    F_R: np.ndarray | None = None
    details: dict = field(default_factory=dict)


def plant_projections(lin, W):
    """(A^T W, W^T B) of the full model, with A = [[-M^-1 D, -M^-1 K], [I, 0]], B = [M^-1 H^T; 0]:
    A^T W = [-D M^-1 W_v + W_d; -K M^-1 W_v], W^T B = W_v^T M^-1 H^T (W_v, W_d: W's v and d rows;
    M^-1 applied to W's r columns by one sparse factorisation)."""
    M, K, D, H = system_matrices(lin)
    n = M.shape[0]
    W = np.asarray(W, float)
    MiW = spla.splu(M.tocsc()).solve(np.ascontiguousarray(W[:n]))
    return np.vstack([-(D @ MiW) + W[n:], -(K @ MiW)]), np.asarray(H @ MiW).T


class AugmentedCondition:
    """The augmented sampled condition of one state feedback (L, P, W, h), sensors C and reduced
    model (A_d, B_d, C_r): the exact reduction to a (2r + k) LMI in (Q, Y, Z) (module docstring)."""

    def __init__(self, lin, lyap, h, W, L, C, A_d, B_d, C_r):
        self.lin, self.lyap, self.h = lin, lyap, float(h)
        self.W, self.L, self.C = np.asarray(W, float), np.atleast_2d(np.asarray(L, float)), np.asarray(C, float)
        self.A_d, self.B_d, self.C_r = (np.asarray(a, float) for a in (A_d, B_d, C_r))
        self.r, self.m, self.p = self.W.shape[1], self.L.shape[0], self.C.shape[0]
        self.F0 = self.A_d + self.B_d @ self.L
        self.cond = sampled.sampled_condition(lin, lyap, h, self.W)
        self.ATW, WB = plant_projections(lin, self.W)
        self.hBL = self.h * WB @ self.L                                # h W^T B L (r x r)
        PB = lyap.PB(lin)
        n2 = self.W.shape[0]
        p, r, m = self.p, self.r, self.m
        Ux = np.hstack([self.C.T, self.W])
        Uw = np.hstack([PB, self.W, self.ATW])
        self.U = np.block([[Ux, np.zeros((n2, m + 2 * r))], [Ux, Uw]])  # U' in the (a, b) coordinates
        self.k = self.U.shape[1]
        self.iC, self.iWx = np.arange(p), p + np.arange(r)
        self.iPB, self.iWw, self.iAW = p + r + np.arange(m), p + r + m + np.arange(r), p + 2 * r + m + np.arange(r)
        self.CL = np.zeros((self.k, self.k))                            # Psi(L)' = Psi_0' + U' C_L U'^T
        self.CL[np.ix_(self.iPB, self.iWx)] = self.h * self.L
        self.CL[np.ix_(self.iWx, self.iPB)] = self.h * self.L.T
        self.q_scale = None                  # the SDP's scale of Q, from its last solution

    def rho2(self, lam):
        return math.exp(-lam * self.h)

    # ---------------------------------------------------------------- one factorisation per rate
    def reduce(self, lam):
        """Factor Psi_0' at lam and form R (module docstring). Returns a :class:`Reduction`."""
        rho2 = self.rho2(lam)
        try:
            f = factor_symmetric(self.cond.phi(lam))
        except Undecided as e:
            return Reduction(lam, rho2, False, f"Psi_0 undecided: {e}")
        if f.zero:
            return Reduction(lam, rho2, False, "Psi_0 is singular at this rate")
        Uh = f.scale[:, None] * self.U
        su = np.linalg.norm(Uh, axis=0)
        su = np.where(su > 0, su, 1.0)
        Uh = Uh / su
        X, corr = f.refined_solve(Uh)
        R0 = Uh.T @ X
        R0 = 0.5 * (R0 + R0.T)
        Ch = su[:, None] * self.CL * su[None, :]
        Rh = R0 @ np.linalg.solve(np.eye(self.k) + Ch @ R0, np.eye(self.k))
        Rh = 0.5 * (Rh + Rh.T)
        w, Vr = np.linalg.eigh(Rh)
        tol = 64 * self.k * _U * np.abs(w).max()
        red = Reduction(lam, rho2, True, "ok", Rh, None, dict(su=su, refinement=corr, R_eigs=w.tolist(),
                                                              pivots_pos=f.pos, pivots_neg=f.neg))
        if np.any(w > tol):
            red.ok, red.reason = False, (f"U^T Psi(L)^-1 U has {int(np.sum(w > tol))} positive eigenvalue(s): Psi(L) "
                                         "is not negative definite at this rate (above the state feedback's)")
            return red
        keep = -w > tol
        red.F_R = np.sqrt(-w[keep])[:, None] * Vr[:, keep].T
        return red

    # ---------------------------------------------------------------- the blocks, numerically
    def blocks(self, Q, Y, Z, rho2, lib=np):
        """(Theta, D) of the module docstring for Q (r x r), Y = Q G (r x p) and the multiplier Z
        (r x r); numpy arrays, or cvxpy expressions with lib=cvxpy (affine in Q, Y, Z)."""
        r, p, m = self.r, self.p, self.m
        E = Q @ self.F0 - Y @ self.C_r - Z @ self.hBL                   # the e column of Q N_Z
        Ex = E - Z                                                      # x rows: Y C + (E - Z) W^T
        O = lambda a, b: np.zeros((a, b))  # noqa: E731
        bmat = np.block if lib is np else lib.bmat
        Th = bmat([[O(p, r), Y.T], [O(r, r), Ex.T], [self.h * self.L, O(m, r)], [O(r, r), (Z - Q).T],
                   [O(r, r), -self.h * Z.T]])
        D = bmat([[-rho2 * Q, E.T], [E, -Q]])
        return Th, D

    def small_matrix(self, red, Q, Y, Z):
        """D - Theta^T R Theta (2r x 2r, unscaled): < 0 iff the (4n + 2r) LMI holds (given red.ok)."""
        Th, D = self.blocks(np.asarray(Q, float), np.asarray(Y, float), np.asarray(Z, float), red.rho2)
        T = red.details["su"][:, None] * Th
        S = D - T.T @ red.R_h @ T
        return 0.5 * (S + S.T)

    # ---------------------------------------------------------------- the small SDP
    def sdp(self, red, G=None, q_max=1e4, rescale=2):
        """The deepest point of the small LMI: maximise t with [[D, (F_R Theta)^T], [F_R Theta, -I]]
        << -t I (scaled), t <= 1, Q_hat <= q_max I, over (Q, Y, Z); with G given, Y = Q G and (Q, Z)
        are the unknowns.

        Scaling: Q = Dq Q_hat Dq, Y = Dq Y_hat diag(1 / sc) and the congruence Dq^-1 on the (e, s)
        rows. Dq is the scale of the last solution's Q (first: the one that gives the quadratic term
        Q R_WW Q of D - Theta^T R Theta a unit diagonal), so that Q_hat is near the identity and the
        depth t weighs the (e, s) rows and the -I rows alike; a solution whose Q_hat strays more than
        10x from it is re-solved in its own scale (`rescale` times at most); a failure in the carried
        scale is retried in the first one. sc gives Y R_CC Y^T a
        unit diagonal; Z = Dq Z_hat Dq like Q. Returns (t, Q, Y, Z, status); t = -inf when the solver
        fails."""
        su = red.details["su"]
        dR = np.sqrt(np.maximum(-np.diag(red.R_h), 1e-12 * np.abs(red.R_h).max()))
        sc = su[self.iC] * dR[self.iC]
        fresh = 1.0 / (su[self.iWw] * dR[self.iWw])
        dq = self.q_scale if self.q_scale is not None else fresh
        for _ in range(rescale + 1):
            t, Q, Y, Z, status, Qh = self._sdp(red, dq, sc, G=G, q_max=q_max)
            if (Q is None or not t > 0) and dq is not fresh:
                dq = fresh                   # the last solution's scale did not serve here: start afresh
                t, Q, Y, Z, status, Qh = self._sdp(red, dq, sc, G=G, q_max=q_max)
            if Q is None or not t > 0:
                return t, Q, Y, Z, status
            dh = np.diag(Qh)
            self.q_scale = dq * np.sqrt(np.maximum(dh, 1e-300))
            if np.all((dh > 0.1) & (dh < 10.0)):
                break
            dq = self.q_scale
        return t, Q, Y, Z, status

    def min_gain(self, red, Q, Z, tau, G_ref):
        """The smallest ||G||_F with the small LMI << -tau I (scaled as by :meth:`sdp`) at fixed Q
        and Z (the deepest point's, whose gain is G_ref): convex in G once Q is fixed. Returns
        (G, status); G None on failure."""
        su = red.details["su"]
        dR = np.sqrt(np.maximum(-np.diag(red.R_h), 1e-12 * np.abs(red.R_h).max()))
        dq = np.sqrt(np.diag(Q))
        _, _, Y, _, status, _ = self._sdp(red, dq, su[self.iC] * dR[self.iC], Qfix=Q, Zfix=Z, tau=tau,
                                          g_ref=max(float(np.linalg.norm(G_ref)), 1e-300))
        return (None if Y is None else np.linalg.solve(Q, Y)), status

    def _sdp(self, red, dq, sc, G=None, Qfix=None, Zfix=None, tau=None, q_max=1e4, g_ref=1.0):
        import cvxpy as cp

        r, p = self.r, self.p
        su = red.details["su"]
        Dq = np.diag(dq)
        Qh = Gv = Yh = None
        if Qfix is not None:                        # min_gain: Q and Z fixed, G = Q^-1 Y the unknown
            Q, Z = np.asarray(Qfix, float), np.asarray(Zfix, float)
            Yh = cp.Variable((r, p))
            Y = Dq @ Yh @ np.diag(1.0 / sc)
            Gv = np.linalg.inv(Q) @ Y
        else:
            Qh = cp.Variable((r, r), symmetric=True)
            Zh = cp.Variable((r, r))
            Q, Z = Dq @ Qh @ Dq, Dq @ Zh @ Dq
            if G is None:
                Yh = cp.Variable((r, p))
                Y = Dq @ Yh @ np.diag(1.0 / sc)
            else:
                Y = Q @ np.asarray(G, float)
        Th, D = self.blocks(Q, Y, Z, red.rho2, lib=cp)
        FT = red.F_R @ (np.diag(su) @ Th)
        q = red.F_R.shape[0]
        tc = np.concatenate([1.0 / dq, 1.0 / dq, np.ones(q)])
        big = np.diag(tc) @ cp.bmat([[D, FT.T], [FT, -np.eye(q)]]) @ np.diag(tc)
        big = 0.5 * (big + big.T)
        eye = np.eye(2 * r + q)
        if Qfix is not None:
            t = None
            # the objective in units of the reference gain's norm (Clarabel fails on the raw one)
            prob = cp.Problem(cp.Minimize(cp.norm(Gv, "fro") / g_ref), [big << -tau * eye])
        else:
            t = cp.Variable()
            prob = cp.Problem(cp.Maximize(t), [big << -t * eye, t <= 1.0, Qh << q_max * np.eye(r)])
        status = _solve(prob)
        if status.startswith("solver error"):
            return -np.inf, None, None, None, status, None
        var = Yh if Qfix is not None else Qh
        if prob.status not in ("optimal", "optimal_inaccurate") or var.value is None:
            return -np.inf, None, None, None, prob.status, None
        if Qfix is not None:
            return float(tau), Q, Dq @ Yh.value @ np.diag(1.0 / sc), Z, prob.status, None
        Qv = Dq @ Qh.value @ Dq
        Qv = 0.5 * (Qv + Qv.T)
        Zv = Dq @ Zh.value @ Dq
        Yv = Dq @ Yh.value @ np.diag(1.0 / sc) if G is None else Qv @ np.asarray(G, float)
        return float(t.value), Qv, Yv, Zv, prob.status, np.array(Qh.value)

    def feasible(self, lam, G=None, t_tol=1e-7):
        """Exact-reduction feasibility at lam: (ok, t, reason)."""
        red = self.reduce(lam)
        if not red.ok:
            return False, -np.inf, red.reason
        t, _, _, _, status = self.sdp(red, G)
        ok = t > t_tol
        return ok, t, ("feasible" if ok else f"small SDP: depth {t:.3g} ({status})")


# Clarabel's settings tried in turn when it stops with a numerical error (thin sets, ill-conditioned Q)
CLARABEL_RETRIES = ({}, dict(equilibrate_enable=False), dict(static_regularization_constant=1e-7, max_iter=400))


def _solve(prob):
    """Solve a small SDP with Clarabel, retrying with the settings of CLARABEL_RETRIES on a solver
    failure; returns the status ("solver error: ..." when every try failed)."""
    import cvxpy as cp

    err = None
    for opts in CLARABEL_RETRIES:
        try:
            with warnings.catch_warnings():      # "optimal_inaccurate" is returned as the status and checked
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver=cp.CLARABEL, **opts)
        except cp.error.SolverError as e:
            err = e
            continue
        if prob.status in ("optimal", "optimal_inaccurate", "infeasible"):
            return prob.status
    return f"solver error: {err}" if err is not None else str(prob.status)


def _largest_rate(cond, lam_top, G=None, rtol=1e-2):
    """The largest lam in (0, lam_top) the small SDP certifies (bisection from lam_top / 2,
    halving down to lam_top / 1024 until feasible). Returns (lo, hi, history); lo = 0 if none."""
    hist = []

    def ok(lam):
        res = cond.feasible(lam, G)
        hist.append((float(lam), bool(res[0]), float(res[1]), res[2]))
        return res[0]

    lo, hi = 0.0, float(lam_top)
    lam = 0.5 * hi
    while not ok(lam):
        hi = lam
        lam *= 0.5
        if lam < lam_top / 1024:
            return 0.0, hi, hist
    lo = lam
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo, hi, hist


# ----------------------------------------------------------------------------------------------
# Design and baseline
# ----------------------------------------------------------------------------------------------
def _setup(lin, proj, ctrl, C, dt):
    cert = ctrl.certificate
    if cert.dt is None or cert.lyapunov is None or not cert.verified:
        raise ModelError("the observer's certificate extends the state feedback's sampled certificate: design the "
                         "state feedback for the sampled loop (design_controller(lin, proj, dt=h)) and keep it verified")
    h = float(cert.dt)
    if dt is not None and abs(float(dt) - h) > 1e-9 * h:
        raise ModelError(f"the state feedback is certified for dt = {h:g} s, and the observer is asked for dt = "
                         f"{float(dt):g} s: design both for the step the loop runs at")
    V, W, rv = _V_W(proj)
    if W.shape != ctrl.W.shape or not np.allclose(W, ctrl.W, rtol=1e-12, atol=1e-14 * np.abs(W).max()):
        raise ValueError("proj is not the projection the state feedback was designed with (its W differs from ctrl.W)")
    Cd, names, signature = _outputs(lin, C)
    A_d, B_d = discrete_reduced_model(lin, proj, h)
    C_r = Cd @ V
    _require_observable(A_d, C_r, h, rv, Cd, V)
    lyap = Lyapunov(**cert.lyapunov)
    m = system_matrices(lin)[3].shape[0]
    y0 = getattr(lin, "y0", None) if C is None else None
    y0 = np.zeros(Cd.shape[0]) if y0 is None else np.asarray(y0, float).reshape(Cd.shape[0])
    u0 = np.asarray(ctrl.u0, float).reshape(m)
    cond = AugmentedCondition(lin, lyap, h, W, ctrl.L, Cd, A_d, B_d, C_r)
    return h, V, W, Cd, names, signature, A_d, B_d, C_r, lyap, u0, y0, cond


def design_observer(lin, proj, ctrl, C=None, dt=None, decay="max", objective="deepest", backoff=0.9, margin=0.05,
                    rtol=1e-2, dense=False):
    """A reduced observer G for the sampled state feedback `ctrl`, with a full-order certificate of
    the augmented loop: V(x, e) = x^T P x + e^T Q e decreases at the rate lambda along the 2n plant
    states and the r observer states (module docstring).

    ctrl: a verified sampled design (design_controller(lin, proj, dt=h)); its L, W, P and dt are
        kept, the observer runs at the same dt.
    C: the outputs over x = (v, d) (p x 2n); default lin.C of a robot with sensors (lin.output_names
        and the sensor signature are then recorded). Sensors that leave a reduced mode unobservable
        raise :class:`warpsoft.errors.Unobservable` naming the modes.
    decay: "max" (lambda* of the exact reduction, bisected in (0, ctrl's certified rate) to rtol,
        backed off to backoff * lambda*) or a rate [1/s]. The SDP is solved at lambda + margin *
        lambda*, the check verifies lambda + margin / 2 * lambda* (``certificate.margin``); when the
        check cannot decide, the design backs off further (0.7, 0.5, 0.3).
    objective: "deepest" (the deepest point (Q, G) of the small LMI at that rate: the largest
        margin) or "min_gain" (the smallest ||G||_F with the deepest point's Q fixed, at half its
        depth; jointly in (Q, G) the smallest gain is not convex).
    Returns an :class:`OutputFeedback`; raises LMIInfeasible when no observer gain is certified,
    CertificateFailed when the designed one fails its own check.
    """
    t0 = time.perf_counter()
    h, V, W, Cd, names, signature, A_d, B_d, C_r, lyap, u0, y0, cond = _setup(lin, proj, ctrl, C, dt)
    if not (0 < backoff < 1 and 0 < margin and backoff + margin < 1):
        raise ValueError("design_observer needs 0 < backoff, 0 < margin and backoff + margin < 1")
    if objective not in ("deepest", "min_gain"):
        raise ValueError(f"unknown objective {objective!r}: use 'deepest' or 'min_gain'")
    lam_top = float(ctrl.certificate.rate)
    info = dict(dt=h, objective=objective, state_feedback_rate=lam_top)
    lo, hi, hist = _largest_rate(cond, lam_top, rtol=rtol)
    info.update(max_decay=dict(lower=lo, upper=hi, tests=len(hist), history=hist))
    info["time_max_decay_s"] = time.perf_counter() - t0
    if lo <= 0:
        raise LMIInfeasible(f"no observer gain certifies a positive rate for the augmented loop with this state "
                            f"feedback (P, L of rate {lam_top:.4g}) and these sensors: the small SDP is infeasible "
                            f"down to {hi:.3g} 1/s. Add sensors, or design the state feedback with a lower rate")
    if decay == "max":
        backoffs = [backoff] + [b for b in FALLBACK_BACKOFFS if b < backoff]
        rates = [b * lo for b in backoffs]
    else:
        decay = float(decay)
        if not (np.isfinite(decay) and decay >= 0):
            raise ValueError(f"decay must be 'max' or a finite rate >= 0 [1/s], got {decay!r}")
        if decay + margin * lo >= lo:
            raise LMIInfeasible(f"decay {decay:.6g} is not certifiable for the augmented loop: the largest certified "
                                f"rate is in [{lo:.6g}, {hi:.6g}] (state feedback {lam_top:.6g}); achievable: any decay "
                                f"below {(1 - margin) * lo:.6g}")
        rates = [decay]
    delta = margin * lo
    t1 = time.perf_counter()
    cert = None
    for lam_c in rates:
        red = cond.reduce(lam_c + delta)
        if not red.ok:
            continue
        tdeep, Q, Y, Z, status = cond.sdp(red)
        if Q is None or not tdeep > 0:
            continue
        G_deep = np.linalg.solve(Q, Y)
        gains = [G_deep]
        if objective == "min_gain":
            Gm, status, tdeep, Q, Z, G_deep = _min_gain(cond, red, tdeep, Q, Z, G_deep, status)
            if Gm is not None:
                # at fixed (Q, Z) the certified gains are convex: blends towards G_deep are deeper
                gains = [Gm, 0.5 * (Gm + G_deep), G_deep]
        for G in gains:
            ofb = OutputFeedback(A_d, B_d, C_r, G, np.array(ctrl.L, float), u0, y0, W, V, h, lyap.as_dict(), Q=Q,
                                 Z=Z, output_names=names, sensor_signature=signature, kind="lmi")
            cert = certify_output_feedback(lin, proj, ofb, decay=lam_c, margin=delta / 2, C=Cd, dense=dense)
            info["design"] = dict(rate=lam_c + delta, depth=tdeep, status=status, backoff_rate=lam_c,
                                  min_gain=(objective == "min_gain" and G is gains[0] and len(gains) > 1))
            if cert.verified:
                break
        if cert.verified:
            break
    info["time_design_s"] = time.perf_counter() - t1
    info["time_s"] = time.perf_counter() - t0
    if cert is None:
        raise LMIInfeasible(f"the small SDP found no observer gain at the backed-off rates {rates} (lambda* in "
                            f"[{lo:.6g}, {hi:.6g}])")
    if not cert.verified:
        raise CertificateFailed(f"the designed observer failed its own check at lambda = {cert.lam:.6g} + "
                                f"{cert.margin:.3g}: {cert.details.get('reason', cert.details)}")
    cert.details["max_decay"] = lo
    ofb.certificate = cert
    ofb.info = _jsonable(info)
    return ofb


def _min_gain(cond, red, tdeep, Q, Z, G_deep, status):
    """The min_gain objective at the deepest point (Q, Z): at half its depth, else at 0.7 of it; when
    Clarabel fails on both, once more from the deepest point found in the first scale (the deepest
    point is not unique, and its Q decides how well conditioned the problem in G is)."""
    for attempt in range(2):
        for frac in (0.5, 0.7):
            Gm, st = cond.min_gain(red, Q, Z, frac * tdeep, G_deep)
            if Gm is not None:
                return Gm, st, tdeep, Q, Z, G_deep
        if attempt:
            break
        cond.q_scale = None
        t2, Q2, Y2, Z2, st2 = cond.sdp(red)
        if Q2 is None or not t2 > 0:
            break
        tdeep, Q, Z, G_deep = t2, Q2, Z2, np.linalg.solve(Q2, Y2)
    return None, status, tdeep, Q, Z, G_deep


def _covariance(x, size, what, units):
    a = np.asarray(x, float)
    if a.ndim == 0:
        a = float(a) * np.eye(size)
    elif a.ndim == 1:
        a = np.diag(a)
    if a.shape != (size, size) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be a covariance [{units}]: a number, {size} variances or a {size} x {size} "
                         f"matrix (got shape {np.shape(x)})")
    a = 0.5 * (a + a.T)
    if np.linalg.eigvalsh(a).min() < 0:
        raise ValueError(f"{what} must be positive semidefinite")
    return a


def kalman_observer(lin, proj, ctrl, C=None, *, process_noise, measurement_noise, dt=None, backoff=0.9, margin=0.05,
                    rtol=1e-2, dense=False):
    """The baseline: the steady-state Kalman gain of the reduced discrete model, G = A_d S C_r^T
    (C_r S C_r^T + R_n)^-1 with S the DARE's prior covariance (scipy.linalg.solve_discrete_are),
    for the predictor form xi_{k+1} = A_d xi_k + B_d u_k + G (y_k - C_r xi_k).

    process_noise: the covariance of the reduced state's disturbance per step (r x r, r variances or
    one number) [units of xi^2: (m/s)^2, m^2 for an orthonormal basis]; measurement_noise: the
    sensors' covariance (p x p, p variances or one number) [output units^2, e.g. m^2].
    Its full-order augmented loop is checked like a designed one: the largest rate at which some Q
    (and multiplier Z) certifies this fixed G (the small SDP over (Q, Z)), backed off to backoff * lambda* and checked by
    :func:`certify_output_feedback`; when no rate passes, ``certificate.verified`` is False and
    ``certificate.details["reason"]`` says why (a refused baseline is returned, not raised).
    """
    t0 = time.perf_counter()
    h, V, W, Cd, names, signature, A_d, B_d, C_r, lyap, u0, y0, cond = _setup(lin, proj, ctrl, C, dt)
    r, p = A_d.shape[0], C_r.shape[0]
    Wn = _covariance(process_noise, r, "process_noise", "xi^2")
    Rn = _covariance(measurement_noise, p, "measurement_noise", "output units^2")
    if np.linalg.eigvalsh(Rn).min() <= 0:
        raise ValueError("measurement_noise must be positive definite (the Kalman gain inverts C S C^T + R)")
    S = sla.solve_discrete_are(A_d.T, C_r.T, Wn, Rn)
    G = A_d @ S @ C_r.T @ np.linalg.inv(C_r @ S @ C_r.T + Rn)
    info = dict(dt=h, process_noise=Wn, measurement_noise=Rn,
                reduced_estimator_radius=float(np.max(np.abs(np.linalg.eigvals(A_d - G @ C_r)))))
    ofb = OutputFeedback(A_d, B_d, C_r, G, np.array(ctrl.L, float), u0, y0, W, V, h, lyap.as_dict(),
                         output_names=names, sensor_signature=signature, kind="kalman", info=info)
    lam_top = float(ctrl.certificate.rate)
    lo, hi, hist = _largest_rate(cond, lam_top, G=G, rtol=rtol)
    info["max_decay"] = dict(lower=lo, upper=hi, tests=len(hist), history=hist)
    cert = None
    if lo > 0:
        for b in [backoff] + [x for x in FALLBACK_BACKOFFS if x < backoff]:
            lam_c, delta = b * lo, margin * lo
            red = cond.reduce(lam_c + delta)
            if not red.ok:
                continue
            t, Q, _, Z, status = cond.sdp(red, G)
            if Q is None or not t > 0:
                continue
            ofb.Q, ofb.Z = Q, Z
            cert = certify_output_feedback(lin, proj, ofb, decay=lam_c, margin=delta / 2, C=Cd, dense=dense)
            if cert.verified:
                cert.details["max_decay"] = lo
                break
    if cert is None or not cert.verified:
        reason = ("no Q certifies any rate in (0, %.4g] for this gain (the small SDP over (Q, Z) is infeasible down "
                  "to %.3g 1/s)" % (lam_top, hi)) if lo <= 0 else "the backed-off rates were not verified by the check"
        ofb.Q = ofb.Z = None
        cert = _refusal(lin, ofb, Cd, reason, dense, cert)
    info["time_s"] = time.perf_counter() - t0
    ofb.certificate = cert
    ofb.info = _jsonable(info)
    return ofb


def _refusal(lin, ofb, Cd, reason, dense, cert=None):
    details = dict(reason=reason)
    if cert is not None:
        details["last_check"] = cert.details
    n2 = ofb.W.shape[0]
    if dense or n2 <= 800:
        Az, _ = dense_augmented_loop(lin, ofb, Cd)
        details["dense_spectral_radius"] = float(np.max(np.abs(np.linalg.eigvals(Az))))
    return Certificate(KIND, 0.0, 0.0, False, "refused: " + reason, details, ofb.dt, dict(ofb.lyapunov))


# ----------------------------------------------------------------------------------------------
# The independent check
# ----------------------------------------------------------------------------------------------
def dense_augmented_loop(lin, ofb, C, Q=None):
    """Dense z_{k+1} = A_z z_k, z = (x, xi), from the simulator's step matrices (E x+ = F x + G_u u,
    warpsoft.control.lyapunov.sampled_system) and the observer; with Q also the matrix P_z of
    V = x^T P x + (xi - W^T x)^T Q (xi - W^T x) in these coordinates. Small models only."""
    E, F, Gu = sampled_system(lin, ofb.dt)
    E = E.toarray()
    L = ofb.L
    Axx = np.linalg.solve(E, F.toarray())
    Axi = np.linalg.solve(E, Gu @ L)
    Az = np.block([[Axx, Axi], [ofb.G @ C, ofb.A_d + ofb.B_d @ L - ofb.G @ ofb.C_r]])
    if Q is None:
        return Az, None
    P = ofb.lyapunov_member().P(lin).toarray()
    W = ofb.W
    Pz = np.block([[P + W @ Q @ W.T, -W @ Q], [-Q @ W.T, Q]])
    return Az, Pz


def _schur_check(A0, G1, F1, L, B, Dm):
    """Decide -D - B^T (-Psi(L))^-1 B > 0 (B: the 4n x 2r coupling in the (a, b) coordinates),
    given -Psi(L) = A0 - (G1 L F1^T + F1 L^T G1^T) > 0. As in inertia.pd_minus_feedback, the actuator
    directions lift the factored matrix, A0l = A0 + G_l G_l^T, and the feedback and the lift's removal
    are the border Ub C Ub^T, Ub = [G_n, F L^T s_G], C = -[[beta, I], [I, 0]]; the solve is Woodbury
    on a factorisation of A0l, refined once on the whole operator."""
    s0 = _unit_scale(A0)
    gn = np.linalg.norm(s0[:, None] * G1, axis=0)
    gn = np.where(gn > 0, gn, 1.0)
    Gl = sp.csc_matrix(G1 / gn)
    A0l = (A0 + Gl @ Gl.T).tocsc()
    f = factor_symmetric(A0l, rigorous=True)
    s = f.scale
    m = L.shape[0]
    Gh, Fh, Bh = s[:, None] * G1, s[:, None] * F1, s[:, None] * B
    sG = np.linalg.norm(Gh, axis=0)
    sG = np.where(sG > 0, sG, 1.0)
    Gn = Gh / sG
    beta = (sG / gn) ** 2                                # the lift in these units: Gn diag(beta) Gn^T
    Ub = np.hstack([Gn, Fh @ L.T * sG[None, :]])         # Gn (sG L) Fh^T = Gh L Fh^T
    Cinv = -np.block([[np.zeros((m, m)), np.eye(m)], [np.eye(m), -np.diag(beta)]])   # C = -[[beta, I], [I, 0]]
    AU = f.refined_solve(Ub)[0]
    K = Cinv + Ub.T @ AU

    def solve(b):                                        # (A0l + Ub C Ub^T)^-1 b, Woodbury
        y = f.refined_solve(b)[0]
        return y - AU @ np.linalg.solve(K, Ub.T @ y)

    def apply(x):                                        # (A0l + Ub C Ub^T) x, C = inv(Cinv)
        return f.matrix @ x + Ub @ np.linalg.solve(Cinv, Ub.T @ x)
    X = solve(Bh)
    dX = solve(Bh - apply(X))                            # one refinement step on the whole operator
    X = X + dX
    corr = float(np.linalg.norm(dX) / max(np.linalg.norm(X), 1e-300))
    S = -Dm - Bh.T @ X
    S = 0.5 * (S + S.T)
    w = np.linalg.eigvalsh(S)
    big = np.linalg.norm(Dm, 2) + np.linalg.norm(Bh, 2) * np.linalg.norm(X, 2)
    tol = 64 * S.shape[0] * _U * big + 4 * max(corr, f.err) * np.linalg.norm(Bh, 2) * np.linalg.norm(X, 2)
    return bool(w[0] > tol), dict(schur_min_eig=float(w[0]), schur_tol=float(tol), refinement=corr,
                                  backward_error_bound=float(f.err), size=int(f.size))


def certify_output_feedback(lin, proj, ofb, decay=None, margin=0.0, C=None, dense=False, dense_max=800):
    """Independent full-order check of V(x_{k+1}, e_{k+1}) <= exp(-(decay + margin) h) V(x_k, e_k),
    V(x, e) = x^T P x + e^T Q e, e = xi - W^T x, along the augmented sampled loop of the plant and
    the observer `ofb` as they are (module docstring). Returns a :class:`Certificate` (no raise).

    decay: default the observer's certified rate (ofb.certificate.lam and its margin). Q: ofb.Q;
    when it is None (a gain without a weight: a hand-made or baseline G) the best Q at this rate is
    searched by the small SDP over Q first (the check then decides it independently).
    proj: the projection the observer was built on (its W is compared). C: the outputs (default
    lin.C). dense: also the dense cross-check above dense_max states.
    """
    h = float(ofb.dt)
    if decay is None:
        if ofb.certificate is None:
            raise ValueError("certify_output_feedback: give decay= (the observer has no certificate)")
        decay, margin = ofb.certificate.lam, ofb.certificate.margin
    lyap = ofb.lyapunov_member()
    rate = float(decay) + float(margin)

    def refuse(reason, **kw):
        return Certificate(KIND, float(decay), float(margin), False, "not certified", dict(reason=reason, **kw), h,
                           lyap.as_dict())

    if not (np.isfinite(decay) and np.isfinite(margin) and decay >= 0 and margin >= 0):
        return refuse(f"decay and margin must be finite and >= 0 (got {decay!r}, {margin!r})")
    for k in ("A_d", "B_d", "C_r", "G", "L"):
        if not np.all(np.isfinite(getattr(ofb, k))):
            return refuse(f"the observer's {k} has non-finite entries")
    Wp = _V_W(proj)[1]
    if Wp.shape != ofb.W.shape or not np.allclose(Wp, ofb.W, rtol=1e-12, atol=1e-14 * np.abs(Wp).max()):
        return refuse("the observer's W is not this projection's (e = xi - W^T x is defined by its basis)")
    Cd = _outputs(lin, C)[0] if C is not None or getattr(lin, "C", None) is not None else None
    if Cd is None or Cd.shape[0] != ofb.p:
        return refuse(f"the outputs C (p = {None if Cd is None else Cd.shape[0]}) do not match the observer's "
                      f"{ofb.p} outputs")
    try:
        pcheck = lmi.check_lyapunov(lin, lyap)
    except InvalidEps as e:
        return refuse(str(e))
    W, L, G = ofb.W, np.atleast_2d(ofb.L), ofb.G
    rho2 = math.exp(-rate * h)
    Q, Z = ofb.Q, ofb.Z
    found = False
    if Q is None:
        cond = AugmentedCondition(lin, lyap, h, W, L, Cd, ofb.A_d, ofb.B_d, ofb.C_r)
        red = cond.reduce(rate)
        t, Q, _, Z, status = cond.sdp(red, G) if red.ok else (-np.inf, None, None, None, red.reason)
        if Q is None or not t > 0:
            kw = {}
            if W.shape[0] <= dense_max or dense:
                Az, _ = dense_augmented_loop(lin, ofb, Cd)
                kw["dense_spectral_radius"] = float(np.max(np.abs(np.linalg.eigvals(Az))))
            return refuse(f"no error weight Q certifies this gain at {rate:.6g} 1/s (small SDP over Q and Z: depth "
                          f"{t:.3g}, {status})", **kw)
        found = True
    Q = 0.5 * (np.asarray(Q, float) + np.asarray(Q, float).T)
    Z = Q @ ofb.A_d if Z is None else np.asarray(Z, float)
    # --- (1) the (x, w) block: the state feedback's sampled condition at this rate
    P = lyap.P(lin)
    PA, PB = lmi._pa_independent(lin, lyap)
    g = 1.0 - rho2
    A0 = -sp.bmat([[-rho2 * P, g * P], [g * P, g * P + h * (PA + PA.T)]]).tocsc()
    PBd = PB.toarray()
    G1, F1 = np.vstack([np.zeros_like(PBd), h * PBd]), np.vstack([W, W])
    ok1, det1 = pd_minus_feedback(A0, G1, F1, L)          # -Psi(L) = A0 - (G1 L F1^T + F1 L^T G1^T)
    # --- (2) the small Schur complement, with the explicit coupling of (e, s) to (x, w):
    # Q N_Z = Q [G C + F W^T, F, -W^T] + Z W^T [-J, -h B L, T] (e_{k+1} on the step's pairs)
    ATW, WB = plant_projections(lin, W)
    JTW = W + h * W @ L.T @ WB.T                         # J^T W, J = I + h B L W^T
    TTW = W - h * ATW                                    # T^T W, T = I - h A
    F = ofb.A_d + ofb.B_d @ L - G @ ofb.C_r
    QNx_T = Cd.T @ G.T @ Q + W @ F.T @ Q - JTW @ Z.T     # (Q N_Z)_x^T   (2n x r)
    QNe = Q @ F - h * Z @ WB @ L                         # (Q N_Z)_e     (r x r)
    QNw_T = -W @ Q + TTW @ Z.T                           # (Q N_Z)_w^T   (2n x r)
    Bx = np.hstack([np.zeros((W.shape[0], ofb.r)), QNx_T])
    Bw = np.hstack([h * PBd @ L, QNw_T])
    B = np.vstack([Bx, Bx + Bw])                         # (a, b) coordinates: x = a + b, w = b
    Dm = np.block([[-rho2 * Q, QNe.T], [QNe, -Q]])
    det = dict(state_feedback_block=det1, Q=Q.tolist(), Z=Z.tolist(), Q_found_by_sdp=found, positive_definite=pcheck,
               rho2=rho2)
    ok = bool(ok1)
    if ok1:
        try:
            ok2, det2 = _schur_check(A0, G1, F1, L, B, Dm)
        except Undecided as e:
            ok2, det2 = False, dict(reason=f"undecided: {e}")
        det["small_schur_complement"] = det2
        ok = ok and ok2
        if not ok2:
            det["reason"] = "the small Schur complement -D - B^T (-Psi(L))^-1 B is not positive definite"
    else:
        det["reason"] = ("-Psi(L) is not positive definite: the state feedback's own sampled condition fails at this "
                         "rate")
    method = ("-[[Psi(L), U Theta], [., D]] > 0 in the coordinates x = a + b, w = b: -Psi(L) > 0 by a sparse LDL^T "
              "inertia count (no pivoting, backward-error-bounded shift) plus the bordered low-rank update for the "
              "feedback, then the small Schur complement -D - B^T (-Psi(L))^-1 B > 0 (lifted factorisation, Woodbury "
              "border, refined, against an error bound); P A from P[:, v] M^-1 [-D, -K] + P[:, d] [I, 0]")
    if W.shape[0] <= dense_max or dense:
        Az, Pz = dense_augmented_loop(lin, ofb, Cd, Q)
        X = Az.T @ Pz @ Az
        nz = Pz.shape[0]
        gmax = float(sla.eigh(0.5 * (X + X.T), Pz, eigvals_only=True, subset_by_index=[nz - 1, nz - 1])[0])
        rad = float(np.max(np.abs(np.linalg.eigvals(Az))))
        det.update(dense_spectral_radius=rad, dense_rate=float(-math.log(gmax) / h) if gmax > 0 else float("inf"))
        method += "; cross-checked by the dense augmented loop z = (x, xi) from E, F, G of the simulator's step"
        if ok and not (gmax < rho2 and rad < 1.0):
            ok = False
            det["disagreement"] = True
            det["reason"] = "the dense augmented loop does not decrease V at the certified rate"
    det["statement"] = (f"V(x, e) = x^T P x + e^T Q e, e = xi - W^T x, {lyap.describe()}, Q in details['Q']: "
                        f"V(z_(k+1)) <= exp(-{rate:.6g} * {h:g}) V(z_k) along the full-order linearised implicit-Euler "
                        "loop with the reduced observer xi_(k+1) = A_d xi + B_d u + G (y - C_r xi) and u_k = u0 + L "
                        "xi_k "
                        "held over each step")
    return Certificate(KIND, float(decay), float(margin), ok, method, det, h, lyap.as_dict())
