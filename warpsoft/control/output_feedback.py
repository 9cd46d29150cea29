"""The reduced observer + reduced feedback (warpsoft.control.observer.OutputFeedback) inside the
simulation, as per-step Warp kernels beside the state feedback (kernels/observer_law.py).

`ObserverFeedback` has StateFeedback's protocol (the integrator calls ``update_tensions(q_n, v_k, h,
tensions, first)`` before each assembly; only the first call of a step does work: causal, the
tensions held over the step). At the start of step k it

    (a) measures y_k on the device from the state (q_k, v_k): a marker output is the barycentric sum
        over its point's 4 nodes, a cable encoder the sum of its cable's segment lengths (the
        routing points embedded as the cable's own, the pull point at rest), plus the noise of step k;
    (b) applies u_k = clamp(u0 + L xi_k, u_min, u_max);
    (c) steps the estimate xi_{k+1} = A_d xi_k + B_d (u_k - u0) + G (y_k - y0 - C_r xi_k).

(c) is OutputFeedback.update's convention with the tensions actually applied: without saturation
u_k - u0 = L xi_k (OutputFeedback.update) up to rounding; with a limit active the observer is told the
clamped tension (the plant's input), which is what an observer should see.

Noise: drawn on the host from the generator the Simulator uses for its record,
``numpy.random.default_rng((sensor_seed, k)).standard_normal(p) * std`` (warpsoft.sim.sensors.
reading_noise), and uploaded per step (a p-vector; skipped when every std is 0). So the reading the
device observer uses at step k is exactly ``traj.measurements[k]`` (``Simulator.measure()`` at that
step), up to the rounding of the device's sums. A noisy observer therefore needs the host each step
and is refused under CUDA graph capture (``Simulator(graph=False)``), as is a history; a noise-free one
without history is capturable (its kernels read only device arrays).

History: with ``history=K`` the estimates xi_0..xi_K and readings y_0..y_{K-1} of the first K steps
after construction / :meth:`reset` are kept on the device (:meth:`estimates`, :meth:`readings`).
"""
from __future__ import annotations

import numpy as np
import warp as wp

from warpsoft.control.observer import check_observer
from warpsoft.errors import ModelError
from warpsoft.kernels.feedback_law import controller_kernels
from warpsoft.kernels.observer_law import observer_kernels
from warpsoft.sim import sensors as _sensors
from warpsoft.sim.sensors import CableLength, Marker

__all__ = ["ObserverFeedback", "sensor_tables"]


def sensor_tables(sensors):
    """The device tables of `sensors` (bound, in order): per output its kind (0 marker position, 1 marker
    velocity, 2 cable length), point, axis and segment range; the points' nodes (P, 4; -1: fixed),
    weights (P, 4) and rest positions (P, 3) [m]."""
    kind, point, axis, s0, s1 = [], [], [], [], []
    nodes, weights, rest = [], [], []
    for sen in sensors:
        if isinstance(sen, Marker):
            emb = sen._embedded()
            p = len(nodes)
            nodes.append(np.asarray(emb.nodes[0], dtype=np.int64))
            weights.append(np.asarray(emb.weights[0], dtype=np.float64))
            rest.append(np.asarray(sen.point, dtype=np.float64))
            for a in range(3):
                kind.append(0), point.append(p), axis.append(a), s0.append(0), s1.append(0)
            if sen.measure_velocity:
                for a in range(3):
                    kind.append(1), point.append(p), axis.append(a), s0.append(0), s1.append(0)
        elif isinstance(sen, CableLength):
            cab = sen._cable()
            p = len(nodes)
            for j in range(cab.num_points):
                nodes.append(np.asarray(cab.nodes[j], dtype=np.int64))
                weights.append(np.asarray(cab.weights[j], dtype=np.float64))
                rest.append(np.asarray(cab.rest[j], dtype=np.float64))
            kind.append(2), point.append(p), axis.append(0), s0.append(p), s1.append(p + cab.num_points - 1)
        else:
            raise ModelError(f"ObserverFeedback: no device measurement for the sensor {sen!r} (kind "
                             f"{getattr(sen, 'kind', '?')!r}); markers and cable encoders are supported")
    i32 = lambda a: np.asarray(a, dtype=np.int32)  # noqa: E731
    return dict(kind=i32(kind), point=i32(point), axis=i32(axis), seg_start=i32(s0), seg_end=i32(s1),
                nodes=np.asarray(nodes, dtype=np.int32).reshape(-1, 4),
                weights=np.asarray(weights, dtype=np.float64).reshape(-1, 4),
                rest=np.asarray(rest, dtype=np.float64).reshape(-1, 3))


class ObserverFeedback:
    """The output feedback `ofb` (an OutputFeedback: A_d, B_d, C_r, G, L, u0, y0, dt) run on a Simulator's
    device from its robot's sensors (module docstring).

    Args:
        simulator: the Simulator; its dt and its robot's sensors (names and signature) must be the
            observer's (``check_observer``: ModelError otherwise).
        ofb: the OutputFeedback (design_observer / kalman_observer).
        xi0: the initial estimate (r,) (default 0: the equilibrium; ``ofb.initial_estimate(x)`` for a known
            start).
        u_min, u_max: tension limits [N] (scalars or (m,)); default unbounded (pull_only: u_min >= 0).
        noisy: use the sensors' noise (default True: the readings the Simulator records as measurements).
        history: steps of estimates / readings to keep on the device (0: none).
    """

    implicit = False

    def __init__(self, simulator, ofb, *, xi0=None, u_min=-np.inf, u_max=np.inf, noisy=True, history=0):
        model, robot = simulator.model, simulator.robot
        if not simulator.sensors:
            raise ModelError("ObserverFeedback: the robot has no sensors, and the observer reads "
                             f"{ofb.p} outputs ({ofb.output_names}); add the sensors it was designed for before "
                             "building the Simulator")
        check_observer(ofb, simulator.dt, simulator.output_names, robot.sensor_signature())
        p = len(simulator.output_names)
        m, r = robot.num_cables, ofb.r
        if p != ofb.p:
            raise ModelError(f"ObserverFeedback: the observer reads {ofb.p} outputs and the robot's sensors give {p}")
        if ofb.m != m or np.shape(ofb.L) != (m, r):
            raise ModelError(f"ObserverFeedback: the observer drives {ofb.m} cables with L of shape "
                             f"{np.shape(ofb.L)}, and the robot has {m} cables (expected L ({m}, {r}))")
        if ofb.W.shape[0] != 2 * robot.free_dofs.size:
            raise ModelError(f"ObserverFeedback: the observer's basis has {ofb.W.shape[0]} rows, and the robot has "
                             f"2 x {robot.free_dofs.size} states (x = (v, d) of its free DOFs): another robot")
        if simulator.graph and ((noisy and np.any(_sensors.noise_std(simulator.sensors) > 0)) or history):
            raise ModelError("ObserverFeedback: a noisy observer uploads each step's noise from the host and the "
                             "history is written at the host's step count, which a captured CUDA graph cannot replay; "
                             "build the Simulator with graph=False (or use noisy=False and history=0)")
        if simulator.pull_only:
            u_min = np.maximum(u_min, 0.0)
        self.sim, self.model, self.robot, self.ofb = simulator, model, robot, ofb
        self.m, self.r, self.p = m, r, p
        self.noisy = bool(noisy)
        self.std = _sensors.noise_std(simulator.sensors)
        self._has_noise = self.noisy and bool(np.any(self.std > 0))
        dev, S, npd = model.device, model.scalar, model.np_dtype
        self.kernels = observer_kernels(S)
        self.tension_kernel = controller_kernels(S)["feedback_tensions"]   # u = clamp(u0 + L xi), as StateFeedback's
        arr = lambda a: wp.array(np.ascontiguousarray(a, dtype=npd), dtype=S, device=dev)  # noqa: E731
        i32 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=wp.int32, device=dev)  # noqa: E731
        t = sensor_tables(simulator.sensors)
        self.tables = {k: i32(t[k]) for k in ("kind", "point", "axis", "seg_start", "seg_end")}
        self.tables["nodes"] = wp.array(t["nodes"], dtype=wp.int32, device=dev)
        vec4 = wp.types.vector(4, S)
        self.tables["weights"] = wp.array(t["weights"].astype(npd), dtype=vec4, device=dev)
        self.tables["rest"] = wp.array(t["rest"].astype(npd), dtype=wp.types.vector(3, S), device=dev)
        self.A_d, self.B_d, self.C_r, self.G, self.L = (arr(getattr(ofb, k)) for k in ("A_d", "B_d", "C_r", "G", "L"))
        bound = lambda b: np.broadcast_to(np.asarray(b, dtype=np.float64), (m,))  # noqa: E731
        self.u_min_np, self.u_max_np = bound(u_min), bound(u_max)
        self.u0_np = np.asarray(ofb.u0, dtype=np.float64).reshape(m)
        self.u0, self.y0 = arr(self.u0_np), arr(np.asarray(ofb.y0, dtype=np.float64).reshape(p))
        self.u_min = arr(np.where(np.isfinite(self.u_min_np), self.u_min_np, -1e30))
        self.u_max = arr(np.where(np.isfinite(self.u_max_np), self.u_max_np, 1e30))
        self.noise = wp.zeros(p, dtype=S, device=dev)
        # on the cpu device the host writes the noise into the array's memory (no copy launch)
        self._noise_view = self.noise.numpy() if dev.is_cpu else None
        self.y = wp.zeros(p, dtype=S, device=dev)
        self.nu = wp.zeros(p, dtype=S, device=dev)
        self.xi = wp.zeros(r, dtype=S, device=dev)
        self.xi_next = wp.zeros(r, dtype=S, device=dev)
        self._u = wp.zeros(max(m, 1), dtype=S, device=dev)
        self.saturated = wp.zeros(max(m, 1), dtype=wp.int32, device=dev)
        self.saturated_count = wp.zeros(max(m, 1), dtype=wp.int32, device=dev)
        self.history = int(history)
        self.xi_history = wp.zeros((self.history + 1, r), dtype=S, device=dev)
        self.y_history = wp.zeros((max(self.history, 1), p), dtype=S, device=dev)
        self._tensions = self._u
        self.reset(xi0)

    # ------------------------------------------------------------ state
    def reset(self, xi0=None):
        """Set the estimate to xi0 (default 0) and restart the history."""
        xi0 = np.zeros(self.r) if xi0 is None else np.asarray(xi0, dtype=np.float64).reshape(self.r)
        if not np.all(np.isfinite(xi0)):
            raise ModelError("ObserverFeedback: the initial estimate xi0 must be finite")
        self.xi.assign(xi0.astype(self.model.np_dtype))
        self.xi_history.zero_()
        self.xi_history[0:1].assign(xi0.reshape(1, -1).astype(self.model.np_dtype))
        self.steps = 0

    def estimate(self) -> np.ndarray:
        """The current estimate xi (r,) (reads the device)."""
        return self.xi.numpy().astype(np.float64)

    def estimates(self) -> np.ndarray:
        """(min(steps, history) + 1, r) the estimates xi_0, xi_1, ... of the steps since the last reset."""
        n = min(self.steps, self.history)
        return self.xi_history.numpy()[: n + 1].astype(np.float64)

    def readings(self) -> np.ndarray:
        """(min(steps, history), p) the readings y_0, y_1, ... the observer used (noise included)."""
        n = min(self.steps, self.history)
        return self.y_history.numpy()[:n].astype(np.float64)

    # ------------------------------------------------------------ per step
    def update_tensions(self, q_n, v_k, h, tensions, first=True):
        """Once per step, at its start (``first``): measure, apply u_k, step the estimate; then held."""
        if not first:
            return
        k, dev = self.kernels, self.model.device
        if self._has_noise:
            z = _sensors.reading_noise(self.sim.sensors, self.sim.sensor_seed, [self.sim.steps])[0]
            if self._noise_view is not None:
                self._noise_view[:] = z
            else:
                self.noise.assign(z.astype(self.model.np_dtype))
        t = self.tables
        wp.launch(k["measure_innovation"], self.p, device=dev, inputs=[
            q_n, v_k, t["kind"], t["point"], t["axis"], t["seg_start"], t["seg_end"], t["nodes"], t["weights"],
            t["rest"], self.noise, self.y0, self.C_r, self.xi, self.y, self.nu])
        if self.m:
            wp.launch(self.tension_kernel, self.m, device=dev, inputs=[
                self.xi, self.L, self.u0, self.u_min, self.u_max, tensions, self.saturated, self.saturated_count])
        wp.launch(k["observer_update"], self.r, device=dev, inputs=[
            self.xi, tensions, self.u0, self.nu, self.A_d, self.B_d, self.G, self.xi_next])
        slot = self.steps if self.steps < self.history else -1
        wp.launch(k["observer_advance"], self.r, device=dev, inputs=[
            self.xi_next, self.y, slot, self.xi, self.xi_history, self.y_history])
        self._tensions = tensions
        self.steps += 1

    # ------------------------------------------------------------ records (StateFeedback's protocol)
    def reset_counters(self):
        self.saturated_count.zero_()

    def counters(self):
        c = self.saturated_count.numpy()[: self.m]
        return dict(saturated_steps_per_cable=c.tolist(), saturated_steps=int(c.max()) if c.size else 0,
                    feedback="observer (explicit)", observer_steps=int(self.steps),
                    sensor_noise="host draws default_rng((sensor_seed, step)) uploaded per step" if self._has_noise
                    else "none")

    def last_tensions(self):
        return self._tensions.numpy()[: self.m].astype(np.float64)

    def initial_tensions(self, simulator):
        """u at the current estimate (recorded at t = 0): clamp(u0 + L xi_0); the estimate is not stepped."""
        xi = self.estimate()
        return np.clip(self.u0_np + np.asarray(self.ofb.L, float) @ xi, self.u_min_np, self.u_max_np)
