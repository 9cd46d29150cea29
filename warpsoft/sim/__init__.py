"""The robot and its simulation: material, cables, the `SoftRobot` builder, batches of robots,
the device `Model`/`State`/`Control`, sensors, the `Trajectory` record and the `Simulator` front."""
from warpsoft.sim.batch import BatchLayout, batch
from warpsoft.sim.cable import Cable
from warpsoft.sim.material import Material
from warpsoft.sim.model import Control, Model, State
from warpsoft.sim.robot import SoftRobot
from warpsoft.sim.sensors import CableLength, Marker, Sensor
from warpsoft.sim.simulator import Simulator
from warpsoft.sim.trajectory import Trajectory

__all__ = ["Material", "Cable", "SoftRobot", "batch", "BatchLayout", "Model", "State", "Control", "Trajectory",
           "Simulator", "Sensor", "Marker", "CableLength"]
