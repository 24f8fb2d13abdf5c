import json
import os
import sys
import tempfile

from apro3d.datasets3d.nuscenes.metric import evaluate, load_json_boxes

OUT = os.environ.get("PARITY_DIR", os.path.join(tempfile.gettempdir(), "nuscenes_parity"))
seed = sys.argv[1]
r = evaluate(load_json_boxes(f"{OUT}/gt{seed}.json"), load_json_boxes(f"{OUT}/pred{seed}.json"))
json.dump(r, open(f"{OUT}/ours{seed}.json", "w"))
