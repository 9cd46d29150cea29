"""Tetrahedral meshes: `TetMesh` (validation, loading through meshio), generators (`beam`,
`trunk`, `trunk_cables`) and the tetrahedralisation of surfaces. Lengths in metres."""
from warpsoft.mesh.generators import TRUNK_PRESETS, beam, trunk, trunk_cables
from warpsoft.mesh.tetmesh import TetMesh
from warpsoft.mesh.tetrahedralize import available_methods, tetrahedralize

__all__ = ["TetMesh", "beam", "trunk", "trunk_cables", "TRUNK_PRESETS", "tetrahedralize", "available_methods"]
