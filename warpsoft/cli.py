"""The `warpsoft` command (also `python -m warpsoft`).

    warpsoft run SCENE.py [scene options]        run a scene script (its main(argv))
    warpsoft linearize SCENE.py -o model.npz     linear model of the scene's robot (.npz or .mat)
    warpsoft design model.npz proj.npz -o ctrl.npz [--lyapunov extended|energy] [--decay max|RATE]
    warpsoft export-usd traj.npz out.usda [--fps 60]

Each verb has --help. A scene script defines `main(argv)` and, for
`linearize`, `parser()` and `build_robot(args)` (see scenes/trunk.py).

A warpsoft error (or a missing file) ends a command with one line on stderr, `warpsoft VERB:
error: ...`, and exit status 2 (set WARPSOFT_TRACEBACK=1 for the traceback). A scene's common
options (--duration, --dt, --fps, --mesh, ...) are checked before any work (`check_scene_args`);
a scene run directly can do the same with `scene_main(parser(), run, argv)`.
"""
from __future__ import annotations

import argparse
import math
import os
import runpy
import sys
from pathlib import Path

from warpsoft.errors import ModelError, WarpsoftError

#: what a command reports in one line instead of a traceback
USER_ERRORS = (WarpsoftError, FileNotFoundError)


def _load_scene(path):
    p = Path(path)
    if not p.is_file():
        raise SystemExit(f"warpsoft: scene script {path!r} not found")
    return runpy.run_path(str(p), run_name="warpsoft_scene")


def check_scene_args(args, robot=None):
    """ModelError (or FileNotFoundError) for a scene's common options out of range, before any
    work: --duration, --dt (> 0, duration at least half a step), --fps (> 0), --r-v/--r-d (>= 1),
    --scale (> 0), tensions (finite), --mesh/--cables (existing files) and, given the robot,
    --release-cable (one of its cables). Options a scene does not have are skipped."""
    get = lambda name: getattr(args, name, None)  # noqa: E731

    def number(name, value):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ModelError(f"--{name.replace('_', '-')} must be a number; got {value!r}") from None

    for name in ("duration", "dt", "fps", "scale"):
        v = get(name)
        if v is not None and not (math.isfinite(number(name, v)) and float(v) > 0):
            raise ModelError(f"--{name.replace('_', '-')} must be a positive number; got {v!r}")
    if get("duration") is not None and get("dt") is not None and round(float(args.duration) / float(args.dt)) < 1:
        raise ModelError(f"--duration {args.duration:g} s is shorter than half a step (--dt {args.dt:g} s): no step "
                         "would run")
    for name in ("release_tension", "pretension", "snapshot_amplitude"):
        v = get(name)
        if v is not None and not math.isfinite(number(name, v)):
            raise ModelError(f"--{name.replace('_', '-')} must be a finite tension [N]; got {v!r}")
    for name in ("r_v", "r_d"):
        v = get(name)
        if v is not None and int(v) < 1:
            raise ModelError(f"--{name.replace('_', '-')} must be at least 1 mode; got {v!r}")
    for name in ("mesh", "cables"):
        v = get(name)
        if v and not Path(v).is_file():
            raise FileNotFoundError(f"--{name} {v!r}: no such file")
    c = get("release_cable")
    if c is not None:
        m = None if robot is None else robot.num_cables
        if int(c) < 0 or (m is not None and int(c) >= m):
            names = "" if robot is None else f" ({', '.join(cab.name for cab in robot.cables)})"
            raise ModelError(f"--release-cable {c} is not a cable of the robot: give 0..{'m-1' if m is None else m - 1}"
                             f"{names}")


def _fail(verb, exc):
    """One line on stderr and exit status 2 (the traceback with WARPSOFT_TRACEBACK=1)."""
    if os.environ.get("WARPSOFT_TRACEBACK"):
        raise exc
    msg = " ".join(str(exc).split()) or type(exc).__name__
    print(f"{verb}: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def scene_main(parser, run, argv=None):
    """A scene's main: parse `argv` with `parser`, check the common options
    (`check_scene_args`), call `run(args)`, and report a warpsoft error or a missing file in
    one line (exit status 2) instead of a traceback."""
    args = parser.parse_args(argv)
    try:
        check_scene_args(args)
        return run(args)
    except USER_ERRORS as exc:
        _fail(parser.prog, exc)


def json_default(x):
    """`json.dumps(..., default=json_default)` for a scene's metrics.json: numpy arrays as lists,
    numpy scalars as Python numbers, complex numbers as [real, imag], anything else as its str."""
    import numpy as np
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, complex):
        return [x.real, x.imag]
    return str(x)


def cmd_run(args, rest):
    scene = _load_scene(args.scene)
    if "main" not in scene:
        raise SystemExit(f"warpsoft run: {args.scene} defines no main(argv)")
    if "parser" in scene:  # check the common options before the scene starts its work
        check_scene_args(scene["parser"]().parse_args(rest))
    scene["main"](rest)


def cmd_linearize(args, rest):
    scene = _load_scene(args.scene)
    if "build_robot" not in scene or "parser" not in scene:
        raise SystemExit(f"warpsoft linearize: {args.scene} must define parser() and build_robot(args)")
    sargs = scene["parser"]().parse_args(rest)
    robot = scene["build_robot"](sargs)
    u0 = None if args.pretension is None else [args.pretension] * robot.num_cables
    lin = robot.linearize(u0)
    out = Path(args.output)
    if out.suffix == ".mat":
        lin.to_mat(out)
    else:
        lin.save(out)
    print(f"linear model: n = {lin.n} free DOFs, m = {lin.m} cables -> {out}")


def cmd_design(args, rest):
    import numpy as np

    from warpsoft.control.design import design_controller
    from warpsoft.linear.linear_model import LinearModel
    from warpsoft.reduction.projection import Projection

    lin = LinearModel.load(args.model)
    proj = Projection.load(args.projection)
    decay = args.decay if args.decay == "max" else float(args.decay)
    ctrl = design_controller(lin, proj, lyapunov=args.lyapunov, eps=args.eps, decay=decay, u0=lin.u0, dt=args.dt)
    ctrl.save(args.output)
    c = ctrl.certificate
    print(f"{c.kind}: lambda = {c.lam:.6g}, verified = {c.verified} ({c.method}); ||L|| = {np.linalg.norm(ctrl.L):.4g}"
          f" -> {args.output}")


def cmd_export_usd(args, rest):
    from warpsoft.io import usd
    from warpsoft.sim.trajectory import Trajectory

    tr = Trajectory.load(args.trajectory)
    path = usd.write(tr, args.output, fps=args.fps)
    print(f"{tr.num_frames} samples over {tr.duration:.3g} s -> {path}")


def quiet_warp():
    """Keep Warp's module-load timings and init banner out of a command's output (Warp's own
    global configuration: the command line sets it, importing warpsoft does not)."""
    import warp as wp

    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING
    else:  # older warp-lang
        wp.config.quiet = True


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    quiet_warp()
    ap = argparse.ArgumentParser(prog="warpsoft", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="verb", required=True)
    p = sub.add_parser("run", help="run a scene script", add_help=False)
    p.add_argument("scene")
    p.set_defaults(fn=cmd_run)
    # no abbreviations: the options that follow belong to the scene (its --out is not our --output)
    p = sub.add_parser("linearize", help="write the linear model of a scene's robot (.npz or .mat)", allow_abbrev=False)
    p.add_argument("scene")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--pretension", type=float, default=None, help="u0 on every cable [N]")
    p.set_defaults(fn=cmd_linearize)
    p = sub.add_parser("design", help="design a certified controller from a linear model and a projection")
    p.add_argument("model")
    p.add_argument("projection")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--lyapunov", choices=["extended", "energy"], default="extended")
    p.add_argument("--eps", type=float, default=None,
                   help="the paper's P_eps (eq. 32) with this eps (default: the uncapped family, searched)")
    p.add_argument("--decay", default="max")
    p.add_argument("--dt", type=float, default=None,
                   help="certify the sampled loop at this step [s] (default: the continuous closed loop)")
    p.set_defaults(fn=cmd_design)
    p = sub.add_parser("export-usd", help="export a saved trajectory (.npz) to USD (.usda/.usdc)")
    p.add_argument("trajectory")
    p.add_argument("output")
    p.add_argument("--fps", type=float, default=60.0)
    p.set_defaults(fn=cmd_export_usd)
    if argv and argv[0] == "run" and len(argv) > 1 and argv[1] not in ("-h", "--help"):
        args = ap.parse_args(argv[:2])
        return _call(args, argv[2:])
    args, rest = ap.parse_known_args(argv)
    if rest and args.verb != "linearize":
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    return _call(args, rest)


def _call(args, rest):
    try:
        return args.fn(args, rest)
    except USER_ERRORS as exc:
        _fail(f"warpsoft {args.verb}", exc)


if __name__ == "__main__":
    main()
