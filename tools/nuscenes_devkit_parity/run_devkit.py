import json
import os
import sys
import tempfile

import numpy as np
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import filter_eval_boxes
from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
from nuscenes.eval.detection.config import config_factory
from nuscenes.eval.detection.constants import TP_METRICS
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionMetricDataList, DetectionMetrics

OUT = os.environ.get("PARITY_DIR", os.path.join(tempfile.gettempdir(), "nuscenes_parity"))
seed = sys.argv[1]
cfg = config_factory("detection_cvpr_2019")
gt = EvalBoxes.deserialize(json.load(open(f"{OUT}/gt{seed}.json")), DetectionBox)
pred = EvalBoxes.deserialize(json.load(open(f"{OUT}/pred{seed}.json"))["results"], DetectionBox)


class NoRacks:
    def get(self, table, token):
        return {"anns": []}


gt = filter_eval_boxes(NoRacks(), gt, cfg.class_range)
pred = filter_eval_boxes(NoRacks(), pred, cfg.class_range)
mdl = DetectionMetricDataList()
for c in cfg.class_names:
    for d in cfg.dist_ths:
        mdl.set(c, d, accumulate(gt, pred, c, cfg.dist_fcn_callable, d))
m = DetectionMetrics(cfg)
for c in cfg.class_names:
    for d in cfg.dist_ths:
        m.add_label_ap(c, d, calc_ap(mdl[(c, d)], cfg.min_recall, cfg.min_precision))
    for t in TP_METRICS:
        md = mdl[(c, cfg.dist_th_tp)]
        if c in ["traffic_cone"] and t in ["attr_err", "vel_err", "orient_err"]:
            v = np.nan
        elif c in ["barrier"] and t in ["attr_err", "vel_err"]:
            v = np.nan
        else:
            v = calc_tp(md, cfg.min_recall, t)
        m.add_label_tp(c, t, v)
out = m.serialize()
out.pop("cfg", None)
out.pop("eval_time", None)
json.dump(out, open(f"{OUT}/devkit{seed}.json", "w"))
