"""hypothesis strategies for LiDAR boxes, pairs of overlapping boxes, point clouds and scenes.

Every strategy draws in float64 and rounds once to ``dtype`` at the end, so the cases built exactly
(touching, nested, points on faces) are exact in float64 and within one rounding in float32.
References must be evaluated on the *returned* values, never on the pre-rounding ones.

The ``degenerate=`` knob mixes in the cases that break rotated-box kernels (True: all of them; or
an iterable of names from :data:`DEGENERATE_CASES`). Each box after the first is, with about even
odds, built from an earlier box of the same array:

- ``"tiny"``: every size at the lower end of ``size`` (0 when the range starts at 0);
- ``"touching"``: same heading and size class, placed so that a face (or, along z, the top on the
  bottom) touches the earlier box;
- ``"nested"``: inside the earlier box, same heading, half of the time pushed into a corner so that
  two faces are shared;
- ``"identical"``: a copy, or a copy turned by exactly π (the same footprint);
- ``"near_parallel"``: turned by 1e-9 .. 1e-4 rad and slightly shifted: nearly parallel edges;
- ``"wrap_heading"``: the earlier box's heading ± π or ± 2π, or a multiple of π/2, as far as the
  heading range allows;
- ``"axis_aligned"``: heading 0, centre and sizes on a 1/64 m grid — faces and touching are exact;
- ``"outlier"``: a box 1e3 .. 1e5 m away from the rest;

and the whole array is, with ``"huge_offset"``, one time in four shifted by 1e3 .. 1e5 m, which keeps every
relation between the boxes but makes the absolute coordinates large.

Guarantees: sizes lie in ``size`` (after the rounding to ``dtype``), headings in ``heading``, the
count in ``count``; centres lie in ``centre`` / ``z`` except for ``"outlier"`` and
``"huge_offset"``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np

try:
    from hypothesis import strategies as st
except ImportError as exc:  # pragma: no cover - exercised in a subprocess test
    raise ImportError(
        "apro3d.box_ops.testing's strategies need hypothesis: pip install 'apro3d-box-ops[testing]'"
    ) from exc

from .references import reference_iou_3d, reference_iou_bev

__all__ = ["DEGENERATE_CASES", "boxes", "box_pairs", "point_clouds", "scenes", "Scene"]

DEGENERATE_CASES = (
    "tiny", "touching", "nested", "identical", "near_parallel", "wrap_heading", "axis_aligned", "outlier",
    "huge_offset",
)
_PER_BOX = DEGENERATE_CASES[:-1]
_GRID = 1.0 / 64.0


def _range(value: Any, name: str, *, low: float | None = None, integer: bool = False) -> tuple[Any, Any]:
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        lo = hi = value
    else:
        try:
            lo, hi = value
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected a number or a (low, high) pair, got {value!r}") from None
    kind = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    if any(isinstance(v, bool) or not isinstance(v, kind) or not math.isfinite(v) for v in (lo, hi)) or lo > hi:
        what = "ints" if integer else "finite numbers"
        raise ValueError(f"{name}: expected low <= high, both {what}, got {value!r}")
    if low is not None and lo < low:
        raise ValueError(f"{name}: expected low >= {low}, got {value!r}")
    return (int(lo), int(hi)) if integer else (float(lo), float(hi))


def _cases(degenerate: bool | Iterable[str]) -> tuple[str, ...]:
    if degenerate is True:
        return DEGENERATE_CASES
    if degenerate is False or degenerate is None:
        return ()
    if isinstance(degenerate, str):
        degenerate = (degenerate,)
    cases = tuple(degenerate)
    unknown = sorted(set(cases) - set(DEGENERATE_CASES))
    if unknown:
        raise ValueError(f"degenerate: expected True, False or names from {DEGENERATE_CASES}, got {unknown}")
    return cases


def _dtype(dtype: Any) -> np.dtype:
    d = np.dtype(dtype)
    if d not in (np.float32, np.float64):
        raise ValueError(f"dtype: expected float32 or float64, got {d}")
    return d


class _Spec(NamedTuple):
    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]
    size: tuple[float, float]
    heading: tuple[float, float]


def _spec(centre, z, size, heading) -> _Spec:
    c = _range(centre, "centre")
    spec = _Spec(c, c, _range(z, "z"), _range(size, "size", low=0.0), _range(heading, "heading"))
    if spec.size[1] <= 0:
        raise ValueError(f"size: expected a range that holds positive sizes, got {size!r}")
    return spec


def _sizes(draw, spec: _Spec, n: int = 3) -> list[float]:
    lo, hi = spec.size
    if lo > 0:  # log-uniform: 1 cm and 50 m boxes are both common
        return [10.0 ** draw(st.floats(math.log10(lo), math.log10(hi))) for _ in range(n)]
    return [draw(st.floats(lo, hi)) for _ in range(n)]


def _clip_size(v: float, spec: _Spec) -> float:
    return min(max(v, spec.size[0]), spec.size[1])


def _in_heading(h: float, spec: _Spec) -> bool:
    return spec.heading[0] <= h <= spec.heading[1]


def _fresh(draw, spec: _Spec) -> np.ndarray:
    x, y, z = draw(st.floats(*spec.x)), draw(st.floats(*spec.y)), draw(st.floats(*spec.z))
    return np.array([x, y, z, *_sizes(draw, spec), draw(st.floats(*spec.heading))])


def _along(box: np.ndarray, lx: float, ly: float) -> tuple[float, float]:
    """World xy of the point ``(lx, ly)`` of box's frame."""
    c, s = math.cos(box[6]), math.sin(box[6])
    return box[0] + c * lx - s * ly, box[1] + s * lx + c * ly


def _derive(draw, base: np.ndarray, case: str, spec: _Spec) -> np.ndarray:
    """A box related to ``base`` by ``case`` (one of the per-box degenerate cases)."""
    b = base.copy()
    if case == "tiny":
        b[3:6] = spec.size[0]
        b[0], b[1] = _along(base, *(draw(st.floats(-0.5, 0.5)) * base[3:5]))
    elif case == "touching":
        b[3:6] = [_clip_size(v * draw(st.floats(0.5, 2.0)), spec) for v in base[3:6]]
        axis = draw(st.sampled_from([0, 1, 2]))
        sign = draw(st.sampled_from([-1.0, 1.0]))
        gap = sign * (base[3 + axis] + b[3 + axis]) / 2
        if axis == 2:
            b[2] = base[2] + gap
        else:
            lx, ly = (gap, 0.0) if axis == 0 else (0.0, gap)
            b[0], b[1] = _along(base, lx, ly)
    elif case == "nested":
        b[3:6] = [_clip_size(v * draw(st.floats(0.1, 1.0)), spec) for v in base[3:6]]
        slack = np.maximum(base[3:6] - b[3:6], 0.0) / 2
        if draw(st.booleans()):  # into a corner: two or three faces shared
            off = slack * np.array([draw(st.sampled_from([-1.0, 1.0])) for _ in range(3)])
        else:
            off = slack * np.array([draw(st.floats(-1.0, 1.0)) for _ in range(3)])
        b[0], b[1] = _along(base, off[0], off[1])
        b[2] = base[2] + off[2]
    elif case == "identical":
        if draw(st.booleans()) and _in_heading(base[6] + math.pi, spec):
            b[6] = base[6] + math.pi
        elif _in_heading(base[6] - math.pi, spec) and draw(st.booleans()):
            b[6] = base[6] - math.pi
    elif case == "near_parallel":
        turn = draw(st.sampled_from([-1.0, 1.0])) * 10.0 ** draw(st.floats(-9, -4))
        if _in_heading(base[6] + turn, spec):
            b[6] = base[6] + turn
        b[0], b[1] = _along(base, *(draw(st.floats(-0.5, 0.5)) * base[3:5]))
    elif case == "wrap_heading":
        options = [base[6] + k * math.pi for k in (-2, -1, 1, 2)]
        options += [k * math.pi / 2 for k in range(-8, 9)] + [-0.0]
        options = [h for h in options if _in_heading(h, spec)] or [base[6]]
        b[6] = draw(st.sampled_from(options))
        b[0], b[1] = _along(base, *(draw(st.floats(-0.5, 0.5)) * base[3:5]))
    elif case == "axis_aligned":
        if _in_heading(0.0, spec):
            b[6] = 0.0
        for k in range(3):
            lo = math.ceil(spec.size[0] / _GRID) * _GRID
            hi = math.floor(spec.size[1] / _GRID) * _GRID
            if lo <= hi:
                b[3 + k] = min(max(round(b[3 + k] / _GRID) * _GRID, lo), hi)
        b[0:3] = np.round(b[0:3] / _GRID) * _GRID
    elif case == "outlier":
        far = 10.0 ** draw(st.floats(3, 5))
        angle = draw(st.floats(-math.pi, math.pi))
        b[0], b[1] = base[0] + far * math.cos(angle), base[1] + far * math.sin(angle)
    return b


@st.composite
def _boxes(draw, n_range, spec: _Spec, cases: tuple[str, ...], columns: int, dtype: np.dtype) -> np.ndarray:
    n = draw(st.integers(*n_range))
    per_box = [c for c in cases if c in _PER_BOX]
    rows: list[np.ndarray] = []
    for i in range(n):
        case = draw(st.none() | st.sampled_from(per_box)) if per_box and i > 0 else None
        if case is None:
            rows.append(_fresh(draw, spec))
        else:
            rows.append(_derive(draw, rows[draw(st.integers(0, i - 1))], case, spec))
    out = np.array(rows, dtype=np.float64).reshape(n, 7)
    if "huge_offset" in cases and n and draw(st.integers(0, 3)) == 0:
        far = 10.0 ** draw(st.floats(3, 5))
        angle = draw(st.floats(-math.pi, math.pi))
        out[:, 0] += far * math.cos(angle)
        out[:, 1] += far * math.sin(angle)
    if columns > 7:
        extra = [[draw(st.floats(-5, 5)) for _ in range(columns - 7)] for _ in range(n)]
        out = np.concatenate([out, np.array(extra, dtype=np.float64).reshape(n, columns - 7)], axis=1)
    out = out.astype(dtype)
    # float32 rounding must not push a size out of the promised range
    lo, hi = np.array(spec.size, dtype=dtype)
    out[:, 3:6] = np.clip(out[:, 3:6], lo, hi)
    return out


def boxes(
    *,
    count: int | tuple[int, int] = (0, 8),
    dtype: Any = np.float64,
    size: float | tuple[float, float] = (0.01, 50.0),
    heading: float | tuple[float, float] = (-2 * math.pi, 2 * math.pi),
    centre: float | tuple[float, float] = (-80.0, 80.0),
    z: float | tuple[float, float] = (-3.0, 3.0),
    layout: str = "scattered",
    columns: int = 7,
    degenerate: bool | Iterable[str] = False,
):
    """Strategy for ``(N, columns)`` arrays of boxes ``[x, y, z, dx, dy, dz, heading, ...]``.

    count: N, or an inclusive (low, high) range; dtype: float32 or float64; size: metres, for each
    of dx, dy, dz (log-uniform when the range starts above 0; a range starting at 0 allows flat
    boxes, which ``box_ops`` rejects as input); heading: radians; centre: x and y; z: the centre's
    height; layout: ``"scattered"`` (centres uniform in ``centre``) or ``"clustered"`` (centres
    within a few box sizes of one another, so that most pairs overlap); columns: 7, or more for
    trailing columns such as nuScenes velocities (uniform in [-5, 5]); degenerate: see the module
    docstring.
    """
    n_range = _range(count, "count", low=0, integer=True)
    spec = _spec(centre, z, size, heading)
    if layout not in ("scattered", "clustered"):
        raise ValueError(f"layout: expected 'scattered' or 'clustered', got {layout!r}")
    if isinstance(columns, bool) or not isinstance(columns, int) or columns < 7:
        raise ValueError(f"columns: expected an int >= 7, got {columns!r}")
    cases, d = _cases(degenerate), _dtype(dtype)
    if layout == "clustered":
        return _clustered(n_range, spec, cases, columns, d)
    return _boxes(n_range, spec, cases, columns, d)


@st.composite
def _clustered(draw, n_range, spec: _Spec, cases, columns, dtype):
    # A centre region a few typical box sizes wide, around a point of the requested region.
    typical = math.sqrt(max(spec.size[0], 1e-3) * spec.size[1]) if spec.size[0] > 0 else spec.size[1] / 2
    cx, cy = draw(st.floats(*spec.x)), draw(st.floats(*spec.y))
    half = draw(st.floats(0.25, 2.0)) * typical
    inner = spec._replace(x=(max(spec.x[0], cx - half), min(spec.x[1], cx + half)),
                          y=(max(spec.y[0], cy - half), min(spec.y[1], cy + half)))
    return draw(_boxes(n_range, inner, cases, columns, dtype))


def _scene_boxes(degenerate: bool):
    return boxes(count=(0, 12), size=(0.01, 20.0), centre=(-40.0, 40.0), layout="clustered",
                 degenerate=degenerate)


def box_pairs(
    *,
    iou: tuple[float, float] | None = None,
    mode: str = "bev",
    dtype: Any = np.float64,
    size: float | tuple[float, float] = (0.01, 50.0),
    heading: float | tuple[float, float] = (-2 * math.pi, 2 * math.pi),
    centre: float | tuple[float, float] = (-80.0, 80.0),
    z: float | tuple[float, float] = (-3.0, 3.0),
    degenerate: bool | Iterable[str] = False,
):
    """Strategy for two boxes ``(a, b)``, each ``(7,)``, with ``b`` built near ``a``.

    iou: None — ``b``'s centre within reach of ``a`` (most pairs overlap, some only touch or miss);
    or ``(low, high)`` — the pair's reference IoU (``mode`` ``"bev"`` or ``"3d"``) lies in
    ``[low, high]`` by construction: ``b`` is moved along the path from ``a`` (IoU 1) to the drawn
    box, or from the drawn box to one far away (IoU 0), and the path is bisected until the IoU
    falls in the band (IoU is continuous along it). ``b``'s sizes along the path are interpolated
    geometrically, so they stay in ``size``. Other arguments as :func:`boxes`; with
    ``degenerate``, ``b`` may be touching, nested, identical, nearly parallel, ... to ``a``.
    """
    spec = _spec(centre, z, size, heading)
    if mode not in ("bev", "3d"):
        raise ValueError(f"mode: expected 'bev' or '3d', got {mode!r}")
    band = None if iou is None else _range(iou, "iou", low=0.0)
    if band is not None and (band[1] > 1.0 or band[1] - band[0] < 1e-6):
        raise ValueError(f"iou: expected 0 <= low, low + 1e-6 <= high <= 1, got {iou!r}")
    cases = tuple(c for c in _cases(degenerate) if c in _PER_BOX and c != "outlier")
    return _box_pairs(spec, band, mode, _dtype(dtype), cases)


@st.composite
def _box_pairs(draw, spec: _Spec, band, mode: str, d: np.dtype, cases: tuple[str, ...]):
    a = _fresh(draw, spec)
    case = draw(st.none() | st.sampled_from(cases)) if cases else None
    if case is None:
        b = _fresh(draw, spec)
        reach = 0.5 * (max(a[3], a[4]) + max(b[3], b[4]))  # centre within reach: most pairs overlap
        b[0] = a[0] + draw(st.floats(-1, 1)) * reach
        b[1] = a[1] + draw(st.floats(-1, 1)) * reach
        b[2] = a[2] + draw(st.floats(-1, 1)) * 0.5 * (a[5] + b[5])
    else:
        b = _derive(draw, a, case, spec)
    if band is not None:
        b = _into_band(a, b, band, mode, d)
    return a.astype(d), b.astype(d)


def _pair_iou(a: np.ndarray, b: np.ndarray, mode: str, dtype: np.dtype) -> float:
    fn = reference_iou_bev if mode == "bev" else reference_iou_3d
    return float(fn(a.astype(dtype)[None], b.astype(dtype)[None])[0, 0])


def _lerp(p: np.ndarray, q: np.ndarray, t: float) -> np.ndarray:
    out = p + t * (q - p)
    if (p[3:6] > 0).all() and (q[3:6] > 0).all():
        out[3:6] = p[3:6] * (q[3:6] / p[3:6]) ** t
    out[3:6] = np.clip(out[3:6], np.minimum(p[3:6], q[3:6]), np.maximum(p[3:6], q[3:6]))
    return out


def _into_band(a: np.ndarray, b: np.ndarray, band: tuple[float, float], mode: str, dtype: np.dtype) -> np.ndarray:
    lo, hi = band
    if hi > 1.0 or hi - lo < 1e-6:
        raise ValueError(f"iou: expected 0 <= low, low + 1e-6 <= high <= 1, got {band!r}")
    v = _pair_iou(a, b, mode, dtype)
    if lo <= v <= hi:
        return b
    if v < lo:  # from a copy of a (IoU 1) to b
        start, end = a.copy(), b
    else:  # from b to a copy of b moved clear of a (IoU 0)
        start, end = b, b.copy()
        end[0] += np.hypot(a[3], a[4]) + np.hypot(b[3], b[4]) + abs(a[0] - b[0]) + 1.0
    for candidate in (start, end):
        if lo <= _pair_iou(a, candidate, mode, dtype) <= hi:
            return candidate
    p, q = 0.0, 1.0  # IoU above the band at p, below it at q
    for _ in range(200):
        m = 0.5 * (p + q)
        candidate = _lerp(start, end, m)
        v = _pair_iou(a, candidate, mode, dtype)
        if lo <= v <= hi:
            return candidate
        p, q = (m, q) if v > hi else (p, m)
    raise AssertionError(f"no box with IoU in {band} on the path from {start} to {end}")  # pragma: no cover


# ------------------------------------------------------------------------------------------------
# points
# ------------------------------------------------------------------------------------------------
_POINT_KINDS = ("background", "inside", "face", "edge", "corner", "outside_face")


def _surface_point(rng: np.random.Generator, box: np.ndarray, kind: str) -> np.ndarray:
    half = box[3:6] / 2
    n_fixed = {"inside": 0, "face": 1, "outside_face": 1, "edge": 2, "corner": 3}[kind]
    axes = rng.permutation(3)[:n_fixed]
    local = rng.uniform(-1.0, 1.0, 3)
    if kind == "inside":
        local *= 0.999
    for ax in axes:
        local[ax] = rng.choice([-1.0, 1.0])
    local = local * half
    if kind == "outside_face":  # just beyond the face: 2**-30 m out, exact on the 1/64 grid
        ax = axes[0]
        local[ax] += math.copysign(max(2.0**-30, abs(local[ax]) * 2.0**-40), local[ax])
    if box[6] == 0.0:  # exact: no rotation
        return box[:3] + local
    x, y = _along(box, local[0], local[1])
    return np.array([x, y, box[2] + local[2]])


def point_clouds(
    boxes: Any = None,
    *,
    count: int | tuple[int, int] = (0, 200),
    batch: int | None = None,
    dtype: Any = np.float64,
    extent: float | tuple[float, float] = (-50.0, 50.0),
    features: int = 0,
    degenerate: bool = True,
) -> np.ndarray:
    """Strategy for point clouds.

    With ``boxes`` (a concrete ``(M, >=7)`` array, e.g. drawn by :func:`boxes`): ``(P, 3 + features)``
    points, each drawn as background (uniform in ``extent`` and around the boxes), inside a box,
    or — with ``degenerate`` — exactly on a face, an edge or a corner of a box, or a hair
    (2**-30 m) outside a face. "Exactly" holds in float64 for boxes with heading 0 (the
    ``"axis_aligned"`` case of :func:`boxes`); for rotated boxes the point is on the face up to one
    rounding of the rotation, which tests that the op and the reference round alike.

    Without ``boxes``: ``(P, 3)`` or, with ``batch``, ``(batch, P, 3)`` clouds for the point ops;
    with ``degenerate`` a cloud may be a lattice (many equal distances), hold duplicated points,
    lie on a line or a plane, or be two far-apart clusters.
    ``features`` extra columns (uniform [0, 1], e.g. intensity) follow xyz.
    """
    n_range = _range(count, "count", low=0, integer=True)
    lo, hi = _range(extent, "extent")
    d = _dtype(dtype)
    if isinstance(features, bool) or not isinstance(features, int) or features < 0:
        raise ValueError(f"features: expected an int >= 0, got {features!r}")
    b = None
    if boxes is not None:
        b = np.asarray(boxes, dtype=np.float64)
        if b.ndim != 2 or b.shape[1] < 7:
            raise ValueError(f"boxes: expected shape (M, >=7), got {b.shape}")
    frames = 1 if batch is None else batch
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"batch: expected None or an int >= 1, got {batch!r}")
    return _point_clouds(b, n_range, batch, d, lo, hi, features, bool(degenerate))


@st.composite
def _point_clouds(draw, b, n_range, batch, d, lo, hi, features, degenerate):
    if b is not None:
        kinds = _POINT_KINDS if degenerate else _POINT_KINDS[:2]
        n = draw(st.integers(*n_range))
        # hundreds of points: their coordinates come from numpy, seeded by one draw, so that
        # generation stays fast (hypothesis shrinks the count and the seed)
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        box_lo = np.minimum(lo, b[:, :3].min(axis=0) - 1) if len(b) else np.full(3, lo)
        box_hi = np.maximum(hi, b[:, :3].max(axis=0) + 1) if len(b) else np.full(3, hi)
        rows = []
        for _ in range(n):
            kind = kinds[rng.integers(len(kinds))] if len(b) else "background"
            if kind == "background":
                rows.append(rng.uniform(box_lo, box_hi))
            else:
                rows.append(_surface_point(rng, b[rng.integers(len(b))], kind))
        xyz = np.array(rows, dtype=np.float64).reshape(n, 3)
        return _with_features(rng, xyz, features, d)
    frames = 1 if batch is None else batch
    n = draw(st.integers(*n_range))
    clouds = np.stack([_free_cloud(draw, n, lo, hi, degenerate) for _ in range(frames)])
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    clouds = np.stack([_with_features(rng, c, features, d) for c in clouds])
    return clouds[0] if batch is None else clouds


def _free_cloud(draw, n: int, lo: float, hi: float, degenerate: bool) -> np.ndarray:
    layout = draw(st.sampled_from(["uniform", "lattice", "duplicates", "line", "plane", "clusters"])) \
        if degenerate else "uniform"
    seed = draw(st.integers(0, 2**32 - 1))  # bulk coordinates from numpy: hundreds of points stay cheap
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(lo, hi, (n, 3))
    if layout == "lattice":  # integer steps: many exactly equal squared distances
        step = max(1.0, (hi - lo) / 8)
        xyz = lo + step * rng.integers(0, 8, (n, 3)).astype(np.float64)
    elif layout == "duplicates" and n > 1:
        xyz[n // 2:] = xyz[rng.integers(0, max(n // 2, 1), n - n // 2)]
    elif layout == "line" and n:
        xyz[:, 1:] = xyz[:1, 1:]
    elif layout == "plane" and n:
        xyz[:, 2] = xyz[0, 2]
    elif layout == "clusters" and n:
        centres = np.array([[lo, lo, lo], [hi, hi, hi]]) * 0.9
        xyz = centres[rng.integers(0, 2, n)] + rng.normal(scale=0.01 * (hi - lo), size=(n, 3))
    return xyz


def _with_features(rng: np.random.Generator, xyz: np.ndarray, features: int, dtype: np.dtype) -> np.ndarray:
    if features:
        xyz = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), features))], axis=1)
    return xyz.astype(dtype)


class Scene(NamedTuple):
    """``points (P, 3 + features)`` and ``boxes (M, 7)``, both of the scene's dtype."""

    points: np.ndarray
    boxes: np.ndarray


@st.composite
def scenes(
    draw,
    *,
    boxes: Any = None,
    points: int | tuple[int, int] = (0, 200),
    features: int = 1,
    dtype: Any = np.float64,
    degenerate: bool = True,
) -> Scene:
    """Strategy for a :class:`Scene`: boxes (default: ``boxes(count=(0, 12), size=(0.01, 20),
    layout="clustered", degenerate=degenerate)``, or any boxes strategy passed in) and points drawn
    around them by :func:`point_clouds` — on faces, edges and corners included when
    ``degenerate``. Points and boxes share ``dtype`` (the boxes strategy's dtype is overridden)."""
    d = _dtype(dtype)
    strategy = boxes if boxes is not None else _scene_boxes(degenerate)
    b = np.asarray(draw(strategy)).astype(d)
    pts = draw(point_clouds(b.astype(np.float64), count=points, features=features, dtype=d,
                            extent=(-45.0, 45.0), degenerate=degenerate))
    return Scene(pts, b)
