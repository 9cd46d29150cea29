"""Reduced-order linear state feedback inside the simulation (paper eq. 26).

`StateFeedback` runs u = clamp(u0 + L W^T (x - x_eq)) as per-step Warp kernels
(kernels/feedback_law.py) on the simulation's device. By default (`implicit=False`) it is
the causal sampled controller a real robot runs: u_k is computed from the state at the start
of step k and held over the step (zero-order hold), the loop that
`design_controller(..., dt=h)` certifies (warpsoft.control.sampled).

With `implicit=True` (non-causal: the law at the step's own end state, which no real
controller can apply) the feedback is treated inside the backward-Euler solve: u is linear
in the new velocity, u(v_{n+1}) = u_k + G dv with G = L_v Wv^T + h L_d Wd^T
(rows of saturated cables zero), and the step solves
    (A - U G) dv = rhs,   U = h H(y)^T  (rank m, nonsymmetric)
exactly by the Woodbury identity
    dv = x0 + Y (I - G Y)^{-1} G x0,   x0 = A^{-1} rhs,  Y = A^{-1} U,
i.e. with m extra solves of the SPD matrix A. A certified closed loop can be
far stiffer than 1/dt; sampled once per step it can diverge at dt = 0.01 s, treated
implicitly it cannot (backward Euler is A-stable); the sampled certificate tells which
gains are safe in the loop that runs.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from warpsoft.kernels.feedback_law import controller_kernels

from warpsoft.errors import ModelError


class StateFeedback:
    """u = clamp(u0 + L xi_r), xi_r = W^T (x - x_eq), x = (v, d), on a Simulator's device.

    Args:
        L: (m, r) gain [N per unit of xi]; the first r_v columns act on xi_v.
        Wv, Wd: (n, r_v), (n, r_d) left bases over the free DOFs (xi = W^T x).
        free_dofs: (n,) indices into the 3N DOFs.
        q_eq: (3N,) equilibrium positions [m]; u0: (m,) equilibrium tensions [N].
        u_min, u_max: tension limits [N] (scalars or (m,)); default unbounded.
        implicit: False (default): u_k from the state at the step's start, held (causal, zero-order
            hold); True: the law at the step's end state inside the implicit solve (Woodbury;
            non-causal).
    """

    def __init__(self, simulator, L, Wv, Wd, free_dofs, q_eq, u0, *, u_min=-np.inf, u_max=np.inf, implicit=False):
        model = simulator.model
        robot = simulator.robot
        m = robot.num_cables
        L = np.asarray(L, dtype=np.float64)
        Wv = np.asarray(Wv, dtype=np.float64)
        Wd = np.asarray(Wd, dtype=np.float64)
        free = np.asarray(free_dofs, dtype=np.int64)
        n = free.size
        r_v, r_d = Wv.shape[1], Wd.shape[1]
        if L.shape != (m, r_v + r_d):
            raise ModelError(f"feedback gain L must be ({m}, {r_v + r_d}) for {m} cables and r = {r_v}+{r_d}; got {L.shape}")
        if Wv.shape[0] != n or Wd.shape[0] != n:
            raise ModelError(f"feedback bases must have {n} rows (the free DOFs); got {Wv.shape}, {Wd.shape}")
        if not np.array_equal(free, robot.free_dofs):
            raise ModelError("the controller was designed for other free DOFs than this robot's (different fixed nodes?)")
        if simulator.pull_only:
            u_min = np.maximum(u_min, 0.0)
        self.sim, self.model, self.robot = simulator, model, robot
        self.m, self.r_v, self.r_d = m, r_v, r_d
        self.implicit = bool(implicit)
        self.free = free
        N3 = 3 * robot.num_nodes
        Wv_full = np.zeros((N3, r_v))
        Wd_full = np.zeros((N3, r_d))
        Wv_full[free] = Wv
        Wd_full[free] = Wd
        self.L = L
        self.Gv = L[:, :r_v] @ Wv_full.T  # (m, 3N)
        self.Gd = L[:, r_v:] @ Wd_full.T
        dev, S, npd = model.device, model.scalar, model.np_dtype
        self.kernels = controller_kernels(S)
        arr = lambda a: wp.array(np.ascontiguousarray(a, dtype=npd), dtype=S, device=dev)
        self.Wv, self.Wd, self.Ld = arr(Wv_full), arr(Wd_full), arr(L)
        bound = lambda b: np.broadcast_to(np.asarray(b, dtype=np.float64), (m,))
        self.u_min_np, self.u_max_np = bound(u_min), bound(u_max)
        self.u0_np = np.asarray(u0, dtype=np.float64).reshape(m)
        self.u0 = arr(self.u0_np)
        self.u_min = arr(np.where(np.isfinite(self.u_min_np), self.u_min_np, -1e30))
        self.u_max = arr(np.where(np.isfinite(self.u_max_np), self.u_max_np, 1e30))
        self.q_eq = wp.array(np.asarray(q_eq, dtype=npd).reshape(-1, 3), dtype=model.vec3, device=dev)
        self.xi = wp.zeros(r_v + r_d, dtype=S, device=dev)
        self.saturated = wp.zeros(m, dtype=wp.int32, device=dev)
        self.saturated_count = wp.zeros(m, dtype=wp.int32, device=dev)
        self.chunk = 256
        self.chunks = (N3 + self.chunk - 1) // self.chunk
        self._u_applied = None
        self._u_applied_device = False  # the last implicit step ran on the device (u in self.u_applied)
        self._device = None  # buffers of the device-side Woodbury solve, made on first use
        self.steps = 0

    @classmethod
    def batched(cls, simulator, layout, gains, Wv, Wd, free_dofs, q_eq, u0, *, u_min=-np.inf, u_max=np.inf):
        """A :class:`BatchStateFeedback`: one causal feedback for a batch of copies of one robot."""
        return BatchStateFeedback(simulator, layout, gains, Wv, Wd, free_dofs, q_eq, u0, u_min=u_min, u_max=u_max)

    # ------------------------------------------------------------ per step
    def evaluate(self, q, v, h, tensions):
        """Launch the kernels: tensions <- clamp(u0 + L W^T (v, q + h v - q_eq))."""
        k, dev = self.kernels, self.model.device
        self.xi.zero_()
        wp.launch(k["reduced_state"], (self.r_v + self.r_d, self.chunks), device=dev, inputs=[
            v, q, self.q_eq, self.model.scalar(h), self.Wv, self.Wd, self.chunk, self.xi])
        wp.launch(k["feedback_tensions"], self.m, device=dev, inputs=[
            self.xi, self.Ld, self.u0, self.u_min, self.u_max, tensions, self.saturated, self.saturated_count])

    def update_tensions(self, q_n, v_k, h, tensions, first=True):
        """Called by the integrator before each assembly: u at the iterate (q_n + h v_k, v_k) when
        implicit; when sampled, once per step at its start (q_n, v_n) (``first``), then held."""
        if not self.implicit and not first:
            return
        self.evaluate(q_n, v_k, h if self.implicit else 0.0, tensions)
        self._tensions = tensions
        if not self.implicit:
            self._u_applied = None
            self._u_applied_device = False

    def implicit_solve(self, solver, h, device_side=False):
        """Solve (A - U G) dv = rhs by Woodbury (m extra solves of A). With a device solver (and always
        when `device_side`) the solve is device work without a host synchronisation
        (capturable); the scipy solvers solve on the host."""
        if device_side or solver.on_device:
            return self._implicit_solve_device(solver, h)
        self._u_applied_device = False
        model = self.model
        y = solver.y.numpy().astype(np.float64)
        U = h * self.robot.actuation_matrix(y).T  # (3N, m): force per unit tension
        U[np.repeat(self.robot.fixed_mask, 3)] = 0.0
        sat = self.saturated.numpy().astype(bool)
        G = self.Gv + h * self.Gd
        G[sat] = 0.0
        rhs = solver.rhs.numpy().ravel().astype(np.float64)
        xs, its = solver.solve_many([rhs] + list(U.T))  # a lagged solver: one refresh serves all m + 1
        x0 = xs[0]
        Y = np.column_stack(xs[1:]) if self.m else np.zeros((x0.size, 0))
        cap = np.eye(self.m) - G @ Y
        dv = x0 + Y @ np.linalg.solve(cap, G @ x0)
        solver.dv.assign(dv.reshape(-1, 3).astype(model.np_dtype))
        u_k = self._tensions.numpy()[: self.m].astype(np.float64)
        self._u_applied = u_k + G @ dv
        return its

    def _implicit_solve_device(self, solver, h):
        """The Woodbury solve as device work only: U = h H(y)^T (fixed rows zero) by one cable
        kernel, x0 = A^{-1} rhs and Y = A^{-1} U by m + 1 device-side CG solves, the m x m system
        (I - G Y) w = G x0 in one thread, dv = x0 + Y w, u = u_k + G dv."""
        model, k, dev = self.model, self.kernels, self.model.device
        m, N, S = self.m, model.num_nodes, model.scalar
        if not solver.on_device:
            raise ModelError("the device-side implicit feedback needs a device linear solver (FusedCG, WarpCG)")
        if self._device is None:
            arr = lambda a: wp.array(np.ascontiguousarray(a, dtype=model.np_dtype), dtype=S, device=dev)
            self._device = dict(
                Gv=arr(self.Gv), Gd=arr(self.Gd), U=wp.zeros((m, N), dtype=model.vec3, device=dev),
                Y=wp.zeros((m, N), dtype=model.vec3, device=dev), GY=wp.zeros(m * m, dtype=S, device=dev),
                Gx=wp.zeros(m, dtype=S, device=dev), work=wp.zeros((m, m + 1), dtype=S, device=dev),
                w=wp.zeros(m, dtype=S, device=dev), u=wp.zeros(max(m, 1), dtype=S, device=dev))
        d = self._device
        if m == 0:
            return solver.solve(device_side=True)
        d["U"].zero_()
        wp.launch(model.cable_kernels["actuation_columns"], model.num_segments, device=dev, inputs=[
            solver.y, model.seg_a, model.seg_b, model.seg_cable, model.point_nodes, model.point_weights,
            model.point_rest, d["U"]])
        wp.launch(k["scale_free_columns"], (m, N), device=dev, inputs=[d["U"], model.fixed, S(h)])
        its = solver.solve(device_side=True)  # x0 in solver.dv
        d["Y"].zero_()
        for c in range(m):
            its += solver.solve(device_side=True, b=d["U"][c], x=d["Y"][c])
        d["GY"].zero_()
        d["Gx"].zero_()
        dots = dict(dim=(m, self.chunks), device=dev)
        for c in range(m):
            wp.launch(k["gain_dot"], **dots, inputs=[d["Gv"], d["Gd"], S(h), self.saturated, d["Y"][c], self.chunk,
                                                     d["GY"], c * m])
        wp.launch(k["gain_dot"], **dots, inputs=[d["Gv"], d["Gd"], S(h), self.saturated, solver.dv, self.chunk,
                                                 d["Gx"], 0])
        wp.launch(k["woodbury_weights"], 1, device=dev, inputs=[d["GY"], d["Gx"], m, d["work"], d["w"]])
        wp.launch(k["woodbury_update"], N, device=dev, inputs=[d["Y"], d["w"], m, solver.dv])
        d["Gx"].zero_()  # now G dv
        wp.launch(k["gain_dot"], **dots, inputs=[d["Gv"], d["Gd"], S(h), self.saturated, solver.dv, self.chunk,
                                                 d["Gx"], 0])
        wp.launch(k["add_vectors"], m, device=dev, inputs=[self._tensions, d["Gx"], d["u"]])
        self._u_applied_device = True
        return its

    # ------------------------------------------------------------ records
    def reset_counters(self):
        self.saturated_count.zero_()

    def counters(self):
        c = self.saturated_count.numpy()
        return dict(saturated_steps_per_cable=c.tolist(), saturated_steps=int(c.max()) if c.size else 0,
                    feedback="implicit" if self.implicit else "explicit")

    def last_tensions(self):
        if self._u_applied_device:
            return self._device["u"].numpy()[: self.m].astype(np.float64)
        if self._u_applied is not None:
            return self._u_applied.copy()
        return self._tensions.numpy()[: self.m].astype(np.float64)

    def initial_tensions(self, simulator):
        """u at the current state (recorded at t = 0)."""
        tmp = wp.zeros(max(self.m, 1), dtype=self.model.scalar, device=self.model.device)
        s = simulator.state
        self.evaluate(s.q, s.v, 0.0, tmp)
        self.saturated_count.zero_()
        return tmp.numpy()[: self.m].astype(np.float64)

    def reference_tensions(self, q, v):
        """NumPy evaluation of the same formula at (q, v) (N, 3) [m, m/s] (h = 0), for checks."""
        x_v = np.asarray(v).ravel()
        x_d = np.asarray(q).ravel() - self.q_eq.numpy().astype(np.float64).ravel()
        u = self.u0_np + self.Gv @ x_v + self.Gd @ x_d
        return np.clip(u, self.u_min_np, self.u_max_np)


class BatchStateFeedback(StateFeedback):
    """The causal feedback of :class:`StateFeedback` for a batch of copies of one robot (`ws.batch` of
    robots on one mesh, with their own materials): robot k runs u_k = clamp(u0_k + L_k W^T (x_k - x_eq_k))
    with the bases Wv, Wd of one robot (n x r_v, n x r_d over its free DOFs) and its own gain L_k
    (m x r, velocity columns first), zero-order hold as StateFeedback's default. The kernels run one
    thread per (robot, coordinate, chunk of DOFs) and per (robot, cable): the bases are stored once, so
    memory and work grow linearly with the batch (a block-diagonal StateFeedback would grow
    quadratically).

    gains: B gains; q_eq: one (3N,) equilibrium for all or B of them; u0: (m,) or B of them [N];
    u_min, u_max: scalars or (m,) per cable [N], the same for every robot.
    """

    def __init__(self, simulator, layout, gains, Wv, Wd, free_dofs, q_eq, u0, *, u_min=-np.inf, u_max=np.inf):
        model, robot = simulator.model, simulator.robot
        B = layout.size
        gains = [np.asarray(L, dtype=np.float64) for L in gains]
        if len(gains) != B:
            raise ModelError(f"StateFeedback.batched: {len(gains)} gains for a batch of {B} robots")
        Wv, Wd = np.asarray(Wv, dtype=np.float64), np.asarray(Wd, dtype=np.float64)
        free = np.asarray(free_dofs, dtype=np.int64)
        nodes = np.diff(layout.node_offsets)
        cables = np.diff(layout.cable_offsets)
        if np.any(nodes != nodes[0]) or np.any(cables != cables[0]):
            raise ModelError("StateFeedback.batched: the robots of the batch have different meshes or cables; it "
                             "needs copies of one robot (one basis for all)")
        N, m = int(nodes[0]), int(cables[0])
        r_v, r_d = Wv.shape[1], Wd.shape[1]
        for k, L in enumerate(gains):
            if L.shape != (m, r_v + r_d):
                raise ModelError(f"StateFeedback.batched: gain {k} has shape {L.shape}, expected {(m, r_v + r_d)} "
                                 f"({m} cables, r = {r_v} + {r_d})")
        if Wv.shape[0] != free.size or Wd.shape[0] != free.size:
            raise ModelError(f"StateFeedback.batched: the bases must have {free.size} rows (one robot's free DOFs); "
                             f"got {Wv.shape}, {Wd.shape}")
        n3 = 3 * N
        if not np.array_equal(np.concatenate([free + k * n3 for k in range(B)]), robot.free_dofs):
            raise ModelError("StateFeedback.batched: the controller's free DOFs are not each robot's of the batch "
                             "(other fixed nodes?)")

        def per_robot(a, size, name):     # one array for all robots, or B of them
            if np.size(a) == size:
                return [np.asarray(a, dtype=np.float64).ravel()] * B
            parts = [np.asarray(x, dtype=np.float64).ravel() for x in a]
            if len(parts) != B or any(x.size != size for x in parts):
                raise ModelError(f"StateFeedback.batched: {name} must be one array of {size} values or {B} of them")
            return parts
        q_eqs, u0s = per_robot(q_eq, n3, "q_eq"), per_robot(u0, m, "u0")
        if simulator.pull_only:
            u_min = np.maximum(u_min, 0.0)
        self.sim, self.model, self.robot = simulator, model, robot
        self.B, self.m, self.r_v, self.r_d, self.nodes = B, B * m, r_v, r_d, N
        self.implicit = False
        self.free = robot.free_dofs
        self.gains = gains
        Wv_full, Wd_full = np.zeros((n3, r_v)), np.zeros((n3, r_d))
        Wv_full[free], Wd_full[free] = Wv, Wd
        self._Wv_np, self._Wd_np = Wv_full, Wd_full
        dev, S, npd = model.device, model.scalar, model.np_dtype
        self.kernels = controller_kernels(S)
        arr = lambda a: wp.array(np.ascontiguousarray(a, dtype=npd), dtype=S, device=dev)
        self.Wv, self.Wd, self.Ld = arr(Wv_full), arr(Wd_full), arr(np.stack(gains))
        bound = lambda b: np.tile(np.broadcast_to(np.asarray(b, dtype=np.float64), (m,)), B)
        self.u_min_np, self.u_max_np = bound(u_min), bound(u_max)
        self.u0_np = np.concatenate(u0s)
        self.u0 = arr(self.u0_np)
        self.u_min = arr(np.where(np.isfinite(self.u_min_np), self.u_min_np, -1e30))
        self.u_max = arr(np.where(np.isfinite(self.u_max_np), self.u_max_np, 1e30))
        self._q_eq_np = np.concatenate(q_eqs)
        self.q_eq = wp.array(self._q_eq_np.astype(npd).reshape(-1, 3), dtype=model.vec3, device=dev)
        self.xi = wp.zeros((B, r_v + r_d), dtype=S, device=dev)
        self.saturated = wp.zeros(B * m, dtype=wp.int32, device=dev)
        self.saturated_count = wp.zeros(B * m, dtype=wp.int32, device=dev)
        self.chunk = 256
        self.chunks = (n3 + self.chunk - 1) // self.chunk
        self._u_applied = None
        self._u_applied_device = False
        self._device = None
        self.steps = 0

    def evaluate(self, q, v, h, tensions):
        """Launch the kernels: robot b's tensions <- clamp(u0_b + L_b W^T (v_b, q_b + h v_b - q_eq_b))."""
        k, dev = self.kernels, self.model.device
        self.xi.zero_()
        wp.launch(k["batch_reduced_state"], (self.B, self.r_v + self.r_d, self.chunks), device=dev, inputs=[
            v, q, self.q_eq, self.model.scalar(h), self.Wv, self.Wd, self.nodes, self.chunk, self.xi])
        wp.launch(k["batch_feedback_tensions"], (self.B, self.m // self.B), device=dev, inputs=[
            self.xi, self.Ld, self.u0, self.u_min, self.u_max, tensions, self.saturated, self.saturated_count])

    def implicit_solve(self, solver, h, device_side=False):
        raise ModelError("BatchStateFeedback is the causal (sampled) feedback only")

    def reference_tensions(self, q, v):
        """NumPy evaluation of the same law at (q, v) (B N, 3) [m, m/s] (h = 0), for checks."""
        n3 = 3 * self.nodes
        x_v = np.asarray(v, dtype=np.float64).reshape(self.B, n3)
        x_d = np.asarray(q, dtype=np.float64).reshape(self.B, n3) - self._q_eq_np.reshape(self.B, n3)
        u = np.concatenate([L @ np.concatenate([self._Wv_np.T @ x_v[b], self._Wd_np.T @ x_d[b]])
                            for b, L in enumerate(self.gains)])
        return np.clip(self.u0_np + u, self.u_min_np, self.u_max_np)
