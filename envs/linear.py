"""Discrete linear time-invariant (LTI) models for the compiled simulation loop.

The world's linear models (infant wrist, quarter car, the Kalman filter's model) are designed
and analysed with python-control, discretised exactly with a zero-order hold (ZOH), and then
stepped inside the compiled (numba) 100 Hz loop with :func:`lti_step` / :func:`lti_output`
(``docs/model.md``: exact zero-order-hold discretisation; python-control for analysis and
discretisation, the loop for stepping).

Tick convention (used by every model built on this module): at each tick the input ``u`` is
the value held over the tick that ends now; the loop calls ``lti_step(x, u, A, B)`` to bring
the state to the end of the tick and then ``lti_output(x, u, C, D)`` for the output at that
instant. With a ZOH discretisation this reproduces the continuous system sampled at the tick
times exactly, whatever the tick.

The kernels are ``@njit(cache=True, inline="always")``: numba inlines them into the calling
@njit loop, which avoids a call with array reference counting on every tick (a 2-state
step + output is several times cheaper inlined than called). They remain callable from
Python. Numba's cache does not track callees; the compiled world's cache is keyed on this
file too (envs/kernel/cache.py), so an edit here recompiles the kernel. Another caller must
clear its own ``__pycache__`` entries after such an edit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import control
import numpy as np
from numba import njit


def _frozen_array(value: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.ascontiguousarray(np.asarray(value, dtype=np.float64).copy())
    if arr.shape != shape:
        raise ValueError(f"DiscreteLTI.{name} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"DiscreteLTI.{name} contains non-finite values")
    arr.setflags(write=False)
    return arr


class LTIArrays(NamedTuple):
    """The matrices of a :class:`DiscreteLTI`, the form the compiled loop takes (one argument)."""

    A: np.ndarray  # (n, n)
    B: np.ndarray  # (n,)
    C: np.ndarray  # (n,)
    D: float


@dataclass(frozen=True)
class DiscreteLTI:
    """A single-input single-output discrete LTI model ``x⁺ = A x + B u``, ``y = C x + D u``.

    Arrays are float64, C-contiguous and read-only (the dataclass is frozen, so are they).
    Units are those of the model that built it (see :mod:`envs.infant.wrist`,
    :mod:`envs.vehicle.roughness`).

    Attributes:
        A: state transition matrix, shape (n, n).
        B: input vector, shape (n,).
        C: output vector, shape (n,).
        D: feedthrough from input to output (scalar).
        dt_s: the tick the model was discretised for, in s.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    dt_s: float

    def __post_init__(self) -> None:
        A = np.asarray(self.A)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"DiscreteLTI.A must be square, got shape {A.shape}")
        n = A.shape[0]
        object.__setattr__(self, "A", _frozen_array(A, (n, n), "A"))
        object.__setattr__(self, "B", _frozen_array(np.ravel(self.B), (n,), "B"))
        object.__setattr__(self, "C", _frozen_array(np.ravel(self.C), (n,), "C"))
        object.__setattr__(self, "D", float(self.D))
        object.__setattr__(self, "dt_s", float(self.dt_s))
        if not self.dt_s > 0.0:
            raise ValueError(f"DiscreteLTI.dt_s = {self.dt_s}: must be > 0")

    @property
    def arrays(self) -> LTIArrays:
        """``(A, B, C, D)`` as one :class:`LTIArrays` for the compiled loop."""
        return LTIArrays(self.A, self.B, self.C, self.D)

    @property
    def n_states(self) -> int:
        """Number of states n."""
        return int(self.A.shape[0])

    def to_control(self) -> control.StateSpace:
        """This model as a discrete-time python-control ``StateSpace`` (for analysis)."""
        n = self.n_states
        return control.ss(self.A, self.B.reshape(n, 1), self.C.reshape(1, n), [[self.D]], self.dt_s)


def discretize_zoh(sys: control.StateSpace, dt_s: float) -> DiscreteLTI:
    """Exact zero-order-hold discretisation of a continuous SISO state-space model.

    Uses python-control's ``c2d(sys, dt_s, method="zoh")``: the input is held constant over
    each tick, so the discrete model equals the continuous one at the tick times
    (``docs/model.md``).

    Args:
        sys: continuous-time (``sys.dt == 0``), single-input single-output ``StateSpace``.
        dt_s: tick in s, > 0.

    Returns:
        The :class:`DiscreteLTI` for tick ``dt_s``.
    """
    if not isinstance(sys, control.StateSpace):
        raise TypeError(f"sys must be a control.StateSpace, got {type(sys).__name__}")
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise ValueError(
            f"sys must be single-input single-output, got {sys.ninputs} in, {sys.noutputs} out"
        )
    if not control.isctime(sys, strict=True):
        raise ValueError(f"sys must be continuous-time (dt = 0), got dt = {sys.dt}")
    dt_s = float(dt_s)
    if not (np.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s = {dt_s}: must be a finite number > 0")
    sysd = control.c2d(sys, dt_s, method="zoh")
    return DiscreteLTI(
        A=np.asarray(sysd.A),
        B=np.asarray(sysd.B)[:, 0],
        C=np.asarray(sysd.C)[0, :],
        D=float(np.asarray(sysd.D)[0, 0]),
        dt_s=dt_s,
    )


@njit(cache=True, inline="always")
def lti_step(x: np.ndarray, u: float, A: np.ndarray, B: np.ndarray) -> None:
    """Advance the state one tick in place: ``x ← A x + B u`` (numba, float64 arrays).

    Orders 2, 3 and 4 (wrist, Kalman filter, quarter car) are written out so the 100 Hz loop
    allocates nothing; other orders use a scratch array.
    """
    n = x.shape[0]
    if n == 2:
        x0 = x[0]
        x1 = x[1]
        x[0] = A[0, 0] * x0 + A[0, 1] * x1 + B[0] * u
        x[1] = A[1, 0] * x0 + A[1, 1] * x1 + B[1] * u
    elif n == 3:
        x0 = x[0]
        x1 = x[1]
        x2 = x[2]
        x[0] = A[0, 0] * x0 + A[0, 1] * x1 + A[0, 2] * x2 + B[0] * u
        x[1] = A[1, 0] * x0 + A[1, 1] * x1 + A[1, 2] * x2 + B[1] * u
        x[2] = A[2, 0] * x0 + A[2, 1] * x1 + A[2, 2] * x2 + B[2] * u
    elif n == 4:
        x0 = x[0]
        x1 = x[1]
        x2 = x[2]
        x3 = x[3]
        x[0] = A[0, 0] * x0 + A[0, 1] * x1 + A[0, 2] * x2 + A[0, 3] * x3 + B[0] * u
        x[1] = A[1, 0] * x0 + A[1, 1] * x1 + A[1, 2] * x2 + A[1, 3] * x3 + B[1] * u
        x[2] = A[2, 0] * x0 + A[2, 1] * x1 + A[2, 2] * x2 + A[2, 3] * x3 + B[2] * u
        x[3] = A[3, 0] * x0 + A[3, 1] * x1 + A[3, 2] * x2 + A[3, 3] * x3 + B[3] * u
    else:
        old = x.copy()
        for i in range(n):
            acc = B[i] * u
            for j in range(n):
                acc += A[i, j] * old[j]
            x[i] = acc


@njit(cache=True, inline="always")
def lti_output(x: np.ndarray, u: float, C: np.ndarray, D: float) -> float:
    """The output ``y = C x + D u`` (numba, float64 arrays)."""
    y = D * u
    for i in range(x.shape[0]):
        y += C[i] * x[i]
    return y
