import json
import math
import os
import sys
import tempfile

OUT = os.environ.get("PARITY_DIR", os.path.join(tempfile.gettempdir(), "nuscenes_parity"))
seed = sys.argv[1]
a = json.load(open(f"{OUT}/devkit{seed}.json"))
b = json.load(open(f"{OUT}/ours{seed}.json"))
worst = [0.0, None]
n = 0


def walk(x, y, path):
    global n
    if isinstance(x, dict):
        for k in x:
            if k not in y:
                print("missing in ours:", path + "/" + k)
                continue
            walk(x[k], y[k], path + "/" + k)
    elif isinstance(x, (int, float)) or x is None:
        n += 1
        xf = float("nan") if x is None else float(x)
        yf = float("nan") if y is None else float(y)
        if math.isnan(xf) and math.isnan(yf):
            return
        d = abs(xf - yf) if not (math.isnan(xf) or math.isnan(yf)) else float("inf")
        if d > worst[0]:
            worst[:] = [d, path]


walk(a, b, "")
print(
    f"seed {seed}: {n} numbers compared, max |devkit - ours| = {worst[0]:.3g} at {worst[1]}; "
    f"mAP {a['mean_ap']:.6f} vs {b['mean_ap']:.6f}, NDS {a['nd_score']:.6f} vs {b['nd_score']:.6f}"
)
