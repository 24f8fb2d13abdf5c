"""apro3d.app — the APRO3D-Net product: composition, training, evaluation, CLI."""

__version__ = "0.1.0"
