"""The cloth solver's inner loops, compiled with numba (sequential Gauss-Seidel: each
constraint sees the corrections of the ones before it, which converges faster than the
vectorised Jacobi form and needs no colouring). Compiled once and cached next to this file.

All arrays are float64 / int64 and C-contiguous; ``p`` is updated in place.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def solve_distances(p: np.ndarray, w: np.ndarray, ii: np.ndarray, jj: np.ndarray,
                    rest: np.ndarray, k: np.ndarray) -> None:
    """Distance constraints |p_i - p_j| = rest, stiffness k per sweep."""
    for c in range(ii.shape[0]):
        i = ii[c]
        j = jj[c]
        wi = w[i]
        wj = w[j]
        ws = wi + wj
        if ws == 0.0:
            continue
        dx = p[i, 0] - p[j, 0]
        dy = p[i, 1] - p[j, 1]
        dz = p[i, 2] - p[j, 2]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        if length < 1e-12:
            continue
        s = k[c] * (length - rest[c]) / (ws * length)
        p[i, 0] -= wi * s * dx
        p[i, 1] -= wi * s * dy
        p[i, 2] -= wi * s * dz
        p[j, 0] += wj * s * dx
        p[j, 1] += wj * s * dy
        p[j, 2] += wj * s * dz


@njit(cache=True, inline="always")
def _normal(p: np.ndarray, ia: int, ib: int, ic: int) -> tuple:
    """Edge vectors e0 = b - a, e1 = c - a and the (unnormalised) normal e0 x e1, as scalars
    (small arrays inside a compiled loop would be allocated on the heap every time)."""
    e0x = p[ib, 0] - p[ia, 0]
    e0y = p[ib, 1] - p[ia, 1]
    e0z = p[ib, 2] - p[ia, 2]
    e1x = p[ic, 0] - p[ia, 0]
    e1y = p[ic, 1] - p[ia, 1]
    e1z = p[ic, 2] - p[ia, 2]
    nx = e0y * e1z - e0z * e1y
    ny = e0z * e1x - e0x * e1z
    nz = e0x * e1y - e0y * e1x
    return e0x, e0y, e0z, e1x, e1y, e1z, nx, ny, nz


@njit(cache=True)
def triangle_sides(x: np.ndarray, tris: np.ndarray, ver: np.ndarray, tri: np.ndarray
                   ) -> np.ndarray:
    """+1 / -1: the side of each candidate's triangle its vertex lies on (normal direction)."""
    out = np.empty(ver.shape[0])
    for c in range(ver.shape[0]):
        ia = tris[tri[c], 0]
        _, _, _, _, _, _, nx, ny, nz = _normal(x, ia, tris[tri[c], 1], tris[tri[c], 2])
        v = ver[c]
        s = nx * (x[v, 0] - x[ia, 0]) + ny * (x[v, 1] - x[ia, 1]) + nz * (x[v, 2] - x[ia, 2])
        out[c] = 1.0 if s >= 0.0 else -1.0
    return out


@njit(cache=True)
def solve_self_collisions(p: np.ndarray, w: np.ndarray, tris: np.ndarray, ver: np.ndarray,
                          tri: np.ndarray, side: np.ndarray, thickness: float,
                          contact: np.ndarray, normals: np.ndarray, barys: np.ndarray,
                          averaged: bool) -> int:
    """Vertex-triangle constraints: a vertex over its triangle stays ``thickness`` away on the
    side it started the substep on. A triangle whose vertices cannot move (lying on the
    table) has nothing under it, so its neighbour goes on top. No point moves further than
    the penetration (a barely-weighted triangle corner would otherwise jump).

    ``averaged``: every point moves by the mean of the corrections its contacts ask for
    (Jacobi with constraint averaging, as in Macklin et al. 2014, "Unified Particle Physics
    for Real-Time Applications") instead of each correction in turn (Gauss-Seidel). In turn,
    a vertex pressed between the layers above and below it (6-16 contacts pushing opposite
    ways, in a heap of folded fabric) is thrown back and forth by the whole sum, 5-11 mm a
    pass, and the heap gains energy until it explodes. Writes which candidates were in
    contact, their normals (oriented towards the vertex's side) and barycentric coordinates;
    returns the count."""
    active = 0
    n = p.shape[0] if averaged else 0
    dp = np.zeros((n, 3))
    count = np.zeros(n)
    for c in range(ver.shape[0]):
        contact[c] = False
        v = ver[c]
        ia = tris[tri[c], 0]
        ib = tris[tri[c], 1]
        ic = tris[tri[c], 2]
        e0x, e0y, e0z, e1x, e1y, e1z, nx, ny, nz = _normal(p, ia, ib, ic)
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-12:
            continue
        nx /= nn
        ny /= nn
        nz /= nn
        qx = p[v, 0] - p[ia, 0]
        qy = p[v, 1] - p[ia, 1]
        qz = p[v, 2] - p[ia, 2]
        d00 = e0x * e0x + e0y * e0y + e0z * e0z
        d01 = e0x * e1x + e0y * e1y + e0z * e1z
        d11 = e1x * e1x + e1y * e1y + e1z * e1z
        d20 = qx * e0x + qy * e0y + qz * e0z
        d21 = qx * e1x + qy * e1y + qz * e1z
        den = d00 * d11 - d01 * d01
        if abs(den) < 1e-18:
            continue
        b1 = (d11 * d20 - d01 * d21) / den
        b2 = (d00 * d21 - d01 * d20) / den
        b0 = 1.0 - b1 - b2
        if b0 < -0.02 or b1 < -0.02 or b2 < -0.02:
            continue
        s = side[c]
        height = nx * qx + ny * qy + nz * qz
        dist = s * height
        if dist >= thickness or dist <= -2.0 * thickness - 0.02:
            continue
        wv = w[v]
        wa = w[ia]
        wb = w[ib]
        wc = w[ic]
        if wa == 0.0 and wb == 0.0 and wc == 0.0 and wv > 0.0:
            s = 1.0 if nz >= 0.0 else -1.0
            dist = s * height
            if dist >= thickness:
                continue
        cval = dist - thickness
        denom = wv + b0 * b0 * wa + b1 * b1 * wb + b2 * b2 * wc
        if denom <= 0.0:
            continue
        lam = cval / denom
        reach = max(wv, wa * abs(b0), wb * abs(b1), wc * abs(b2))
        lam = max(lam, cval / max(reach, 1e-12))
        f = s * lam
        fx = f * nx
        fy = f * ny
        fz = f * nz
        if averaged:
            _add(dp, count, v, -wv, fx, fy, fz)
            _add(dp, count, ia, wa * b0, fx, fy, fz)
            _add(dp, count, ib, wb * b1, fx, fy, fz)
            _add(dp, count, ic, wc * b2, fx, fy, fz)
        else:
            _move(p, v, -wv, fx, fy, fz)
            _move(p, ia, wa * b0, fx, fy, fz)
            _move(p, ib, wb * b1, fx, fy, fz)
            _move(p, ic, wc * b2, fx, fy, fz)
        contact[c] = True
        normals[c, 0] = s * nx
        normals[c, 1] = s * ny
        normals[c, 2] = s * nz
        barys[c, 0] = b0
        barys[c, 1] = b1
        barys[c, 2] = b2
        active += 1
    for i in range(n):
        if count[i] > 0.0:
            _move(p, i, 1.0 / count[i], dp[i, 0], dp[i, 1], dp[i, 2])
    return active


@njit(cache=True, inline="always")
def _move(p: np.ndarray, i: int, k: float, fx: float, fy: float, fz: float) -> None:
    p[i, 0] += k * fx
    p[i, 1] += k * fy
    p[i, 2] += k * fz


@njit(cache=True, inline="always")
def _add(dp: np.ndarray, count: np.ndarray, i: int, k: float, fx: float, fy: float,
         fz: float) -> None:
    if k != 0.0:
        _move(dp, i, k, fx, fy, fz)
        count[i] += 1.0


@njit(cache=True, inline="always")
def _contact_points(w: np.ndarray, tris: np.ndarray, ver: np.ndarray, tri: np.ndarray,
                    barys: np.ndarray, c: int) -> tuple:
    """Contact ``c``'s vertex, its triangle's corners, their barycentric weights and the
    inverse-mass denominator ``w_v + sum b_i^2 w_i`` of an impulse along the contact."""
    vi = ver[c]
    t0 = tris[tri[c], 0]
    t1 = tris[tri[c], 1]
    t2 = tris[tri[c], 2]
    b0 = barys[c, 0]
    b1 = barys[c, 1]
    b2 = barys[c, 2]
    den = w[vi] + b0 * b0 * w[t0] + b1 * b1 * w[t1] + b2 * b2 * w[t2]
    return vi, t0, t1, t2, b0, b1, b2, den


@njit(cache=True)
def no_contact_bounce(v: np.ndarray, v_pre: np.ndarray, w: np.ndarray, tris: np.ndarray,
                      ver: np.ndarray, tri: np.ndarray, contact: np.ndarray,
                      normals: np.ndarray, barys: np.ndarray) -> None:
    """Zero restitution for self-contacts: a pair may leave the solve separating no faster
    than it separated before it (``v_pre``, the predicted velocity): what pushing the pair
    apart added is taken back, shared by inverse mass (momentum is kept); the restitution
    step of Mueller et al. 2020, "Detailed Rigid Body Simulation with Extended Position Based
    Dynamics", with e = 0."""
    for c in range(ver.shape[0]):
        if not contact[c]:
            continue
        vi, t0, t1, t2, b0, b1, b2, den = _contact_points(w, tris, ver, tri, barys, c)
        if den <= 0.0:
            continue
        post = 0.0
        pre = 0.0
        for k in range(3):
            post += (v[vi, k] - b0 * v[t0, k] - b1 * v[t1, k] - b2 * v[t2, k]) * normals[c, k]
            pre += (v_pre[vi, k] - b0 * v_pre[t0, k] - b1 * v_pre[t1, k]
                    - b2 * v_pre[t2, k]) * normals[c, k]
        excess = post - max(pre, 0.0)
        if excess <= 0.0:
            continue
        g = excess / den
        nx = normals[c, 0] * g
        ny = normals[c, 1] * g
        nz = normals[c, 2] * g
        _move(v, vi, -w[vi], nx, ny, nz)
        _move(v, t0, w[t0] * b0, nx, ny, nz)
        _move(v, t1, w[t1] * b1, nx, ny, nz)
        _move(v, t2, w[t2] * b2, nx, ny, nz)


@njit(cache=True)
def self_friction(v: np.ndarray, w: np.ndarray, tris: np.ndarray, ver: np.ndarray,
                  tri: np.ndarray, contact: np.ndarray, normals: np.ndarray,
                  barys: np.ndarray, friction: float) -> None:
    """Remove ``friction`` of the relative tangential velocity of each contact (the vertex's
    share by inverse mass)."""
    for c in range(ver.shape[0]):
        if not contact[c]:
            continue
        vi, t0, t1, t2, b0, b1, b2, den = _contact_points(w, tris, ver, tri, barys, c)
        if den <= 0.0:
            continue
        rx = v[vi, 0] - (b0 * v[t0, 0] + b1 * v[t1, 0] + b2 * v[t2, 0])
        ry = v[vi, 1] - (b0 * v[t0, 1] + b1 * v[t1, 1] + b2 * v[t2, 1])
        rz = v[vi, 2] - (b0 * v[t0, 2] + b1 * v[t1, 2] + b2 * v[t2, 2])
        rn = rx * normals[c, 0] + ry * normals[c, 1] + rz * normals[c, 2]
        g = friction * w[vi] / den
        v[vi, 0] -= g * (rx - rn * normals[c, 0])
        v[vi, 1] -= g * (ry - rn * normals[c, 1])
        v[vi, 2] -= g * (rz - rn * normals[c, 2])


@njit(cache=True)
def solve_table(p: np.ndarray, x: np.ndarray, w: np.ndarray, predicted_z: np.ndarray,
                radius: float, friction: float, touching: np.ndarray) -> None:
    """``z >= radius``; Coulomb friction on the tangential displacement of touching vertices,
    the normal impulse being the penetration of the prediction (Macklin et al. 2014)."""
    for i in range(p.shape[0]):
        if p[i, 2] < radius:
            p[i, 2] = radius
        touching[i] = p[i, 2] <= radius + 1e-6 and w[i] > 0.0
        if not touching[i]:
            continue
        depth = max(radius - predicted_z[i], 0.0)
        sx = p[i, 0] - x[i, 0]
        sy = p[i, 1] - x[i, 1]
        dist = np.sqrt(sx * sx + sy * sy)
        limit = friction * depth
        keep = 1.0 - limit / dist if dist > limit else 0.0
        p[i, 0] = x[i, 0] + sx * keep
        p[i, 1] = x[i, 1] + sy * keep
