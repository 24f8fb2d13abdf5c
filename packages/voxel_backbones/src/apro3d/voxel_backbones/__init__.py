"""apro3d.voxel_backbones — see the package README."""

__version__ = "0.1.0"
