"""Importing the readers, the synthetic world and the augmentations compiles nothing."""

from __future__ import annotations

import subprocess
import sys


def test_imports_are_cheap():
    code = (
        "import sys\n"
        "import apro3d.datasets3d.synthetic, apro3d.datasets3d.synthetic.lidar\n"
        "import apro3d.datasets3d.synthetic.dataset, apro3d.datasets3d.kitti.dataset\n"
        "import apro3d.datasets3d.augment, apro3d.datasets3d.augment.transforms\n"
        "heavy = [m for m in ('numba', 'torch', 'spconv', 'numba.cuda') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported at package import time: {out.stdout.strip()}"
