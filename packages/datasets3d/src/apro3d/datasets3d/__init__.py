"""apro3d.datasets3d — see the package README."""

__version__ = "0.1.0"
