"""`Simulator`: the friendly front of a robot's Model, State, Control and solver."""
from __future__ import annotations

import functools
import logging
import time as _time
import warnings

import numpy as np
import warp as wp

from warpsoft.errors import InvertedElementsError, ModelError, SimulationError
from warpsoft.kernels.inversion import inversion_kernels
from warpsoft.solvers.implicit_euler import ImplicitEuler
from warpsoft.sim import sensors as _sensors
from warpsoft.sim.trajectory import Trajectory

log = logging.getLogger("warpsoft")


class Simulator:
    """Simulate a `SoftRobot` with implicit Euler on a Warp device.

    Args:
        robot: the SoftRobot (frozen by this call).
        dt: time step [s] (> 0).
        device: "cpu" or "cuda:0" (any Warp device).
        dtype: "float64" (default; linearisation and control need it) or "float32".
        pull_only: clamp negative cable tensions at 0 (cables only pull); by
            default they are allowed (the paper's idealisation) and counted.
        initial_positions, initial_velocities: (N, 3) [m], [m/s]; default rest, 0.
        linear_solver: the implicit step's linear solver: an object of warpsoft.solvers
            (LaggedCholesky(), Cholesky(), LaggedLU(), Direct(), ScipyCG(), FusedCG(...), WarpCG(...)) or
            its name ("auto", default: LaggedCholesky on the cpu device, FusedCG on CUDA); docs/solvers.md.
        newton_iterations, max_speed, assembly: of `ImplicitEuler` (1 linearised solve per step
            as SOFA; a node faster than max_speed [m/s] means the step ran away; the experimental
            assembly object).
        graph: capture each step (assembly, preconditioned CG with a device-side
            stopping test, cable forces, an explicit controller's kernels) once as a graph
            and replay it, so a step makes no host synchronisation. None (default): on CUDA
            devices that support conditional graph nodes (CUDA 12.4+ driver) with a device
            linear solver. True on the cpu device uses Warp's experimental CPU graph capture.
            A controller's implicit (Woodbury) treatment is captured too.
        on_inversion: what a step that leaves tetrahedra inverted (det F <= 0) does: "raise"
            (default) an InvertedElementsError naming the step, the count and the worst element,
            or "warn" once per run and go on. Each step counts them with a per-tetrahedron kernel
            (checked every step on the cpu device, at each recorded sample on CUDA); a
            trajectory holds the count per sample (`inverted_elements`).
        sensor_seed: the seed (an integer >= 0) of the sensors' Gaussian noise (the robot's
            `sensors`, warpsoft.sim.sensors): the noise of the reading at step k is drawn from
            numpy.random.default_rng((sensor_seed, k)), so the same seed gives the same noisy readings,
            whichever code reads them (`measure`, the trajectory's `measurements`).

    Sensors: a trajectory records the robot's sensor outputs at each sample (`outputs`, noise-free,
    and `measurements` with noise when a sensor has noise_std > 0), computed on the host from the
    recorded states; `measure()` reads them at the current state (for a controller that reads its
    sensors, e.g. an observer in a tensions callback).
    """

    def __init__(self, robot, dt=0.01, device="cpu", dtype="float64", *, linear_solver="auto", newton_iterations=1,
                 max_speed=1.0e3, assembly=None, pull_only=False, initial_positions=None, initial_velocities=None,
                 graph=None, on_inversion="raise", sensor_seed=0):
        if not (np.isfinite(dt) and dt > 0):
            raise ModelError(f"Simulator: dt must be a positive time step in seconds; got {dt!r}")
        if on_inversion not in ("raise", "warn"):
            raise ModelError(f"Simulator: on_inversion must be 'raise' or 'warn'; got {on_inversion!r}")
        self.on_inversion = on_inversion
        from warpsoft.sim.robot import _is_integer

        if not _is_integer(sensor_seed) or int(sensor_seed) < 0:
            raise ModelError(f"Simulator: sensor_seed must be an integer >= 0 (the seed of the sensors' noise); got "
                             f"{sensor_seed!r}")
        self.sensor_seed = int(sensor_seed)
        _check_options(device, dtype, newton_iterations, max_speed)
        self.robot = robot.freeze()
        self.sensors = tuple(robot.sensors)  # frozen with the robot
        self.dt = float(dt)
        self.pull_only = bool(pull_only)
        self.model = robot.model(device, dtype)
        self.control = self.model.control()
        self._states = [self.model.state(), self.model.state()]
        self._assigned_u = None  # the host tensions last copied to the device
        self._inv_kernel = inversion_kernels(self.model.scalar)["count_inverted"]
        self._inv_one = wp.zeros(1, dtype=wp.int32, device=self.model.device)  # a step's count outside run
        self._inv_run = None  # (steps,) counts of the steps of the current run, slot = step in the run
        self._inv_slot = 0
        self._inv_warned = False
        self._solver_options = dict(linear_solver=linear_solver, newton_iterations=newton_iterations,
                                    max_speed=max_speed, assembly=assembly)
        self._make_solver(graph)
        self.reset(initial_positions, initial_velocities)

    def _make_solver(self, graph):
        self.solver = ImplicitEuler(self.model, **self._solver_options)
        dev = self.model.device
        warp_cg = self.solver.on_device
        conditional = dev.is_cpu or wp.is_conditional_graph_supported()
        if graph and not (warp_cg and conditional):
            raise ModelError(
                f"graph=True needs a device linear solver (FusedCG, WarpCG) and, on CUDA, conditional graph nodes (CUDA 12.4+ "
                f"driver); got solver {self.solver.linear_solver!r} on {dev}"
                + ("" if conditional else " without conditional graph support")
            )
        self.graph = (dev.is_cuda and warp_cg and conditional) if graph is None else bool(graph)
        self._graphs = {}  # (input state index, feedback) -> captured step
        self._loaded = False  # Warp modules of the device-side step loaded (a first uncaptured step ran)
        self._graph_option = graph

    def configure_solver(self, linear_solver=None, **options):
        """Change the implicit solver (`linear_solver`, and newton_iterations, max_speed, assembly
        as the constructor takes them) keeping the state and the clock: the solver, its
        preconditioner and the captured step graphs are made anew. Returns self."""
        unknown = sorted(set(options) - {"newton_iterations", "max_speed", "assembly"})
        if unknown:
            raise ModelError(f"configure_solver takes linear_solver, newton_iterations, max_speed and assembly; got "
                             f"{unknown}")
        if linear_solver is not None:
            options["linear_solver"] = linear_solver
        o = dict(self._solver_options, **options)
        _check_options(self.model.device, self.model.dtype, o["newton_iterations"], o["max_speed"])
        self._solver_options.update(options)
        self._make_solver(self._graph_option)
        self.solver.reset_counter(self.steps)
        return self

    @property
    def device(self):
        return self.model.device

    @property
    def state(self):
        return self._states[0]

    def reset(self, positions=None, velocities=None, time=0.0):
        """Set the state (default: rest shape at rest) and the clock [s]."""
        N = self.robot.num_nodes
        for name, a in (("positions", positions), ("velocities", velocities)):
            if a is None:
                continue
            try:
                a = np.asarray(a, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ModelError(f"Simulator.reset: {name} must be an ({N}, 3) array of numbers ({exc})") from None
            if a.shape != (N, 3):
                raise ModelError(f"Simulator.reset: {name} must have shape ({N}, 3); got {a.shape}")
            bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
            if bad.size:
                raise ModelError(
                    f"Simulator.reset: {name} of nodes {bad[:8].tolist()}{' ...' if bad.size > 8 else ''} ({bad.size} "
                    f"in all) are NaN or infinite (first: node {int(bad[0])} at {a[bad[0]].tolist()}); give finite "
                    f"{name}")
        q = self.robot.mesh.nodes if positions is None else positions
        v = np.zeros((N, 3)) if velocities is None else velocities
        self._states[0].q.assign(np.asarray(q, dtype=self.model.np_dtype))
        self._states[0].v.assign(np.asarray(v, dtype=self.model.np_dtype))
        self.time = float(time)
        self.steps = 0
        self.solver.reset_counter(0)
        self.solver.reset_history()
        self._inv_warned = False

    def positions(self) -> np.ndarray:
        return self.state.q.numpy().astype(np.float64)

    def velocities(self) -> np.ndarray:
        return self.state.v.numpy().astype(np.float64)

    # ---------------------------------------------------------------- sensors
    @property
    def output_names(self) -> list:
        """The names of the sensor outputs, one per entry of `measure()` (e.g. "tip.x", "top.length")."""
        return _sensors.output_names(self.sensors)

    def measure(self, noisy=True) -> np.ndarray:
        """(p,) the robot's sensors read at the current state, in SI units (m, m/s), ordered as
        `output_names`: with `noisy` plus the Gaussian noise of each sensor's noise_std, the draw of
        the current step (`sensor_seed`, `steps`), the same the trajectory records for this step (so
        calling it twice in one step gives the same reading). Reads the state from the device."""
        if not self.sensors:
            raise ModelError("Simulator.measure: the robot has no sensors; add them before building the simulator "
                             "(robot.add_marker(...), robot.add_cable_sensor(...))")
        y = _sensors.measure_all(self.sensors, self.positions(), self.velocities())
        if noisy:
            y = y + _sensors.reading_noise(self.sensors, self.sensor_seed, [self.steps])[0]
        return y

    # ------------------------------------------------------------------ steps
    def _tension_source(self, tensions):
        """Normalise `tensions` into (host_fn or None, device feedback or None)."""
        m = self.robot.num_cables
        if tensions is None:
            u = np.zeros(m)
            return (lambda t, s: u), None
        if hasattr(tensions, "feedback_for"):
            return None, tensions.feedback_for(self)
        if hasattr(tensions, "update_tensions"):  # a device feedback (warpsoft.control.feedback.StateFeedback)
            if getattr(tensions, "sim", self) is not self:
                raise ModelError("this StateFeedback was built for another Simulator")
            return None, tensions
        if callable(tensions):
            return tensions, None
        u = self.robot.check_tensions(tensions, "Simulator tensions")
        return (lambda t, s: u), None

    def _host_tensions(self, fn):
        view = _StateView(self)
        try:
            u = fn(self.time, view)
        except Exception as exc:
            raise ModelError(f"the tensions callback failed at t = {self.time:.4g} s: {exc}") from exc
        try:
            u = np.asarray(u, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"the tensions callback returned {u!r} at t = {self.time:.4g} s, not numbers ({exc}); it "
                             f"must return {self.robot.num_cables} finite tension(s) [N]") from None
        if u.shape != (self.robot.num_cables,) or not np.all(np.isfinite(u)):
            raise ModelError(
                f"the tensions callback returned {u.tolist() if u.size < 20 else u.shape} at t = {self.time:.4g} s; "
                f"it must return {self.robot.num_cables} finite tension(s) [N]"
            )
        return u

    def step(self, tensions=None, feedback=None):
        """One implicit step of dt under `tensions` (m,) [N] (host) or a device `feedback`."""
        if feedback is None:
            u = np.zeros(self.robot.num_cables) if tensions is None else self.robot.check_tensions(tensions)
            if self.pull_only:
                u = np.maximum(u, 0.0)
            # a host-to-device copy waits for the device: skip it while the tensions stay the same
            if self.robot.num_cables and not np.array_equal(u, self._assigned_u):
                self.control.tensions.assign(u.astype(self.model.np_dtype))
                self._assigned_u = u.copy()
        else:
            self._assigned_u = None  # the feedback writes the tensions on the device
        s_in, s_out = self._states
        if self.graph:
            self._graph_step(s_in, s_out, feedback)
        else:
            self.solver.step(s_in, s_out, self.control, self.dt, feedback=feedback)
        self._states.reverse()
        self.steps += 1
        self.time += self.dt
        buf, slot = self._count_inversions()
        if self.model.device.is_cpu:
            self._check()
            n = int(buf.numpy()[slot])
            if n:
                self._inverted(self.steps - 1, n)

    def _count_inversions(self):
        """Launch the inversion count of the current state into its slot (no host synchronisation):
        the run's buffer while a run has slots left (a run stopped by an error leaves its buffer,
        still read right on the cpu), else a one-slot buffer."""
        if self._inv_run is not None and self._inv_slot < len(self._inv_run):
            buf, slot = self._inv_run, self._inv_slot
            self._inv_slot += 1
        else:
            buf, slot = self._inv_one, 0
            buf.zero_()
        wp.launch(self._inv_kernel, dim=self.model.num_tets, inputs=[self.state.q, self.model.tets, slot, buf],
                  device=self.model.device)
        return buf, slot

    def inverted_elements(self, positions=None):
        """(count, worst element, its det F) of the tetrahedra inverted (det F <= 0) at `positions`
        (default the current state), computed on the host."""
        from warpsoft.mesh.tetmesh import signed_volumes

        q = self.positions() if positions is None else np.asarray(positions, dtype=np.float64)
        mesh = self.robot.mesh
        with np.errstate(invalid="ignore"):
            detF = signed_volumes(q, mesh.tets) / mesh.volumes()
        detF = np.where(np.isfinite(detF), detF, np.inf)
        worst = int(np.argmin(detF))
        return int(np.count_nonzero(detF <= 0)), worst, float(detF[worst])

    def _inverted(self, step, count, now=False):
        """Raise or warn (once per run) for `count` elements inverted at the end of `step`."""
        if self.on_inversion == "warn" and self._inv_warned:
            return
        _, worst, det = self.inverted_elements()
        nodes = self.robot.mesh.tets[worst].tolist()
        where = (f"now, at t = {self.time:.4g} s" if now else "there")
        msg = (f"{count} of {self.robot.mesh.num_tets} tetrahedra are inverted (det F <= 0) after step {step} "
               f"(t = {(step + 1) * self.dt:.4g} s); the worst {where} is element {worst} (nodes {nodes}, det F = "
               f"{det:.3g}): the loads are too large for this mesh and step (the body is turned inside out); lower "
               "the tensions or dt, or refine the mesh")
        if self.on_inversion == "raise":
            raise InvertedElementsError(msg + ", or pass Simulator(..., on_inversion='warn') to go on and count them",
                                        step=step, count=count, worst=worst)
        self._inv_warned = True
        log.warning("%s", msg)
        warnings.warn(msg + " (on_inversion='warn': the run goes on; the trajectory counts them per sample)",
                      RuntimeWarning, stacklevel=3)

    def _graph_step(self, s_in, s_out, feedback):
        """Replay the captured step s_in -> s_out (capturing it the first time).

        The first device-side step runs uncaptured, so that every Warp module is loaded
        before a capture; the two directions of the state swap are captured separately."""
        if not self._loaded:
            self.solver.step(s_in, s_out, self.control, self.dt, feedback=feedback, device_side=True)
            self._loaded = True
            return
        key = (id(s_in), id(feedback))
        entry = self._graphs.get(key)
        if entry is None or entry[1] is not feedback:
            self.solver.prepare(self.dt)
            with wp.ScopedCapture(device=self.model.device) as capture:
                self.solver.step(s_in, s_out, self.control, self.dt, feedback=feedback, device_side=True)
            entry = self._graphs[key] = (capture.graph, feedback)
        wp.capture_launch(entry[0])

    def _check(self):
        bad = self.solver.failed_step()
        if bad is not None:
            raise SimulationError(
                f"the simulation diverged at step {bad} (t = {(bad + 1) * self.dt:.4g} s): a velocity became NaN or "
                f"exceeded max_speed = {self.solver.max_speed:g} m/s; reduce dt, tighten the solve tolerance, "
                "or check the loads and the controller"
            )

    def run(self, duration, tensions=None, *, record_every=1, progress=False, reset=False) -> Trajectory:
        """Simulate for `duration` [s] from the current state.

        `tensions`: None (zero), an (m,) array [N], a callable
        `tensions(t, state) -> (m,)` (state has .positions, .velocities, .time),
        or a controller (an object with `feedback_for(simulator)`, run as a
        per-step device kernel). Returns a `Trajectory` sampled every
        `record_every` steps (the first sample is the initial state). On CUDA each
        sample reads the state back and so waits for the device: for speed, record
        every k steps and give constant tensions or a controller rather than a
        callback (which reads the state whenever it asks for positions or velocities).

        `duration` is run as round(duration / dt) steps: shorter than one step raises
        ModelError, not a whole number of steps warns (info["duration"] is the time run).
        """
        n_steps = self._check_run_options(duration, record_every)
        record_every = int(record_every)
        if reset:
            self.reset()
        fn, feedback = self._tension_source(tensions)
        m = self.robot.num_cables
        times, qs, vs, us, inv, sample_steps = [], [], [], [], [], []
        counts = dict(negative_tension_steps=0, clamped_steps=0)
        self._inv_run = wp.zeros(n_steps, dtype=wp.int32, device=self.model.device)
        self._inv_slot = 0
        self._inv_warned = False
        inv_read = [0]  # steps of this run whose counts were read back
        step0 = self.steps
        if feedback is not None:
            feedback.reset_counters()

        def current_u():
            if feedback is not None:
                return feedback.last_tensions()
            return self.control.tensions.numpy()[:m].astype(np.float64)

        def record(u, n_inverted):
            times.append(self.time)
            qs.append(self.positions())
            vs.append(self.velocities())
            us.append(np.asarray(u, dtype=np.float64).copy())
            inv.append(n_inverted)
            sample_steps.append(self.steps)

        def inverted_since_last():
            """Max count over the steps since the last sample (reads the counts back: a sync on CUDA)."""
            a, b = inv_read[0], self._inv_slot
            c = self._inv_run[a:b].numpy() if b > a else np.zeros(0, dtype=np.int32)  # only the new slots
            first = np.flatnonzero(c)
            if first.size and not self.model.device.is_cpu:  # the cpu device checked every step
                k = int(first[0])
                self._inverted(step0 + inv_read[0] + k, int(c[k]), now=True)
            inv_read[0] = self._inv_slot
            return int(c.max()) if c.size else 0

        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, desc="simulating", unit="step", leave=False)
        t0 = _time.perf_counter()
        its0, unconv0 = self.solver.total_iterations, self.solver.unconverged_solves
        # exactly one of fn (host tensions) and feedback (device kernel) is set
        u_first = self._host_tensions(fn) if fn is not None else feedback.initial_tensions(self)
        applied_first = np.maximum(u_first, 0.0) if (fn is not None and self.pull_only) else u_first
        record(applied_first, self.inverted_elements()[0])
        for i in range(n_steps):
            if fn is not None:
                u = u_first if i == 0 else self._host_tensions(fn)
                if np.any(u < 0):
                    counts["negative_tension_steps"] += 1
                    if self.pull_only:
                        counts["clamped_steps"] += 1
                self.step(u)
            else:
                self.step(feedback=feedback)
            if (i + 1) % record_every == 0 or i + 1 == n_steps:
                if not self.model.device.is_cpu:
                    self._check()
                record(current_u(), inverted_since_last())
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        wp.synchronize_device(self.model.device)
        self._check()
        per_step = self._inv_run.numpy()[: self._inv_slot].copy()
        self._inv_run = None
        wall = _time.perf_counter() - t0
        unconverged = self.solver.unconverged_solves - unconv0
        if unconverged and self.solver.on_device:
            log.warning("%d linear solve(s) of this run stopped at max_iterations = %d above tol = %.1e",
                        unconverged, self.solver.max_iterations, self.solver.tol)
        info = dict(steps=n_steps, wall_time_s=wall, device=str(self.model.device), dtype=self.model.dtype,
                    linear_solver=self.solver.linear_solver, solve_tolerance=self.solver.tol,
                    linear_iterations=self.solver.total_iterations - its0, pull_only=self.pull_only,
                    unconverged_solves=self.solver.unconverged_solves, duration=n_steps * self.dt,
                    inverted_steps=int(np.count_nonzero(per_step)),
                    max_inverted_elements=int(per_step.max()) if per_step.size else 0,
                    first_inverted_step=(step0 + int(np.flatnonzero(per_step)[0])) if per_step.any() else None,
                    on_inversion=self.on_inversion, **counts)
        if feedback is not None:
            info.update(feedback.counters())
        rb = self.robot
        cable_paths = [np.stack([cab.positions(q) for q in qs]) for cab in rb.cables]
        Q, V = np.stack(qs), np.stack(vs)
        outputs = _sensors.measure_samples(self.sensors, Q, V)
        measurements = None
        if np.any(_sensors.noise_std(self.sensors) > 0):
            measurements = outputs + _sensors.reading_noise(self.sensors, self.sensor_seed, sample_steps)
            info["sensor_seed"] = self.sensor_seed
        return Trajectory(times=np.array(times), positions=Q, velocities=V,
                          tensions=np.stack(us).reshape(len(times), m), surface=rb.mesh.surface_triangles(),
                          fixed_nodes=rb.fixed_nodes, cable_paths=cable_paths,
                          cable_names=[c.name for c in rb.cables], dt=self.dt, info=info,
                          inverted_elements=np.array(inv, dtype=np.int64), outputs=outputs,
                          output_names=self.output_names, output_units=_sensors.output_units(self.sensors),
                          measurements=measurements, sample_steps=np.array(sample_steps, dtype=np.int64))

    def _check_run_options(self, duration, record_every) -> int:
        """The number of steps of `run(duration, record_every=...)`, or ModelError (before any work)."""
        try:
            d = float(duration)
        except (TypeError, ValueError):
            d = float("nan")
        if not (np.isfinite(d) and d > 0):
            raise ModelError(f"Simulator.run: duration must be > 0 s; got {duration!r}")
        from warpsoft.sim.robot import _is_integer

        if not _is_integer(record_every) or int(record_every) < 1:
            raise ModelError(f"Simulator.run: record_every must be an integer >= 1 (record every k-th step); "
                             f"got {record_every!r}")
        ratio = d / self.dt
        n_steps = int(round(ratio))
        if n_steps == 0:
            raise ModelError(f"Simulator.run: duration {d:g} s is shorter than half a step (dt = {self.dt:g} s), so "
                             f"no step would run; give a duration >= dt or a smaller dt")
        if abs(ratio - n_steps) > 1e-6:
            msg = (f"Simulator.run: duration {d:g} s is not a whole number of steps of dt = {self.dt:g} s; running "
                   f"{n_steps} steps ({n_steps * self.dt:.6g} s)")
            log.warning("%s", msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
        return n_steps


def _check_options(device, dtype, newton_iterations, max_speed):
    """ModelError for a Simulator's device, dtype, newton_iterations or max_speed out of range."""
    from warpsoft.sim.robot import _is_integer

    if str(dtype) not in ("float64", "float32") and dtype not in (wp.float64, wp.float32):
        raise ModelError(f"Simulator: dtype must be 'float64' or 'float32'; got {dtype!r}")
    try:
        wp.get_device(device)
    except Exception as exc:  # Warp raises ValueError or RuntimeError for unknown or absent devices
        raise ModelError(f"Simulator: device {device!r} is not a Warp device here ({exc}); use 'cpu' or 'cuda:0' "
                         f"(wp.get_cuda_device_count() = {wp.get_cuda_device_count()})") from None
    if not _is_integer(newton_iterations) or int(newton_iterations) < 1:
        raise ModelError(f"Simulator: newton_iterations must be an integer >= 1; got {newton_iterations!r}")
    try:
        ok = float(max_speed) > 0 and not np.isnan(float(max_speed))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ModelError(f"Simulator: max_speed must be a speed > 0 [m/s] (a faster node means the step ran away; "
                         f"inf: no limit); got {max_speed!r}")


class _StateView:
    """What a tensions callback sees: time [s], step, and positions [m] / velocities [m/s] (N, 3),
    read from the device only when the callback asks for them (a read waits for the device)."""

    def __init__(self, sim):
        self._sim = sim
        self.time = sim.time
        self.step = sim.steps

    @functools.cached_property
    def positions(self):
        return self._sim.positions()

    @functools.cached_property
    def velocities(self):
        return self._sim.velocities()
