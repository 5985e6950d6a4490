"""Constraint and force maths as pure functions (compiled with Numba, inlined into the solvers).

Each function takes positions as 3-tuples and returns the constraint's value, its gradient or a
correction; the solver kernels only gather, call and scatter. The functions use no floating-point
literals in their arithmetic, so that float32 inputs are computed in float32 (a literal such as
1.0 is float64 in Numba and would promote the whole expression); degenerate inputs are reported
by an `ok` flag instead of a branch that returns literal zeros.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = [
    "EPSILON_LENGTH",
    "dihedral_angle",
    "dihedral_angle_and_gradient",
    "spring_force",
    "xpbd_delta_lambda",
    "xpbd_distance_step",
]

EPSILON_LENGTH = 1e-9
"""Lengths below this [m] count as zero: a spring or normal that short is skipped, not divided by."""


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


@njit(cache=True, inline="always")
def xpbd_delta_lambda(
    c: float, grad_w_grad: float, alpha_tilde: float, gamma: float, c_dot_dt: float, lam: float
) -> float:
    """XPBD multiplier update of one constraint (Macklin, Mueller & Chentanez 2016, "XPBD").

    Eq. (18) with the damping term of eq. (26):
        dlambda = -(C + alpha~ lambda + gamma gradC . (x - x_prev))
                  / ((1 + gamma) sum_i w_i |grad_i C|^2 + alpha~)
    with alpha~ = compliance / dt^2, gamma = alpha~ beta~ / dt and lambda the multiplier
    accumulated over the substep's earlier iterations (zero in its first).
    """
    return -(c + alpha_tilde * lam + gamma * c_dot_dt) / (grad_w_grad + gamma * grad_w_grad + alpha_tilde)


@njit(cache=True, inline="always")
def spring_force(xi, xj, vi, vj, rest, stiffness, damping):
    """Linear spring-damper between x_i and x_j (Provot 1995): (ok, f, d).

    With d = x_j - x_i, L = |d| and u = d / L, the force on x_i is
        (k (L - rest) + c u . (v_j - v_i)) u = f d,   f = (k (L - rest) L + c d . (v_j - v_i)) / L^2,
    and the force on x_j is -f d. vi, vj: velocities [m/s]; stiffness k [N/m]; damping c [N s/m].
    ok is False for coincident points (then f is undefined).
    """
    d = sub3(xj, xi)
    length2 = dot3(d, d)
    length = math.sqrt(length2)
    f = (stiffness * (length - rest) * length + damping * dot3(d, sub3(vj, vi))) / length2
    return length >= EPSILON_LENGTH, f, d


@njit(cache=True, inline="always")
def xpbd_distance_step(xi, xj, vi, vj, w, rest, alpha_tilde, gamma, lam):
    """One XPBD step of the distance constraint C = |x_j - x_i| - rest: (ok, dlambda, s, d).

    vi, vj: the particles' displacements since the start of the substep [m]; w = w_i + w_j
    [1/kg]; alpha_tilde, gamma, lam as in `xpbd_delta_lambda`. With d = x_j - x_i and
    L = |d|, grad_j C = d / L = -grad_i C, so `xpbd_delta_lambda` reads
        dlambda = -(C + alpha~ lambda + gamma d . (v_j - v_i) / L) / ((1 + gamma) w + alpha~),
    and the corrections are x_i -= w_i s d, x_j += w_j s d with s = dlambda / L. Multiplying the
    fraction by L / L gives s with one division:
        s = -(C L + alpha~ lambda L + gamma d . (v_j - v_i)) / (L^2 ((1 + gamma) w + alpha~)).
    ok is False for coincident points (then the other values are undefined).
    """
    d = sub3(xj, xi)
    length2 = dot3(d, d)
    length = math.sqrt(length2)
    c = length - rest
    s = -((c + alpha_tilde * lam) * length + gamma * dot3(d, sub3(vj, vi))) / (
        length2 * (w + gamma * w + alpha_tilde)
    )
    return length >= EPSILON_LENGTH, s * length, s, d


@njit(cache=True, inline="always")
def _hinge(x0, x1, x2, x3):
    """Shared terms of the dihedral angle across the edge e = x1 - x0 between the triangles
    (x0, x1, x2) and (x1, x0, x3): the (unnormalised) triangle normals n1 = e x (x2 - x0),
    n2 = (x3 - x0) x e, and the angle's sine and cosine both scaled by |n1| |n2|."""
    e = sub3(x1, x0)
    a = sub3(x2, x0)
    b = sub3(x3, x0)
    n1 = cross3(e, a)
    n2 = cross3(b, e)
    le2 = dot3(e, e)
    le = math.sqrt(le2)
    # (n1 x n2) . e = -((e x a) . b) |e|^2 (expand (e x a) x (b x e)); divided by |e| > 0:
    sin_scaled = -dot3(n1, b) * le
    cos_scaled = dot3(n1, n2)
    return e, a, b, n1, n2, le, le2, sin_scaled, cos_scaled


@njit(cache=True)
def dihedral_angle(x0, x1, x2, x3) -> float:
    """Signed dihedral angle [rad] across edge x0-x1 between triangles (x0, x1, x2) and (x1, x0, x3).

    Points are 3-tuples (or length-3 arrays). 0 for a flat pair; the sign says to which side the
    hinge folds. Returns 0 for a degenerate pair (atan2(0, 0)).
    """
    _, _, _, _, _, _, _, sin_scaled, cos_scaled = _hinge(x0, x1, x2, x3)
    return math.atan2(sin_scaled, cos_scaled)


@njit(cache=True, inline="always")
def dihedral_angle_and_gradient(x0, x1, x2, x3, cos_rest, sin_rest):
    """The dihedral angle relative to a rest angle theta0, and its gradient: (ok, C, g0, g1, g2, g3).

    C = theta - theta0 wrapped into (-pi, pi] (computed as atan2(sin(theta - theta0),
    cos(theta - theta0)) from cos_rest = cos theta0 and sin_rest = sin theta0, so no wrapping
    branch is needed); g_k = d theta / d x_k. Bridson, Marino & Fedkiw 2003, "Simulation of
    clothing with folds and wrinkles", section 4, with E = x1 - x0 and the normals of `_hinge`:
        d theta/d x2 = -|E| n1/|n1|^2,   d theta/d x3 = -|E| n2/|n2|^2,
        d theta/d x1 = ((x2 - x0).E/|E|) n1/|n1|^2 + ((x3 - x0).E/|E|) n2/|n2|^2,
        d theta/d x0 = -(g1 + g2 + g3)   (the angle is invariant under translation),
    with signs for this module's angle convention (checked against central finite differences in
    tests/test_kernels.py). The angle and the gradient share the normals, so they cost one pass.
    ok is False for a degenerate pair (a zero-length edge or a zero-area triangle); then C and
    the gradients are undefined.
    """
    e, a, b, n1, n2, le, le2, sin_scaled, cos_scaled = _hinge(x0, x1, x2, x3)
    l1 = dot3(n1, n1)
    l2 = dot3(n2, n2)
    ok = le >= EPSILON_LENGTH and l1 >= EPSILON_LENGTH**4 and l2 >= EPSILON_LENGTH**4
    c = math.atan2(
        sin_scaled * cos_rest - cos_scaled * sin_rest, cos_scaled * cos_rest + sin_scaled * sin_rest
    )
    f1 = le / l1
    f2 = le / l2
    g2 = scale3(n1, -f1)
    g3 = scale3(n2, -f2)
    g1 = add3(scale3(n1, f1 * dot3(a, e) / le2), scale3(n2, f2 * dot3(b, e) / le2))
    g0 = (-(g1[0] + g2[0] + g3[0]), -(g1[1] + g2[1] + g3[1]), -(g1[2] + g2[2] + g3[2]))
    return ok, c, g0, g1, g2, g3
