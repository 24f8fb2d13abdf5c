"""``assert_matches``: compare an op with its reference and say readably where they first differ."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["assert_matches"]

_FULL_ROWS = 12  # inputs up to this many rows are printed whole (hypothesis shrinks them small)


def _numpy(x: Any) -> Any:
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        return x.detach().cpu().numpy()
    return x


def _literal(a: np.ndarray) -> str:
    """A numpy literal that can be pasted back, every float at full precision."""
    body = np.array2string(a, separator=", ", threshold=10_000, max_line_width=100,
                           floatmode="unique", formatter={"float_kind": lambda v: repr(float(v))})
    return f"np.array({body}, dtype=np.{a.dtype.name})"


def _describe_args(args: tuple, out_index: tuple[int, ...], out_shape: tuple[int, ...]) -> list[str]:
    lines = []
    for k, arg in enumerate(args):
        a = _numpy(arg)
        if not isinstance(a, np.ndarray):
            lines.append(f"  arg {k}: {a!r}")
            continue
        if a.ndim and len(a) <= _FULL_ROWS:
            lines.append(f"  arg {k} {tuple(a.shape)}:\n    " + _literal(a).replace("\n", "\n    "))
            continue
        # large input: the row that the failing output entry reads, when the axes line up
        # ((N, M) matrices of (N, ...) and (M, ...) inputs; (P,) per-point outputs)
        if k < len(out_index) and a.ndim and len(a) == out_shape[k]:
            r = out_index[k]
            lines.append(f"  arg {k} {tuple(a.shape)}, row {r}: " + _literal(a[r]))
        else:
            lines.append(f"  arg {k} {tuple(a.shape)} {a.dtype} (first rows): " + _literal(a[:3]))
    return lines


def _compare(got: Any, want: Any, atol: float, rtol: float, label: str, args: tuple) -> str | None:
    g, w = np.asarray(_numpy(got)), np.asarray(_numpy(want))
    if g.shape != w.shape:
        return (f"{label}: shape {g.shape} differs from the reference's {w.shape}\n"
                f"  got:  {_literal(g) if g.size <= 64 else '...'}\n"
                f"  want: {_literal(w) if w.size <= 64 else '...'}\n" + "\n".join(_describe_args(args, (), ())))
    if g.dtype.kind in "biu" or w.dtype.kind in "biu":
        bad = g != w
        tol = "exact"
    else:
        gf, wf = g.astype(np.float64), w.astype(np.float64)
        bad = ~((np.abs(gf - wf) <= atol + rtol * np.abs(wf)) | (np.isnan(gf) & np.isnan(wf)))
        tol = f"atol={atol:g}, rtol={rtol:g}"
    if not bad.any():
        return None
    first = tuple(int(i) for i in np.argwhere(bad)[0]) if g.ndim else ()
    gv, wv = g[first], w[first]
    diff = ""
    if g.dtype.kind == "f" or w.dtype.kind == "f":
        diff = f"\n  difference: {float(gv) - float(wv)!r}"
    lines = [
        f"{label} differs from the reference at index {list(first)} ({int(bad.sum())} of {bad.size} entries, {tol})",
        f"  got:  {gv.item()!r}",
        f"  want: {wv.item()!r}" + diff,
    ]
    if g.ndim == 1 and g.dtype.kind in "iu":  # index lists (NMS): both in full
        lines += [f"  got (all):  {g.tolist()}", f"  want (all): {w.tolist()}"]
    lines.append("inputs:")
    lines += _describe_args(args, first, g.shape)
    return "\n".join(lines)


def assert_matches(
    fn: Callable[..., Any],
    reference: Callable[..., Any],
    *args: Any,
    atol: float = 0.0,
    rtol: float = 0.0,
    **kwargs: Any,
) -> None:
    """Assert ``fn(*args, **kwargs)`` equals ``reference(*args, **kwargs)``.

    Float results must agree within ``|got - want| <= atol + rtol * |want|`` (NaN equals NaN);
    integer and bool results exactly; tuples of results element by element. Torch tensors are
    compared through numpy. On a mismatch the AssertionError names the first differing entry,
    both values and their difference, and prints the inputs as numpy literals (whole when small,
    else the rows that entry reads), so that the failing case can be pasted into a test.
    """
    got, want = fn(*args, **kwargs), reference(*args, **kwargs)
    name = getattr(fn, "__name__", repr(fn))
    if isinstance(want, tuple):
        if not isinstance(got, tuple) or len(got) != len(want):
            raise AssertionError(f"{name} returned {type(got).__name__} of length "
                                 f"{len(got) if isinstance(got, tuple) else '-'}, the reference a tuple of {len(want)}")
        pairs = [(g, w, f"{name}(...)[{k}]") for k, (g, w) in enumerate(zip(got, want, strict=True))]
    else:
        pairs = [(got, want, f"{name}(...)")]
    for g, w, label in pairs:
        message = _compare(g, w, atol, rtol, label, args)
        if message is not None:
            raise AssertionError(message)
