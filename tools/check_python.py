"""Exit 1 with one line naming what is supported unless this interpreter can install apro3d.

Run by the Makefile before anything is installed. Written in syntax that Python 2.7 and 3.x alike
parse, so that an old interpreter gets this line rather than a SyntaxError.
"""

import platform
import sys

SUPPORTED = ((3, 10), (3, 13))  # inclusive; spconv (voxel_backbones) publishes wheels for these only


def main():
    lo, hi = SUPPORTED
    here = "%s %d.%d.%d on %s %s" % (platform.python_implementation(), sys.version_info[0], sys.version_info[1],
                                   sys.version_info[2], platform.system(), platform.machine())
    ok_py = platform.python_implementation() == "CPython" and lo <= tuple(sys.version_info[:2]) <= hi
    ok_os = sys.platform.startswith("linux") and platform.machine() == "x86_64"
    if ok_py and ok_os:
        return 0
    sys.stderr.write(
        "apro3d: unsupported interpreter %s (%s): the whole project needs CPython %d.%d-%d.%d on Linux x86_64, "
        "where spconv has wheels; pick one with `make ... PYTHON=python3.%d` (box_ops, datasets3d and "
        "roi_refiners alone need no spconv and also install on newer Pythons)\n"
        % (here, sys.executable, lo[0], lo[1], hi[0], hi[1], hi[1]))
    return 1


if __name__ == "__main__":
    sys.exit(main())
