"""Ground-truth sampling: paste objects from the database into a training frame.

Per class, ``sample_counts[class]`` database objects are drawn: with ``limit_whole_scene`` (OpenPCDet's
``kitti_dataset.yaml``: SECOND, Part-A², PointRCNN) the frame is topped up to that many objects of
the class, counting those it already holds; without it (the official APRO3D-Net ``swh_kitti.yaml``)
that many are drawn on top of the scene. The database pool of a class holds the objects with at
least ``min_points`` points and a difficulty not in ``drop_difficulties`` (both official configs drop
-1, KITTI's "no difficulty level"). A drawn object is kept when its box overlaps (BEV IoU > 0)
neither a box already in the frame nor one kept before it, so fewer may be pasted. Scene points
inside a sampled box are removed and replaced by the sampled object's points, so every sampled box
holds exactly its recorded points. Road planes (OpenPCDet's ``USE_ROAD_PLANE``) are not used: the
objects are pasted at their recorded height.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from apro3d.datasets3d.augment.gt_database import GTDatabase
from apro3d.datasets3d.frame import Frame

__all__ = ["GTSampler"]


class GTSampler:
    """database: a :class:`GTDatabase`; classes: the training classes (``annotations["label"]``
    indexes them); sample_counts: class → objects per frame (e.g. Car 15, Pedestrian 10, Cyclist 10);
    min_points: class → minimum points (or one int for all); limit_whole_scene: top the frame up to
    the count (True) or draw the count on top of it (False); drop_difficulties: difficulty levels
    left out of the pools."""

    def __init__(self, database: GTDatabase, classes: Sequence[str], sample_counts: Mapping[str, int],
                 min_points: Mapping[str, int] | int = 5, *, limit_whole_scene: bool = True,
                 drop_difficulties: Sequence[int] = ()) -> None:
        if not isinstance(database, GTDatabase):
            raise ValueError(f"database: expected a GTDatabase, got {type(database).__name__}")
        self.database = database
        self.classes = tuple(classes)
        for name, count in sample_counts.items():
            if name not in self.classes:
                raise ValueError(f"sample_counts: class {name!r} is not one of classes {self.classes}")
            if not isinstance(count, (int, np.integer)) or count < 0:
                raise ValueError(f"sample_counts[{name!r}]: expected an integer >= 0, got {count!r}")
        self.sample_counts = dict(sample_counts)
        if isinstance(min_points, Mapping):
            unknown = set(min_points) - set(self.sample_counts)
            if unknown:
                raise ValueError(f"min_points: classes {sorted(unknown)} are not in sample_counts")
            self.min_points = {c: int(min_points.get(c, 0)) for c in self.sample_counts}
        else:
            self.min_points = {c: int(min_points) for c in self.sample_counts}
        if not isinstance(limit_whole_scene, (bool, np.bool_)):
            raise ValueError(f"limit_whole_scene: expected a bool, got {limit_whole_scene!r}")
        self.limit_whole_scene = bool(limit_whole_scene)
        try:
            self.drop_difficulties = tuple(int(d) for d in drop_difficulties)
        except (TypeError, ValueError):
            raise ValueError(f"drop_difficulties: expected a sequence of ints, got {drop_difficulties!r}") from None
        n = database.num_points
        kept = ~np.isin(database.difficulty, self.drop_difficulties)
        self.pools = {c: np.nonzero((database.names == c) & (n >= self.min_points[c]) & kept)[0]
                      for c in self.sample_counts}

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        from apro3d.box_ops import iou_bev, points_in_boxes

        if "label" not in frame.annotations:
            raise ValueError(f"frame {frame.frame_id}: expected annotations['label'] (a frame from "
                             f"dataset[i]); GT sampling labels the pasted objects likewise")
        if frame.points.shape[1] != self.database.points.shape[1] or \
                frame.boxes.shape[1] != self.database.boxes.shape[1]:
            raise ValueError(f"frame {frame.frame_id}: {frame.points.shape[1]} point features and "
                             f"{frame.boxes.shape[1]} box columns, the database has "
                             f"{self.database.points.shape[1]} and {self.database.boxes.shape[1]}")
        current = frame.boxes.astype(np.float32)
        chosen: list[int] = []
        for name, wanted in self.sample_counts.items():
            need = wanted - int(np.sum(frame.names == name)) if self.limit_whole_scene else wanted
            pool = self.pools[name]
            if need <= 0 or pool.size == 0:
                continue
            cand = rng.choice(pool, size=min(need, pool.size), replace=False)
            cand_boxes = self.database.boxes[cand]
            against = np.asarray(iou_bev(cand_boxes, current)) if len(current) else np.zeros((len(cand), 0))
            among = np.asarray(iou_bev(cand_boxes, cand_boxes))
            accepted: list[int] = []
            for i in range(len(cand)):
                if np.any(against[i] > 0) or any(among[i, j] > 0 for j in accepted):
                    continue
                accepted.append(i)
            if accepted:
                chosen.extend(int(cand[i]) for i in accepted)
                current = np.concatenate([current, cand_boxes[accepted]])
        if not chosen:
            return frame
        db = self.database
        sampled_boxes = db.boxes[chosen]
        inside = np.asarray(points_in_boxes(frame.points, sampled_boxes)) >= 0
        points = np.concatenate([frame.points[~inside]] + [db.object_points(k) for k in chosen])
        names = np.concatenate([frame.names.astype(str), db.names[chosen]])
        labels = np.concatenate([frame.annotations["label"],
                                 [self.classes.index(str(n)) for n in db.names[chosen]]]).astype(np.int64)
        sampled = np.concatenate([frame.annotations.get("gt_sampled", np.zeros(frame.num_boxes, bool)),
                                  np.ones(len(chosen), bool)])
        difficulty = None if frame.difficulty is None else \
            np.concatenate([frame.difficulty, db.difficulty[chosen]]).astype(frame.difficulty.dtype)
        meta = {k: v for k, v in frame.meta.items() if k != "dontcare_bbox"}
        meta["augmentations"] = (*frame.meta.get("augmentations", ()), "gt_sampling")
        # per-object fields the database does not record cannot be filled in: only these remain
        return Frame(frame.frame_id, np.ascontiguousarray(points, dtype=np.float32),
                     np.ascontiguousarray(np.concatenate([frame.boxes, sampled_boxes]), dtype=np.float32),
                     names, difficulty, frame.calib, frame.image_shape,
                     {"label": labels, "gt_sampled": sampled}, meta)
