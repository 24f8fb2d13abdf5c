"""The official nuScenes scene splits (devkit ``nuscenes/utils/splits.py``) as data.

Scene names are ``scene-NNNN``; the lists below are written as inclusive number ranges (the devkit
spells out every name). ``train`` has 700 scenes, ``val`` 150 (both in v1.0-trainval), ``test`` 150
(v1.0-test), ``mini_train`` 8 and ``mini_val`` 2 (v1.0-mini). The tests check the counts, that the
splits are disjoint and that the mini scenes come from trainval.
"""

from __future__ import annotations

__all__ = ["SPLIT_VERSIONS", "split_scenes"]

_RANGES: dict[str, str] = {
    "train": (
        "1-2 4-11 19-34 41-76 120-135 138-139 149-152 154-155 157-168 170-185 187-188 190-196 199-200 "
        "202-204 206-214 218-220 222 224-264 283-306 315-318 321 323-324 328 347-386 388-403 405-408 "
        "410-459 461-465 467-469 471-472 474-480 499-502 504-515 517-518 525-539 541-546 566 568 "
        "570-578 580 582-600 639-679 681 683-689 695-698 700-701 703-719 726-728 730-731 733-741 744 "
        "746-747 749-752 757-765 767-769 786-787 789-792 803-806 808-813 815-817 819-822 847-856 858 "
        "860-866 868-873 875-878 880 882-903 945 947 949 952-953 955-961 975-984 988-992 994-1025 "
        "1044-1058 1074-1102 1104-1110"
    ),
    "val": (
        "3 12-18 35-36 38-39 92-110 221 268-278 329-332 344-346 519-524 552-565 625-627 629-630 "
        "632-638 770-771 775 777-778 780-784 794-800 802 904-917 919-931 962-963 966-969 971-972 "
        "1059-1073"
    ),
    "test": (
        "77-91 111-119 140 142-148 265-266 279-282 307-314 333-343 481-498 547-551 601-604 606-624 "
        "827-831 833-842 844-846 932-933 935-943 1026-1043"
    ),
    "mini_train": "61 553 655 757 796 1077 1094 1100",
    "mini_val": "103 916",
}

#: Which dataset version each split belongs to (the devkit refuses other combinations).
SPLIT_VERSIONS: dict[str, str] = {
    "train": "v1.0-trainval",
    "val": "v1.0-trainval",
    "test": "v1.0-test",
    "mini_train": "v1.0-mini",
    "mini_val": "v1.0-mini",
}


def _expand(spec: str) -> tuple[str, ...]:
    names = []
    for part in spec.split():
        lo, _, hi = part.partition("-")
        for number in range(int(lo), int(hi or lo) + 1):
            names.append(f"scene-{number:04d}")
    return tuple(names)


_SCENES = {split: _expand(spec) for split, spec in _RANGES.items()}


def split_scenes(split: str) -> tuple[str, ...]:
    """Scene names of an official split: 'train', 'val', 'test', 'mini_train' or 'mini_val'."""
    if split not in _SCENES:
        raise ValueError(f"split: expected one of {sorted(_SCENES)}, got {split!r}")
    return _SCENES[split]
