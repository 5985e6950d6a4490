"""Constraint and force maths as pure functions (compiled with Numba, inlined into the solvers).

Each function takes positions as three scalars or small arrays and returns corrections; the
solver kernels only gather, call and scatter.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = [
    "EPSILON_LENGTH",
    "dihedral_angle",
    "dihedral_angle_gradient",
    "xpbd_delta_lambda",
    "wrap_angle",
]

EPSILON_LENGTH = 1e-9
"""Lengths below this [m] count as zero: a spring or normal that short is skipped, not divided by."""


@njit(cache=True, inline="always")
def xpbd_delta_lambda(
    c: float, grad_w_grad: float, alpha_tilde: float, gamma: float, c_dot_dt: float
) -> float:
    """XPBD multiplier update for one constraint with lambda reset every substep (small steps).

    Macklin, Mueller & Chentanez 2016, "XPBD", eq. (18) with the damping term of eq. (26):
        dlambda = -(C + gamma * gradC . (x - x_prev)) / ((1 + gamma) * sum_i w_i |grad_i C|^2 + alpha~)
    with alpha~ = compliance / dt^2 and gamma = alpha~ * beta~ / dt. Small steps (Macklin et al.
    2019) take one iteration per substep, so the accumulated lambda is zero.
    """
    return -(c + gamma * c_dot_dt) / ((1.0 + gamma) * grad_w_grad + alpha_tilde)


@njit(cache=True, inline="always")
def wrap_angle(a: float) -> float:
    """Map an angle difference into (-pi, pi]."""
    while a > math.pi:
        a -= 2.0 * math.pi
    while a <= -math.pi:
        a += 2.0 * math.pi
    return a


@njit(cache=True, inline="always")
def sub3(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True, inline="always")
def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def scale3(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


@njit(cache=True, inline="always")
def add3(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True)
def dihedral_angle(x0, x1, x2, x3) -> float:
    """Signed dihedral angle [rad] across edge x0-x1 between triangles (x0, x1, x2) and (x1, x0, x3).

    Points are 3-tuples (or length-3 arrays). 0 for a flat pair; the sign says to which side the
    hinge folds. Returns 0 for a degenerate pair.
    """
    e = sub3(x1, x0)
    n1 = cross3(e, sub3(x2, x0))
    n2 = cross3(sub3(x0, x1), sub3(x3, x1))
    ln1 = math.sqrt(dot3(n1, n1))
    ln2 = math.sqrt(dot3(n2, n2))
    le = math.sqrt(dot3(e, e))
    if ln1 < EPSILON_LENGTH**2 or ln2 < EPSILON_LENGTH**2 or le < EPSILON_LENGTH:
        return 0.0
    return math.atan2(dot3(cross3(n1, n2), e) / (le * ln1 * ln2), dot3(n1, n2) / (ln1 * ln2))


@njit(cache=True)
def dihedral_angle_gradient(x0, x1, x2, x3):
    """Gradient of `dihedral_angle` with respect to x0..x3: (ok, g0, g1, g2, g3).

    Bridson, Marino & Fedkiw 2003, "Simulation of clothing with folds and wrinkles", section 4:
    with E = x1 - x0, N1 = (x2 - x0) x (x2 - x1), N2 = (x3 - x1) x (x3 - x0),
        d theta/d x2 = -|E| N1/|N1|^2,   d theta/d x3 = -|E| N2/|N2|^2,
        d theta/d x0 = -((x2 - x1).E/|E|) N1/|N1|^2 - ((x3 - x1).E/|E|) N2/|N2|^2,
        d theta/d x1 = +((x2 - x0).E/|E|) N1/|N1|^2 + ((x3 - x0).E/|E|) N2/|N2|^2,
    (signs for this module's angle convention, checked against finite differences in the tests).
    ok is False for a degenerate pair (then the gradients are zero).
    """
    zero = (0.0, 0.0, 0.0)
    e = sub3(x1, x0)
    le = math.sqrt(dot3(e, e))
    n1 = cross3(sub3(x2, x0), sub3(x2, x1))
    n2 = cross3(sub3(x3, x1), sub3(x3, x0))
    l1 = dot3(n1, n1)
    l2 = dot3(n2, n2)
    if le < EPSILON_LENGTH or l1 < EPSILON_LENGTH**4 or l2 < EPSILON_LENGTH**4:
        return False, zero, zero, zero, zero
    m1 = scale3(n1, 1.0 / l1)
    m2 = scale3(n2, 1.0 / l2)
    g2 = scale3(m1, -le)
    g3 = scale3(m2, -le)
    g0 = add3(scale3(m1, -dot3(sub3(x2, x1), e) / le), scale3(m2, -dot3(sub3(x3, x1), e) / le))
    g1 = add3(scale3(m1, dot3(sub3(x2, x0), e) / le), scale3(m2, dot3(sub3(x3, x0), e) / le))
    return True, g0, g1, g2, g3
