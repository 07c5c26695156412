"""Observability canonical form of eq. (4)'s torque path: the identifiable 12 of its 18 θ.

The torque path (Ῡp1, Ῡp2, Ῡp) of eq. (4) is a 3rd-order linear system from the inputs
(Ῡf, Ῡc0, Ῡc1) to the measured Ῡp; Ῡp1, Ῡp2 are not measured.  Every change of the
hidden coordinates h̃ = T·h + v·Ῡp (T 2×2 invertible, v ∈ R²) gives the same Ῡp for every
input: a 6-dimensional family of θ with identical outputs, so 6 of the 18 entries are not
identifiable (the Gauss-Newton covariance shows exactly 6 flat directions).

The canonical form picks one member: ω·h̃1 = dῩp/dt − (direct input terms), ω·h̃2 =
dh̃1/dt − (direct input terms), with a rate ω (``CANONICAL_RATE``, 20 1/s) that keeps the
hidden states the size of Ῡp, i.e.

    dῩp/dt  = ω Ῡp1                       + θ34 Ῡf + θ35 Ῡc0 + θ38 Ῡc1
    dῩp1/dt =         ω Ῡp2               + θ24 Ῡf + θ25 Ῡc0 + θ36 Ῡc1
    dῩp2/dt = θ26 Ῡp1 + θ27 Ῡp2 + θ28 Ῡp  + θ29 Ῡf + θ30 Ῡc0 + θ37 Ῡc1

(θ21 = 0, θ22 = ω, θ23 = 0, θ31 = ω, θ32 = 0, θ33 = 0: the 12 free entries are the
characteristic polynomial's 3 coefficients and the 9 input coefficients - the transfer
function).  It exists whenever (Ῡp1, Ῡp2) are observable from Ῡp.  The N̄p row and eq. (3)
see only Ῡp, so they are unchanged.
"""

from __future__ import annotations

import numpy as np

from shiftlab.errors import ModelError

#: rate ω [1/s] of the canonical hidden states (≈ the torque path's own rates)
CANONICAL_RATE = 20.0
#: the torque-path entries the canonical form fixes, and their values
CANONICAL_FIXED = {"theta21": 0.0, "theta22": CANONICAL_RATE, "theta23": 0.0,
                   "theta31": CANONICAL_RATE, "theta32": 0.0, "theta33": 0.0}

# eq. (4) positions (rows Ῡp1, Ῡp2, Ῡp; A columns Ῡp1, Ῡp2, Ῡp; B columns Ῡf, Ῡc0, Ῡc1)
_A = (("theta21", "theta22", "theta23"), ("theta26", "theta27", "theta28"),
      ("theta31", "theta32", "theta33"))
_B = (("theta24", "theta25", "theta36"), ("theta29", "theta30", "theta37"),
      ("theta34", "theta35", "theta38"))
_HIDDEN = ("propshaft_torque_1", "propshaft_torque_2", "propshaft_torque")


def torque_path_names() -> list[str]:
    """The 18 θ names of the torque path (A and B entries)."""
    return [k for row in _A + _B for k in row]


def has_torque_path(model) -> bool:
    names = set(model.param_names)
    return all(k in names for row in _A + _B for k in row) and set(_HIDDEN) <= set(
        model.state_names)


def torque_path(model, theta):
    """(A 3×3, B 3×3) of the torque path from θ (eq. 4 positions)."""
    th = dict(zip(model.param_names, np.asarray(theta, float), strict=True))
    return (np.array([[th[k] for k in row] for row in _A]),
            np.array([[th[k] for k in row] for row in _B]))


def canonical_transform(A) -> np.ndarray:
    """M (3×3) with z = M·(Ῡp1, Ῡp2, Ῡp) in canonical coordinates (Ῡp kept)."""
    a_yh, a_yy = A[2, :2], A[2, 2]
    A_hh, a_hy = A[:2, :2], A[:2, 2]
    T = np.vstack([a_yh, a_yh @ A_hh + a_yy * a_yh])
    v = np.array([a_yy, a_yh @ a_hy + a_yy ** 2])
    if np.linalg.cond(T) > 1e12:
        raise ModelError("the hidden torque-path states are not observable from the "
                         "propshaft torque at this θ; no canonical form")
    M = np.eye(3)
    M[:2, :2], M[:2, 2] = T, v
    w = CANONICAL_RATE
    return np.diag([1.0 / w, 1.0 / w ** 2, 1.0]) @ M


def to_canonical(model, theta, q0=None):
    """(θ', q0') with the same outputs for every input, θ' in the canonical form.

    q0 (E, n) or None: the hidden start states are transformed too.
    """
    if not has_torque_path(model):
        raise ModelError(f"{model.name} has no eq. (4) torque path")
    theta = np.asarray(theta, float)
    A, B = torque_path(model, theta)
    M = canonical_transform(A)
    A2 = M @ A @ np.linalg.inv(M)
    B2 = M @ B
    out = theta.copy()
    idx = {k: i for i, k in enumerate(model.param_names)}
    for r in range(3):
        for c in range(3):
            out[idx[_A[r][c]]] = A2[r, c]
            out[idx[_B[r][c]]] = B2[r, c]
    for k, v in CANONICAL_FIXED.items():  # exact (they are, to rounding)
        out[idx[k]] = v
    if q0 is None:
        return out
    q0 = np.array(q0, float, copy=True)
    si = model.state_index(list(_HIDDEN))
    q0[..., si] = q0[..., si] @ M.T
    return out, q0
