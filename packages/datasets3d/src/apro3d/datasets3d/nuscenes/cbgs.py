"""Class-balanced grouping and sampling (CBGS, Zhu et al. 2019) for nuScenes training sets."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

__all__ = ["class_balanced_indices"]


def class_balanced_indices(frame_classes: Sequence[Iterable[str]], class_names: Sequence[str],
                           rng: np.random.Generator) -> np.ndarray:
    """Frame indices resampled so that every class appears in about the same number of frames.

    frame_classes: per frame, the class names of its boxes (duplicates are fine).
    class_names:   the K classes to balance; other names are ignored.
    rng:           source of the sampling (with replacement).

    Each frame is listed once per class it contains; class c with n_c listings out of N in total is
    then sampled ``int(n_c * (1/K) / (n_c/N))`` = ``int(N/K)`` times, K being the number of classes
    that occur (the reference implementations use all K classes and fail with a division by zero when
    one is absent; with every class present both agree). Each occurring class so gets the same share.
    Returns int64 indices, grouped by class in ``class_names`` order.
    """
    names = list(class_names)
    if not names:
        raise ValueError("class_names: expected at least one class, got none")
    lists: dict[str, list[int]] = {name: [] for name in names}
    for i, classes in enumerate(frame_classes):
        for name in set(classes):
            if name in lists:
                lists[name].append(i)
    total = sum(len(v) for v in lists.values())
    if total == 0:
        raise ValueError(f"frame_classes: no frame contains any of the classes {names}; nothing to balance")
    present = sum(1 for v in lists.values() if v)
    chosen = []
    for name in names:
        frames = lists[name]
        if not frames:
            continue
        ratio = (1.0 / present) / (len(frames) / total)
        count = int(len(frames) * ratio)
        chosen.append(rng.choice(np.asarray(frames, dtype=np.int64), size=count, replace=True))
    return np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)
