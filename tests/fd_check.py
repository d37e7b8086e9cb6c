"""An analytic Jacobian against finite differences whose error is estimated, not assumed.

A central difference of step ``t`` has a truncation error ``a t² + b t⁴ + ...`` that no fixed
tolerance bounds: it grows without limit near a singularity of h (a cylinder seen at grazing
incidence, where ``dtheta/du = 1 / (r cos theta)``). So each column is differenced at three
steps ``s, s/2, s/4`` and

- ``R = (4 fd(s/4) - fd(s/2)) / 3`` (Richardson) cancels the ``t²`` term;
- ``e = |fd(s/2) - fd(s/4)|`` (three quarters of ``a (s/2)²``) bounds what is left of it in R,
  to which the rounding bound of R is added: each h carries at most ``delta`` of rounding
  (a few ulp of h and of each state's contribution, ``|∂h/∂x_j| (|x_j| + scale_j)``), a
  difference of step t at most ``delta / t``, R at most ``6 delta / s``;
- the estimate is trusted only where the differences shrink as ``t²`` says they must
  (``|fd(s/2) - fd(s/4)| <= |fd(s) - fd(s/2)| / 2`` up to rounding, 1/4 being the asymptotic
  ratio) and where the whole stencil lies in the model's domain. Elsewhere (a stencil too
  wide for the curvature) the entry is not checked; the callers assert that the entries left
  make up most of them, and that the bound is tight where it is checked, so that a wrong H
  cannot hide behind a loose one.

Nothing here looks at H to decide what to check or how tightly: the bound comes from h alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

EPS = float(np.finfo(float).eps)
#: ulp allowance per evaluation of h (the chain has some tens of operations)
ROUND_ULP = 64.0


class FdCheck(NamedTuple):
    """Per sensor and checked column (m, k): |H - R|, the bound it must stay within, whether
    the entry was checked, and R itself."""

    err: FloatArray
    bound: FloatArray
    checked: BoolArray
    ref: FloatArray

    @property
    def passed(self) -> bool:
        return bool((self.err <= self.bound)[self.checked].all())

    @property
    def failed(self) -> BoolArray:
        """(m, k): checked entries beyond their bound."""
        return self.checked & (self.err > self.bound)


def check_jacobian(h_of: Callable[[FloatArray], tuple[FloatArray, BoolArray]], x: FloatArray,
                   H: FloatArray, cols: Sequence[int], steps: Sequence[float],
                   scales: Sequence[float], levels: int = 2, shrink: float = 16.0) -> FdCheck:
    """Compare ``H[:, cols]`` with Richardson-extrapolated central differences of ``h_of``.

    :param h_of: ``x -> (h (m,), valid (m,))``, the model's h and domain.
    :param cols: the state columns to check; ``steps`` and ``scales`` (the magnitude whose
        rounding enters through that state: mm for lengths, 1 for lambda or an angle) per col.
    :param levels: the check is made at ``levels`` base steps, ``step / shrink**k``; each entry
        keeps the level with the smallest bound among those it passes the regime test at (a
        smaller step resolves a stronger curvature, at the price of more rounding).
    """
    h0, v0 = h_of(x)
    best: FdCheck | None = None
    for k in range(levels):
        chk = _check_at(h_of, h0, v0, x, H, cols, [s / shrink**k for s in steps], scales)
        if best is None:
            best = chk
            continue
        take = chk.checked & (~best.checked | (chk.bound < best.bound))
        best = FdCheck(*(np.where(take, a, b) for a, b in zip(chk, best, strict=True)))
    assert best is not None
    return best


def _check_at(h_of: Callable[[FloatArray], tuple[FloatArray, BoolArray]], h0: FloatArray,
              v0: BoolArray, x: FloatArray, H: FloatArray, cols: Sequence[int],
              steps: Sequence[float], scales: Sequence[float]) -> FdCheck:
    """:func:`check_jacobian` at one set of base steps (module docstring)."""
    fds, ok = [], []
    for j, s in zip(cols, steps, strict=True):
        f, good = [], v0.copy()
        for t in (s, 0.5 * s, 0.25 * s):
            xp, xm = x.copy(), x.copy()
            xp[j] += t
            xm[j] -= t
            (hp, vp), (hm, vm) = h_of(xp), h_of(xm)
            good &= vp & vm
            f.append((hp - hm) / (2.0 * t))
        fds.append(f)
        ok.append(good)
    delta = ROUND_ULP * EPS * (np.abs(h0) + sum(
        np.abs(f[2]) * (abs(x[j]) + sc) for f, j, sc in zip(fds, cols, scales, strict=True)))
    err, bound, checked, ref = [], [], [], []
    for f, good, j, s in zip(fds, ok, cols, steps, strict=True):
        e1, e2 = np.abs(f[0] - f[1]), np.abs(f[1] - f[2])
        rnd = 6.0 * delta / s
        r = (4.0 * f[2] - f[1]) / 3.0
        checked.append(good & (e2 <= 0.5 * e1 + rnd))
        err.append(np.abs(H[:, j] - r))
        bound.append(e2 + rnd)
        ref.append(r)
    return FdCheck(err=np.column_stack(err), bound=np.column_stack(bound),
                   checked=np.column_stack(checked), ref=np.column_stack(ref))
