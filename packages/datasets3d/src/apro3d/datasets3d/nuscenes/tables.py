"""The nuScenes JSON tables (``<root>/<version>/*.json``), loaded lazily and checked on access.

Every table is a JSON list of records keyed by ``token``. Records are read through typed accessors,
so a malformed table fails with a :class:`TableError` that names the table, the record's token and
the field, instead of a ``KeyError`` deep inside a reader.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["NuScenesTables", "TableError"]

LIDAR_CHANNEL = "LIDAR_TOP"


class TableError(ValueError):
    """A nuScenes table is missing, malformed, or refers to a record that does not exist."""


class NuScenesTables:
    """Lazy access to the tables of one nuScenes version folder.

    root:    the dataset root (holding ``samples/``, ``sweeps/`` and ``<version>/``).
    version: e.g. ``"v1.0-trainval"``, ``"v1.0-mini"``, ``"v1.0-test"``.
    """

    def __init__(self, root: str | Path, version: str) -> None:
        self.root = Path(root)
        self.version = str(version)
        self.table_dir = self.root / self.version
        if not self.table_dir.is_dir():
            raise ValueError(f"root: expected a nuScenes folder containing the table folder {self.version}/, "
                             f"but {self.table_dir} is not a directory")
        self._tables: dict[str, list[dict]] = {}
        self._index: dict[str, dict[str, dict]] = {}
        self._derived: dict[str, Any] = {}

    # ---------------------------------------------------------------- raw tables
    def table(self, name: str) -> list[dict]:
        """All records of table ``name`` (e.g. ``"sample"``), in file order."""
        if name not in self._tables:
            path = self.table_dir / f"{name}.json"
            if not path.is_file():
                raise TableError(f"nuScenes table {name!r}: file {path} not found")
            try:
                with open(path, encoding="utf-8") as f:
                    records = json.load(f)
            except json.JSONDecodeError as e:
                raise TableError(f"nuScenes table {name!r}: {path} is not valid JSON ({e})") from None
            if not isinstance(records, list):
                raise TableError(f"nuScenes table {name!r}: expected a JSON list of records, "
                                 f"got {type(records).__name__}")
            index: dict[str, dict] = {}
            for i, rec in enumerate(records):
                if not isinstance(rec, dict):
                    raise TableError(f"nuScenes table {name!r}: record #{i}: expected an object, "
                                     f"got {type(rec).__name__}")
                token = rec.get("token")
                if not isinstance(token, str) or not token:
                    raise TableError(f"nuScenes table {name!r}: record #{i}: field 'token': expected a "
                                     f"non-empty string, got {token!r}")
                if token in index:
                    raise TableError(f"nuScenes table {name!r}: token {token!r} appears twice")
                index[token] = rec
            self._tables[name] = records
            self._index[name] = index
        return self._tables[name]

    def get(self, name: str, token: str, *, source: tuple[str, str, str] | None = None) -> dict:
        """The record of table ``name`` with ``token``.

        source: ``(table, token, field)`` of the record that refers to it, for the error message.
        """
        self.table(name)
        rec = self._index[name].get(token)
        if rec is None:
            where = (f" (referenced by table {source[0]!r} token {source[1]!r} field {source[2]!r})"
                     if source else "")
            raise TableError(f"nuScenes table {name!r}: no record with token {token!r}{where}")
        return rec

    def follow(self, name: str, rec: dict, field: str, target: str) -> dict:
        """The ``target`` record that ``rec[field]`` (a token) points to."""
        return self.get(target, self.string(name, rec, field), source=(name, rec["token"], field))

    # ---------------------------------------------------------------- typed fields
    @staticmethod
    def _error(name: str, rec: dict, field: str, expected: str, value: Any) -> TableError:
        shown = "missing" if value is _MISSING else repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        return TableError(f"nuScenes table {name!r} token {rec.get('token')!r}: field {field!r}: "
                          f"expected {expected}, got {shown}")

    def string(self, name: str, rec: dict, field: str) -> str:
        value = rec.get(field, _MISSING)
        if not isinstance(value, str):
            raise self._error(name, rec, field, "a string", value)
        return value

    def integer(self, name: str, rec: dict, field: str) -> int:
        value = rec.get(field, _MISSING)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._error(name, rec, field, "an integer", value)
        return value

    def boolean(self, name: str, rec: dict, field: str) -> bool:
        value = rec.get(field, _MISSING)
        if not isinstance(value, bool):
            raise self._error(name, rec, field, "true or false", value)
        return value

    def vector(self, name: str, rec: dict, field: str, n: int) -> np.ndarray:
        value = rec.get(field, _MISSING)
        if (not isinstance(value, list) or len(value) != n
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                           for v in value)):
            raise self._error(name, rec, field, f"a list of {n} finite numbers", value)
        return np.asarray(value, dtype=np.float64)

    def strings(self, name: str, rec: dict, field: str) -> list[str]:
        value = rec.get(field, _MISSING)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self._error(name, rec, field, "a list of strings", value)
        return value

    # ---------------------------------------------------------------- derived look-ups
    def channel(self, sample_data: dict) -> str:
        """The sensor channel (e.g. ``"LIDAR_TOP"``) of a sample_data record."""
        cs = self.follow("sample_data", sample_data, "calibrated_sensor_token", "calibrated_sensor")
        sensor = self.follow("calibrated_sensor", cs, "sensor_token", "sensor")
        return self.string("sensor", sensor, "channel")

    def lidar_keyframe(self, sample_token: str) -> dict:
        """The LIDAR_TOP key-frame sample_data record of a sample."""
        table = self._derived.get("lidar_keyframes")
        if table is None:
            lidar_sensors = {s["token"] for s in self.table("sensor")
                             if self.string("sensor", s, "channel") == LIDAR_CHANNEL}
            lidar_cs = {c["token"] for c in self.table("calibrated_sensor")
                        if self.string("calibrated_sensor", c, "sensor_token") in lidar_sensors}
            table = {}
            for sd in self.table("sample_data"):
                if (self.string("sample_data", sd, "calibrated_sensor_token") in lidar_cs
                        and self.boolean("sample_data", sd, "is_key_frame")):
                    table[self.string("sample_data", sd, "sample_token")] = sd
            self._derived["lidar_keyframes"] = table
        self.get("sample", sample_token)
        sd = table.get(sample_token)
        if sd is None:
            raise TableError(f"nuScenes table 'sample_data': no {LIDAR_CHANNEL} key frame for sample "
                             f"token {sample_token!r}")
        return sd

    def sample_annotations(self, sample_token: str) -> list[dict]:
        """The sample_annotation records of a sample, in table order (the devkit's ``sample['anns']``)."""
        table = self._derived.get("anns")
        if table is None:
            table = {}
            for ann in self.table("sample_annotation"):
                table.setdefault(self.string("sample_annotation", ann, "sample_token"), []).append(ann)
            for token, anns in table.items():
                self.get("sample", token, source=("sample_annotation", anns[0]["token"], "sample_token"))
            self._derived["anns"] = table
        return table.get(sample_token, [])

    def category_name(self, ann: dict) -> str:
        instance = self.follow("sample_annotation", ann, "instance_token", "instance")
        category = self.follow("instance", instance, "category_token", "category")
        return self.string("category", category, "name")

    def attribute_names(self, ann: dict) -> list[str]:
        names = []
        for token in self.strings("sample_annotation", ann, "attribute_tokens"):
            attr = self.get("attribute", token,
                            source=("sample_annotation", ann["token"], "attribute_tokens"))
            names.append(self.string("attribute", attr, "name"))
        return names

    def sample_timestamp(self, sample: dict) -> float:
        """Seconds."""
        return 1e-6 * self.integer("sample", sample, "timestamp")

    def box_velocity(self, ann: dict, max_time_diff: float = 1.5) -> np.ndarray:
        """Global (3,) velocity of an annotation by central difference of its neighbours (the devkit's
        ``NuScenes.box_velocity``): NaN when the instance has one annotation only or the neighbours are
        more than ``max_time_diff`` s apart (twice that for a central difference)."""
        prev_token = self.string("sample_annotation", ann, "prev")
        next_token = self.string("sample_annotation", ann, "next")
        if not prev_token and not next_token:
            return np.full(3, np.nan)
        first = self.follow("sample_annotation", ann, "prev", "sample_annotation") if prev_token else ann
        last = self.follow("sample_annotation", ann, "next", "sample_annotation") if next_token else ann
        pos_diff = (self.vector("sample_annotation", last, "translation", 3)
                    - self.vector("sample_annotation", first, "translation", 3))
        t_last = self.sample_timestamp(self.follow("sample_annotation", last, "sample_token", "sample"))
        t_first = self.sample_timestamp(self.follow("sample_annotation", first, "sample_token", "sample"))
        time_diff = t_last - t_first
        if prev_token and next_token:
            max_time_diff *= 2
        if time_diff > max_time_diff:
            return np.full(3, np.nan)
        if not time_diff > 0:
            raise TableError(f"nuScenes table 'sample_annotation' token {ann['token']!r}: "
                             f"fields 'prev'/'next': "
                             f"neighbouring annotations must have later/earlier sample timestamps, "
                             f"got a time difference of {time_diff} s")
        return pos_diff / time_diff

    def scene_name(self, sample: dict) -> str:
        scene = self.follow("sample", sample, "scene_token", "scene")
        return self.string("scene", scene, "name")

    def samples_in_scenes(self, scene_names: Iterable[str]) -> list[str]:
        """Sample tokens whose scene is in ``scene_names``, in sample-table order (as the devkit)."""
        wanted = set(scene_names)
        return [s["token"] for s in self.table("sample") if self.scene_name(s) in wanted]

    def pose(self, sample_data: dict) -> tuple[np.ndarray, np.ndarray]:
        """(lidar_to_ego, ego_to_global) 4x4 float64 transforms of a sample_data record."""
        from ._geometry import transform_matrix

        cs = self.follow("sample_data", sample_data, "calibrated_sensor_token", "calibrated_sensor")
        ego = self.follow("sample_data", sample_data, "ego_pose_token", "ego_pose")
        sensor_to_ego = transform_matrix(self.vector("calibrated_sensor", cs, "translation", 3),
                                         self.rotation("calibrated_sensor", cs))
        ego_to_global = transform_matrix(self.vector("ego_pose", ego, "translation", 3),
                                         self.rotation("ego_pose", ego))
        return sensor_to_ego, ego_to_global

    def rotation(self, name: str, rec: dict, field: str = "rotation") -> np.ndarray:
        """A (4,) quaternion field [w, x, y, z], checked to be non-zero."""
        q = self.vector(name, rec, field, 4)
        if not np.linalg.norm(q) > 1e-6:
            raise self._error(name, rec, field, "a non-zero quaternion [w, x, y, z]", rec.get(field))
        return q


class _Missing:
    def __repr__(self) -> str:
        return "missing"


_MISSING = _Missing()
