"""Compiled hot paths (numba, nopython): 4-joint finger chain FK, its analytic fingertip Jacobian,
and the damped Gauss-Newton thumb solve. The chain constants come from the pinocchio model
(`FingerChain.constants`); tests check these kernels against pinocchio and finite differences.

A chain is: for joint k, a fixed placement (R_k, t_k) from the previous joint frame, then a
rotation about the unit axis a_k by q_k; the fingertip is a fixed point in the last frame.
Kernels write into caller-owned buffers (`Workspace`) and allocate nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# thumb_gn params layout
P_LAMBDA_O, P_LAMBDA_S, P_DAMP, P_STEP, P_TOL, P_STEP_TOL, P_MAX_ITERS, P_INV_UNIT = range(8)
N_PARAMS = 8
# workspace rows (each row 4 wide): R 0-2, Rk 3-5, T 6-8, origins 9-12, world axes 13-16, misc 17-24
WS_ROWS = 25


def workspace() -> np.ndarray:
    return np.zeros((WS_ROWS, 4))


@njit(cache=True)
def _matmul3_into(A: np.ndarray, a0: int, B: np.ndarray, b0: int, out: np.ndarray, o0: int) -> None:
    for i in range(3):
        x0, x1, x2 = A[a0 + i, 0], A[a0 + i, 1], A[a0 + i, 2]
        for j in range(3):
            out[o0 + i, j] = x0 * B[b0, j] + x1 * B[b0 + 1, j] + x2 * B[b0 + 2, j]


@njit(cache=True)
def chain_tip_jacobian(
    R_fixed: np.ndarray,  # (12, 4): 4 stacked 3x3 rotations (4th column unused)
    t_fixed: np.ndarray,  # (4, 3)
    axes: np.ndarray,  # (4, 3) unit joint axes in their own frames
    tip_local: np.ndarray,  # (3,)
    q: np.ndarray,  # (4,)
    ws: np.ndarray,  # (WS_ROWS, 4) workspace
    tip_out: np.ndarray,  # (3,)
    J_out: np.ndarray,  # (3, 4)
    with_jacobian: bool,
) -> None:
    # R = identity, p = 0
    for i in range(3):
        for j in range(3):
            ws[i, j] = 1.0 if i == j else 0.0
    px = py = pz = 0.0
    for k in range(4):
        t = t_fixed[k]
        px += ws[0, 0] * t[0] + ws[0, 1] * t[1] + ws[0, 2] * t[2]
        py += ws[1, 0] * t[0] + ws[1, 1] * t[1] + ws[1, 2] * t[2]
        pz += ws[2, 0] * t[0] + ws[2, 1] * t[1] + ws[2, 2] * t[2]
        _matmul3_into(ws, 0, R_fixed, 3 * k, ws, 6)  # T = R @ R_k
        ws[9 + k, 0], ws[9 + k, 1], ws[9 + k, 2] = px, py, pz
        ax, ay, az = axes[k, 0], axes[k, 1], axes[k, 2]
        for i in range(3):  # world axis = T @ a_k (unchanged by the joint's own rotation)
            ws[13 + k, i] = ws[6 + i, 0] * ax + ws[6 + i, 1] * ay + ws[6 + i, 2] * az
        c, s = math.cos(q[k]), math.sin(q[k])
        C = 1.0 - c
        ws[3, 0], ws[3, 1], ws[3, 2] = c + ax * ax * C, ax * ay * C - az * s, ax * az * C + ay * s
        ws[4, 0], ws[4, 1], ws[4, 2] = ay * ax * C + az * s, c + ay * ay * C, ay * az * C - ax * s
        ws[5, 0], ws[5, 1], ws[5, 2] = az * ax * C - ay * s, az * ay * C + ax * s, c + az * az * C
        _matmul3_into(ws, 6, ws, 3, ws, 0)  # R = T @ Rot(a_k, q_k)
    x = px + ws[0, 0] * tip_local[0] + ws[0, 1] * tip_local[1] + ws[0, 2] * tip_local[2]
    y = py + ws[1, 0] * tip_local[0] + ws[1, 1] * tip_local[1] + ws[1, 2] * tip_local[2]
    z = pz + ws[2, 0] * tip_local[0] + ws[2, 1] * tip_local[1] + ws[2, 2] * tip_local[2]
    tip_out[0], tip_out[1], tip_out[2] = x, y, z
    if not with_jacobian:
        return
    for k in range(4):  # J[:, k] = a_k x (tip - o_k)
        a0, a1, a2 = ws[13 + k, 0], ws[13 + k, 1], ws[13 + k, 2]
        r0, r1, r2 = x - ws[9 + k, 0], y - ws[9 + k, 1], z - ws[9 + k, 2]
        J_out[0, k] = a1 * r2 - a2 * r1
        J_out[1, k] = a2 * r0 - a0 * r2
        J_out[2, k] = a0 * r1 - a1 * r0


@njit(cache=True)
def _cholesky_solve4(H: np.ndarray, g: np.ndarray, out: np.ndarray) -> bool:
    """Solve H out = g for symmetric positive-definite 4x4 H in place (H is overwritten by L)."""
    for j in range(4):
        d = H[j, j]
        for k in range(j):
            d -= H[j, k] * H[j, k]
        if d <= 0.0:
            return False
        d = math.sqrt(d)
        H[j, j] = d
        for i in range(j + 1, 4):
            s = H[i, j]
            for k in range(j):
                s -= H[i, k] * H[j, k]
            H[i, j] = s / d
    for i in range(4):
        s = g[i]
        for k in range(i):
            s -= H[i, k] * out[k]
        out[i] = s / H[i, i]
    for i in range(3, -1, -1):
        s = out[i]
        for k in range(i + 1, 4):
            s -= H[k, i] * out[k]
        out[i] = s / H[i, i]
    return True


@njit(cache=True)
def thumb_gn(
    R_fixed: np.ndarray,
    t_fixed: np.ndarray,
    axes: np.ndarray,
    tip_local: np.ndarray,
    q_min: np.ndarray,
    q_max: np.ndarray,
    params: np.ndarray,  # (N_PARAMS,)
    target: np.ndarray,  # (3,) [m] thumb tip target, LEAP palm frame
    m_dir: np.ndarray,  # (3,) unit opposition direction, LEAP palm frame
    x_idx: np.ndarray,  # (3,) [m] LEAP index tip, held fixed
    q_anchor: np.ndarray,  # (4,) warm start and smoothing anchor
    ws: np.ndarray,  # (WS_ROWS, 4) chain workspace
    x: np.ndarray,  # (3,) scratch: thumb tip
    J: np.ndarray,  # (3, 4) scratch: thumb tip Jacobian [m/rad]
    H: np.ndarray,  # (4, 4) scratch
    g: np.ndarray,  # (4,) scratch
    dq: np.ndarray,  # (4,) scratch
    q_out: np.ndarray,  # (4,) solution
    stats_out: np.ndarray,  # (3,): iterations, |e| [m], |n - m|
) -> None:
    lam_o, lam_s, damp = params[P_LAMBDA_O], params[P_LAMBDA_S], params[P_DAMP]
    step, step_tol, inv = params[P_STEP], params[P_STEP_TOL], params[P_INV_UNIT]
    tol = params[P_TOL] * inv
    max_iters = int(params[P_MAX_ITERS])
    inv2 = inv * inv
    q = q_out
    q_acc = ws[17]  # the last accepted iterate (first 4 entries)
    for i in range(4):
        q[i] = q_anchor[i]
    it = 0
    s_cur = step
    f_acc = math.inf
    finish = False  # stop at the accepted iterate once it is evaluated
    while True:
        chain_tip_jacobian(R_fixed, t_fixed, axes, tip_local, q, ws, x, J, True)
        e0, e1, e2 = (target[0] - x[0]) * inv, (target[1] - x[1]) * inv, (target[2] - x[2]) * inv
        err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        v0, v1, v2 = (x_idx[0] - x[0]) * inv, (x_idx[1] - x[1]) * inv, (x_idx[2] - x[2]) * inv
        nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        n0, n1, n2 = v0 / nv, v1 / nv, v2 / nv
        f = err * err + lam_o * ((n0 - m_dir[0]) ** 2 + (n1 - m_dir[1]) ** 2 + (n2 - m_dir[2]) ** 2)
        for i in range(4):
            f += lam_s * (q[i] - q_anchor[i]) ** 2
        # Gauss-Newton drops the residual's curvature, which an out-of-reach target (a stretched thumb, a
        # large residual) makes large: a full step can go uphill and the iterates then cycle by tenths of a
        # radian on a constant target. So a step that raises the objective is undone and the step halved.
        if f > f_acc:
            for i in range(4):
                q[i] = q_acc[i]
            s_cur *= 0.5
            continue  # (re-evaluated at the accepted iterate, where the stop tests below run)
        if f < f_acc:  # a new iterate (not the undone step's return): the step may grow back
            s_cur = min(step, 2.0 * s_cur)
        f_acc = f
        for i in range(4):
            q_acc[i] = q[i]
        if finish or err < tol or it >= max_iters:
            break
        co = lam_o / (nv * nv)
        ko = lam_o / nv
        nm = n0 * m_dir[0] + n1 * m_dir[1] + n2 * m_dir[2]
        # r = e - (lambda_o/|v|) P m, so g = J'r + lambda_s (q_anchor - q); J is in the length unit (J * inv).
        r0 = e0 - ko * (m_dir[0] - n0 * nm)
        r1 = e1 - ko * (m_dir[1] - n1 * nm)
        r2 = e2 - ko * (m_dir[2] - n2 * nm)
        for i in range(4):
            wi = (n0 * J[0, i] + n1 * J[1, i] + n2 * J[2, i]) * inv  # (J'n)_i: J'PJ = J'J - w w'
            for j in range(i + 1):
                wj = (n0 * J[0, j] + n1 * J[1, j] + n2 * J[2, j]) * inv
                jtj = (J[0, i] * J[0, j] + J[1, i] * J[1, j] + J[2, i] * J[2, j]) * inv2
                H[i, j] = (1.0 + co) * jtj - co * wi * wj
            H[i, i] += damp
            g[i] = (J[0, i] * r0 + J[1, i] * r1 + J[2, i] * r2) * inv + lam_s * (q_anchor[i] - q[i])
        if not _cholesky_solve4(H, g, dq):
            break
        dn = 0.0
        for i in range(4):
            d = dq[i] * s_cur
            q[i] = min(max(q[i] + d, q_min[i]), q_max[i])
            dn += d * d
        it += 1
        finish = math.sqrt(dn) < step_tol  # evaluated (and undone if uphill) at the loop's top, then stop
    v0, v1, v2 = x_idx[0] - x[0], x_idx[1] - x[1], x_idx[2] - x[2]
    nrm = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if nrm > 0:
        v0, v1, v2 = v0 / nrm, v1 / nrm, v2 / nrm
    d0, d1, d2 = v0 - m_dir[0], v1 - m_dir[1], v2 - m_dir[2]
    stats_out[0] = it
    stats_out[1] = err / inv
    stats_out[2] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@njit(cache=True)
def thumb_gn_multistart(
    R_fixed: np.ndarray,
    t_fixed: np.ndarray,
    axes: np.ndarray,
    tip_local: np.ndarray,
    q_min: np.ndarray,
    q_max: np.ndarray,
    params: np.ndarray,  # (N_PARAMS,) as thumb_gn's (the cold ones: no smoothing term)
    target: np.ndarray,  # (3,) [m]
    m_dir: np.ndarray,  # (3,) unit
    x_idx: np.ndarray,  # (3,) [m]
    starts: np.ndarray,  # (S, 4) [rad] starting postures
    q_rest: np.ndarray,  # (4,) [rad] the tie-break's reference posture
    lam_rest: float,  # [1/rad^2] weight of |q - q_rest|^2 in the comparison
    ws: np.ndarray,
    x: np.ndarray,
    J: np.ndarray,
    H: np.ndarray,
    g: np.ndarray,
    dq: np.ndarray,
    q_try: np.ndarray,  # (4,) scratch
    stats_try: np.ndarray,  # (3,) scratch
    q_out: np.ndarray,  # (4,) the best solve
    stats_out: np.ndarray,  # (3,) its stats (iterations summed over every start)
) -> None:
    """`thumb_gn` from each start; keeps the lowest (|e| / unit)^2 + lambda_o |n - m|^2 + lam_rest |q - q_rest|^2."""
    lam_o, inv = params[P_LAMBDA_O], params[P_INV_UNIT]
    best = math.inf
    iters = 0.0
    for s in range(starts.shape[0]):
        thumb_gn(R_fixed, t_fixed, axes, tip_local, q_min, q_max, params, target, m_dir, x_idx, starts[s],
                 ws, x, J, H, g, dq, q_try, stats_try)  # fmt: skip
        iters += stats_try[0]
        e, o = stats_try[1] * inv, stats_try[2]
        cost = e * e + lam_o * o * o
        for i in range(4):
            d = q_try[i] - q_rest[i]
            cost += lam_rest * d * d
        if cost < best:
            best = cost
            for i in range(4):
                q_out[i] = q_try[i]
            stats_out[1], stats_out[2] = stats_try[1], stats_try[2]
    stats_out[0] = iters
