"""deftransfer: deformation transfer for triangle meshes (Sumner & Popovic 2004)."""

__version__ = "0.1.0"
