"""apro3d.box_ops — see the package README."""

__version__ = "0.1.0"
