"""Ready-made robots: the SoftRobots-like cable-driven trunk of the paper, defined once.

`trunk_robot` builds the trunk as the SoftRobots Trunk scene describes it (silicone of
E = 450 kPa, nu = 0.45, 1080 kg/m^3; Rayleigh damping a = b = 0.1; gravity along -y; the base
clamped by the 40 x 40 x 20 mm box at z = 0; eight cables) on the generated mesh
(`warpsoft.mesh.trunk`) or on a mesh the user gives. `softrobots_trunk` loads the SOFA scene's
own files (volume mesh and cable routing, in millimetres) into the same robot.

The mass model is an explicit choice: "lumped" (default, the row sums of the consistent mass)
or "uniform" with `total_mass` (SOFA's UniformMass: the same mass on every node; the SOFA
scene gives its trunk 0.042 kg, which `softrobots_trunk` takes by default).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from warpsoft.errors import ModelError
from warpsoft.mesh import TetMesh, trunk, trunk_cables
from warpsoft.sim import Material, SoftRobot

#: the SoftRobots Trunk scene's silicone: Young's modulus [Pa], Poisson ratio, density [kg/m^3]
TRUNK_MATERIAL = dict(young=450e3, poisson=0.45, density=1080.0)
#: the SOFA scene's total mass [kg] (UniformMass)
SOFA_TRUNK_MASS = 0.042
#: the clamped base: nodes inside this box [m] are fixed
TRUNK_BASE_BOX = ((-0.02, -0.02, 0.0), (0.02, 0.02, 0.02))


def trunk_robot(mesh: TetMesh | None = None, *, preset: str = "softrobots", resolution=None, cables=None,
                mass: str = "lumped", total_mass: float | None = None, material: Material | None = None,
                rayleigh_mass: float = 0.1, rayleigh_stiffness: float = 0.1,
                gravity=(0.0, -9.81, 0.0), base_box=TRUNK_BASE_BOX) -> SoftRobot:
    """The cable-driven trunk (see the module docstring).

    Args:
        mesh: the volume mesh [m], axis along +z with the base at z = 0; default the generated
            trunk `warpsoft.mesh.trunk(preset, resolution=resolution)`.
        preset, resolution: of the generated mesh ("softrobots": ~700 nodes, "paper": ~1550);
            ignored when `mesh` is given.
        cables: the routing, an iterable of (name, (k, 3) points [m]) or a mapping name -> points;
            default the SoftRobots layout (`warpsoft.mesh.trunk_cables`) fitted to the mesh's length.
        mass: "lumped" (default), "consistent" or "uniform" (then `total_mass` [kg] is required).
        material: default the scene's silicone (TRUNK_MATERIAL).
        rayleigh_mass, rayleigh_stiffness: Rayleigh damping D = a M + b K (a [1/s], b [s]).
        gravity: [m/s^2].
        base_box: (lo, hi) corners [m] of the box whose nodes are fixed.
    """
    if mesh is None:
        mesh = trunk(preset=preset) if resolution is None else trunk(resolution=resolution)
    if mass == "uniform" and total_mass is None:
        raise ModelError("trunk_robot: mass='uniform' needs total_mass [kg] (the SOFA scene's is 0.042)")
    options = dict(rayleigh_mass=rayleigh_mass, rayleigh_stiffness=rayleigh_stiffness, gravity=gravity, mass=mass)
    if total_mass is not None:
        options["total_mass"] = total_mass
    robot = SoftRobot(mesh, material or Material(**TRUNK_MATERIAL), **options)
    robot.fix_box(lo=base_box[0], hi=base_box[1])
    if cables is None:
        if mesh.metadata.get("kind") == "trunk":
            cables = trunk_cables(mesh)
        else:
            lo, hi = mesh.bounds()
            cables = trunk_cables(length=float(hi[2] - lo[2]), check=False)
    items = cables.items() if hasattr(cables, "items") else cables
    for name, points in items:
        robot.add_cable(np.asarray(points, dtype=np.float64), name=str(name))
    return robot


def read_sofa_cables(path, scale: float = 1e-3) -> dict:
    """The cable routing of a SoftRobots scene's JSON file (`{name: {"all_points": [[x, y, z], ...],
    "indices_used": [...]}}`, in the scene's units) as {name: (k, 3) points [m]} (`scale`: metres
    per unit of the file, 1e-3 for millimetres). "cableN" names become "N"."""
    data = json.loads(Path(path).read_text())
    out = {}
    for name, c in data.items():
        pts = np.asarray(c["all_points"], dtype=np.float64)
        if "indices_used" in c:
            pts = pts[c["indices_used"]]
        out[name.replace("cable", "") if name.startswith("cable") else name] = pts * scale
    return out


def softrobots_trunk(folder, *, mass: str = "uniform", total_mass: float | None = SOFA_TRUNK_MASS,
                     **options) -> SoftRobot:
    """The SOFA SoftRobots Trunk scene from its files in `folder` (`trunk.vtk` and
    `trunk_cables.json`, millimetres), as `trunk_robot` builds it; by default with the scene's
    uniform mass of 0.042 kg. Further `options` go to `trunk_robot`."""
    folder = Path(folder)
    for f in ("trunk.vtk", "trunk_cables.json"):
        if not (folder / f).exists():
            raise ModelError(f"softrobots_trunk: {folder / f} not found; pass the folder holding the SoftRobots "
                             "trunk's trunk.vtk and trunk_cables.json")
    mesh = TetMesh.load(folder / "trunk.vtk", scale=1e-3)
    if mass != "uniform":
        total_mass = None
    return trunk_robot(mesh, cables=read_sofa_cables(folder / "trunk_cables.json"), mass=mass,
                       total_mass=total_mass, **options)
