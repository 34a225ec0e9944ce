"""Compiled per-frame steps of Stage III (numba, cached on disk): forward kinematics and
the fitting energy's normal equations, and the identity, placement and bookkeeping steps
between them, each one loop over people and joints.

They replace numpy expressions whose cost on 1–10 people was the interpreter's, not the
arithmetic's (about a hundred small array operations per evaluation). The maths is the one
the calling modules document (``kinematics``, ``fitting``, ``identity``, ``floor``,
``roots``, ``one_euro``, ``tracker``); ``tests/tracking/test_kernels.py`` checks each step
against the numpy it replaced, the callers' tests against finite differences and known poses.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_FAST = {"reassoc", "contract", "nsz"}
_MAX = float(np.finfo(np.float64).max)


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _fk_one(
    angles: np.ndarray,
    offsets: np.ndarray,
    parents: np.ndarray,
    local: np.ndarray,
    world: np.ndarray,
    rel: np.ndarray,
    axes: np.ndarray,
) -> None:
    """One person: angles (J, 3) [x, y, z], offsets (J, 3), parents (J,) (parent < child) →
    fills local, world (J, 3, 3), rel (J, 3) (root-relative, unscaled), axes (J, 3, 3)
    (world axis of each joint's x, y, z angle)."""
    nj = angles.shape[0]
    for j in range(nj):
        x, y, z = angles[j, 0], angles[j, 1], angles[j, 2]
        cx, sx, cy, sy, cz, sz = math.cos(x), math.sin(x), math.cos(y), math.sin(y), \
            math.cos(z), math.sin(z)  # fmt: skip
        m = local[j]
        # R = Rz(z) @ Rx(x) @ Ry(y)
        m[0, 0] = cz * cy - sz * sx * sy
        m[0, 1] = -sz * cx
        m[0, 2] = cz * sy + sz * sx * cy
        m[1, 0] = sz * cy + cz * sx * sy
        m[1, 1] = cz * cx
        m[1, 2] = sz * sy - cz * sx * cy
        m[2, 0] = -cx * sy
        m[2, 1] = sx
        m[2, 2] = cx * cy
        par = parents[j]
        if par < 0:
            g = np.eye(3)
            for a in range(3):
                rel[j, a] = 0.0
        else:
            g = world[par]
            for a in range(3):
                rel[j, a] = rel[par, a] + g[a, 0] * offsets[j, 0] + g[a, 1] * offsets[j, 1] \
                    + g[a, 2] * offsets[j, 2]  # fmt: skip
        for a in range(3):
            for b in range(3):
                world[j, a, b] = g[a, 0] * m[0, b] + g[a, 1] * m[1, b] + g[a, 2] * m[2, b]
            # z: column z of the parent frame; x: G_p Rz e_x; y: G_p Rz Rx e_y.
            axes[j, 2, a] = g[a, 2]
            axes[j, 0, a] = g[a, 0] * cz + g[a, 1] * sz
            axes[j, 1, a] = -g[a, 0] * sz * cx + g[a, 1] * cz * cx + g[a, 2] * sx


@nb.njit(cache=True, nogil=True)
def forward_kinematics(
    angles: np.ndarray, offsets: np.ndarray, parents: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """angles (P, J, 3), offsets (P, J, 3), parents (J,) → local, world (P, J, 3, 3), rel
    (P, J, 3) root-relative unscaled positions, axes (P, J, 3, 3)."""
    p, nj = angles.shape[0], angles.shape[1]
    local = np.empty((p, nj, 3, 3))
    world = np.empty((p, nj, 3, 3))
    rel = np.empty((p, nj, 3))
    axes = np.empty((p, nj, 3, 3))
    for i in range(p):
        _fk_one(angles[i], offsets[i], parents, local[i], world[i], rel[i], axes[i])
    return local, world, rel, axes


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _data_one(
    theta: np.ndarray,
    angles: np.ndarray,
    offsets: np.ndarray,
    parents: np.ndarray,
    h: float,
    target_3d: np.ndarray,
    s3: np.ndarray,
    target_2d: np.ndarray,
    s2: np.ndarray,
    camera: np.ndarray,
    joint_dofs: np.ndarray,
    dof_joint: np.ndarray,
    dof_axis: np.ndarray,
    normal: bool,
    hi: np.ndarray,
    gi: np.ndarray,
) -> tuple[float, float]:
    """One person's E3D and E2D (``data_terms``); if ``normal``, adds JᵀJ into hi (D, D)
    and Jᵀr into gi (D,) (zeroed by the caller)."""
    nj = angles.shape[0]
    m = joint_dofs.shape[1] + 3
    fx, fy, cx, cy = camera[0], camera[1], camera[2], camera[3]
    local = np.empty((nj, 3, 3))
    world = np.empty((nj, 3, 3))
    rel = np.empty((nj, 3))
    axes = np.empty((nj, 3, 3))
    r = np.empty(5)
    dofs = np.empty(m, np.int64)
    vals = np.zeros((5, m))
    _fk_one(angles, offsets, parents, local, world, rel, axes)
    e3d = 0.0
    e2d = 0.0
    for j in range(nj):
        for a in range(3):
            r[a] = (rel[j, a] - target_3d[j, a]) * s3[j]
        px = theta[0] + h * rel[j, 0]
        py = theta[1] + h * rel[j, 1]
        z = max(theta[2] + h * rel[j, 2], 1e-3)
        xz, yz = px / z, py / z
        r[3] = (fx * xz + cx - target_2d[j, 0]) * s2[j]
        r[4] = (fy * yz + cy - target_2d[j, 1]) * s2[j]
        e3d += r[0] ** 2 + r[1] ** 2 + r[2] ** 2
        e2d += r[3] ** 2 + r[4] ** 2
        if not normal:
            continue
        fu, fv = fx / z * s2[j], fy / z * s2[j]
        # The root translation moves the placed joint directly: ∂u/∂t = fx/z (1, 0, −x/z).
        n = 3
        for a in range(3):
            dofs[a] = a
            for c in range(5):
                vals[c, a] = 0.0
        vals[3, 0], vals[3, 2] = fu, -fu * xz
        vals[4, 1], vals[4, 2] = fv, -fv * yz
        for u in range(joint_dofs.shape[1]):
            d = joint_dofs[j, u]
            if d < 0:
                break
            k, a = dof_joint[d], dof_axis[d]
            w0, w1, w2 = axes[k, a, 0], axes[k, a, 1], axes[k, a, 2]
            d0, d1, d2 = rel[j, 0] - rel[k, 0], rel[j, 1] - rel[k, 1], rel[j, 2] - rel[k, 2]
            j0, j1, j2 = w1 * d2 - w2 * d1, w2 * d0 - w0 * d2, w0 * d1 - w1 * d0
            dofs[n] = d
            vals[0, n] = j0 * s3[j]
            vals[1, n] = j1 * s3[j]
            vals[2, n] = j2 * s3[j]
            vals[3, n] = fu * h * (j0 - xz * j2)
            vals[4, n] = fv * h * (j1 - yz * j2)
            n += 1
        # JᵀJ's upper triangle (the DOFs of a joint are listed in increasing order);
        # mirrored below, once.
        for u in range(n):
            du = dofs[u]
            v0, v1, v2, v3, v4 = vals[0, u], vals[1, u], vals[2, u], vals[3, u], vals[4, u]
            gi[du] += v0 * r[0] + v1 * r[1] + v2 * r[2] + v3 * r[3] + v4 * r[4]
            for v in range(u, n):
                hi[du, dofs[v]] += v0 * vals[0, v] + v1 * vals[1, v] + v2 * vals[2, v] \
                    + v3 * vals[3, v] + v4 * vals[4, v]  # fmt: skip
    if normal:
        nd = hi.shape[0]
        for a in range(nd):
            for b in range(a + 1, nd):
                hi[b, a] = hi[a, b]
    return e3d, e2d


@nb.njit(cache=True, nogil=True)
def data_terms(
    theta: np.ndarray,
    angles: np.ndarray,
    offsets: np.ndarray,
    parents: np.ndarray,
    scale: np.ndarray,
    target_3d: np.ndarray,
    s3: np.ndarray,
    target_2d: np.ndarray,
    s2: np.ndarray,
    camera: np.ndarray,
    joint_dofs: np.ndarray,
    dof_joint: np.ndarray,
    dof_axis: np.ndarray,
    normal: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """E3D and E2D of P people and, if ``normal``, their Gauss-Newton blocks.

    theta (P, D); angles (P, J, 3) its Euler angles; offsets (P, J, 3); scale (P,);
    target_3d (P, J, 3) with s3 (P, J) √weights; target_2d (P, J, 2) with s2 (P, J);
    camera (4,) fx, fy, cx, cy; joint_dofs (J, M): per joint the rotation DOFs that move it
    (padded with −1), dof_joint / dof_axis (D,): each DOF's joint and Euler axis. Returns e3d
    (P,), e2d (P,), JᵀJ (P, D, D) and Jᵀr (P, D) (zeros when not ``normal``). Residuals per
    joint: the 3D x, y, z of the unscaled root-relative skeleton and the image u, v of the
    placed one (t + h·rel); JᵀJ is summed joint by joint over the DOFs that move the joint
    (the Jacobian is sparse: a joint depends on its ancestors' angles and the translation)."""
    p, nd = theta.shape
    e3d = np.zeros(p)
    e2d = np.zeros(p)
    hh = np.zeros((p, nd, nd))
    gg = np.zeros((p, nd))
    for i in range(p):
        e3d[i], e2d[i] = _data_one(
            theta[i], angles[i], offsets[i], parents, scale[i], target_3d[i], s3[i],
            target_2d[i], s2[i], camera, joint_dofs, dof_joint, dof_axis, normal, hh[i], gg[i],
        )  # fmt: skip
    return e3d, e2d, hh, gg


@nb.njit(cache=True, nogil=True)
def _regular_one(
    theta: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    prev: np.ndarray,
    prev2: np.ndarray,
    has_prev: bool,
    has_prev2: bool,
    tz: int,
    weights: np.ndarray,
    normal: bool,
    hi: np.ndarray,
    gi: np.ndarray,
) -> tuple[float, float, float]:
    """One person's Elim, Etemp, Edepth (weighted; weights = wlim, wtemp, wdepth) and, if
    ``normal``, their (diagonal) Gauss-Newton terms added into hi and gi."""
    wlim, wtemp, wdepth = weights[0], weights[1], weights[2]
    nd = theta.shape[0]
    elim = etemp = 0.0
    for d in range(nd):
        over = theta[d] - min(max(theta[d], lower[d]), upper[d])
        if has_prev2:
            vel = theta[d] - 2.0 * prev[d] + prev2[d]
        elif has_prev:
            vel = theta[d] - prev[d]
        else:
            vel = 0.0
        elim += over * over
        etemp += vel * vel
        if normal:
            hi[d, d] += wlim * (over != 0.0) + wtemp * (has_prev or has_prev2)
            gi[d] += wlim * over + wtemp * vel
    dz = theta[tz] - prev[tz] if has_prev else 0.0
    if normal:
        hi[tz, tz] += wdepth * has_prev
        gi[tz] += wdepth * dz
    return wlim * elim, wtemp * etemp, wdepth * dz * dz


@nb.njit(cache=True, nogil=True)
def regular_terms(
    theta: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    prev: np.ndarray,
    prev2: np.ndarray,
    has_prev: np.ndarray,
    has_prev2: np.ndarray,
    tz: int,
    weights: np.ndarray,
    normal: bool,
    hh: np.ndarray,
    gg: np.ndarray,
) -> np.ndarray:
    """Elim, Etemp, Edepth of P people (P, 3) (the limits lower/upper (D,), ±inf where
    unlimited; the previous poses prev, prev2 (P, D)); if ``normal``, their Gauss-Newton
    terms are added into hh (P, D, D) and gg (P, D)."""
    p = theta.shape[0]
    out = np.zeros((p, 3))
    for i in range(p):
        out[i, 0], out[i, 1], out[i, 2] = _regular_one(
            theta[i], lower, upper, prev[i], prev2[i], has_prev[i], has_prev2[i], tz, weights,
            normal, hh[i], gg[i],
        )  # fmt: skip
    return out


@nb.njit(cache=True, nogil=True)
def _angles_one(theta: np.ndarray, dof_joint: np.ndarray, dof_axis: np.ndarray,
                rotation: np.ndarray, nj: int) -> np.ndarray:  # fmt: skip
    out = np.zeros((nj, 3))
    for d in range(theta.shape[0]):
        if rotation[d]:
            out[dof_joint[d], dof_axis[d]] = theta[d]
    return out


@nb.njit(cache=True, nogil=True)
def lm_fit(
    theta0: np.ndarray,
    offsets: np.ndarray,
    parents: np.ndarray,
    scale: np.ndarray,
    target_3d: np.ndarray,
    s3: np.ndarray,
    target_2d: np.ndarray,
    s2: np.ndarray,
    camera: np.ndarray,
    joint_dofs: np.ndarray,
    dof_joint: np.ndarray,
    dof_axis: np.ndarray,
    rotation: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    prev: np.ndarray,
    prev2: np.ndarray,
    has_prev: np.ndarray,
    has_prev2: np.ndarray,
    tz: int,
    weights: np.ndarray,
    free: np.ndarray,
    max_iter: int,
    tol: float,
    lam0: float,
    damping_floor: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg–Marquardt for P people, each on its own (``fitting.fit``'s "lm" method):
    damped Gauss-Newton steps over the ``free`` DOFs, a step kept when it lowers the energy
    (λ × 0.3, else λ × 10), a person done when its relative decrease falls below ``tol`` or
    λ > 1e6; the last iteration forms no normal equations. Returns θ (P, D), the weighted
    terms (P, 5) e3d, e2d, elim, etemp, edepth, the last normal equations' half-gradient
    (P, D), and the iterations each person ran (P,)."""
    p, nd = theta0.shape
    nj = offsets.shape[1]
    theta = theta0.copy()
    terms = np.zeros((p, 5))
    grads = np.zeros((p, nd))
    iters = np.zeros(p, np.int64)
    h = np.zeros((nd, nd))
    g = np.zeros(nd)
    hc = np.zeros((nd, nd))
    gc = np.zeros(nd)
    lam1 = np.zeros(1)
    act = np.ones(1, np.bool_)
    for i in range(p):
        th = theta[i]
        h[:] = 0.0
        g[:] = 0.0
        e3, e2 = _data_one(th, _angles_one(th, dof_joint, dof_axis, rotation, nj), offsets[i],
                           parents, scale[i], target_3d[i], s3[i], target_2d[i], s2[i], camera,
                           joint_dofs, dof_joint, dof_axis, True, h, g)  # fmt: skip
        el, et, ed = _regular_one(th, lower, upper, prev[i], prev2[i], has_prev[i],
                                  has_prev2[i], tz, weights, True, h, g)  # fmt: skip
        total = e3 + e2 + el + et + ed
        terms[i, 0], terms[i, 1], terms[i, 2], terms[i, 3], terms[i, 4] = e3, e2, el, et, ed
        lam = lam0
        for it in range(1, max_iter + 1):
            iters[i] = it
            lam1[0] = lam
            step = damped_steps(h.reshape(1, nd, nd), g.reshape(1, nd), lam1, damping_floor,
                                free, act)[0]  # fmt: skip
            cand = th + step
            last = it == max_iter
            hc[:] = 0.0
            gc[:] = 0.0
            c3, c2 = _data_one(cand, _angles_one(cand, dof_joint, dof_axis, rotation, nj),
                               offsets[i], parents, scale[i], target_3d[i], s3[i],
                               target_2d[i], s2[i], camera, joint_dofs, dof_joint, dof_axis,
                               not last, hc, gc)  # fmt: skip
            cl, ct, cd = _regular_one(cand, lower, upper, prev[i], prev2[i], has_prev[i],
                                      has_prev2[i], tz, weights, not last, hc, gc)  # fmt: skip
            ctotal = c3 + c2 + cl + ct + cd
            accept = ctotal < total
            rel_dec = (total - ctotal) / max(total, 1e-30) if accept else 0.0
            if accept:
                th[:] = cand
                total = ctotal
                terms[i, 0], terms[i, 1], terms[i, 2], terms[i, 3], terms[i, 4] = \
                    c3, c2, cl, ct, cd  # fmt: skip
                if not last:
                    h[:] = hc
                    g[:] = gc
                lam = max(lam * 0.3, 1e-7)
            else:
                lam = lam * 10.0
            if (accept and rel_dec < tol) or lam > 1e6:
                break
        grads[i] = g
    return theta, terms, grads, iters


@nb.njit(cache=True, nogil=True)
def damped_steps(
    h: np.ndarray,
    g: np.ndarray,
    lam: np.ndarray,
    damping_floor: float,
    free: np.ndarray,
    active: np.ndarray,
) -> np.ndarray:
    """Levenberg–Marquardt steps of P people: solve (H + λ·diag(max(H_dd, floor·mean H_dd)))
    δ = −g over the ``free`` DOFs (D,) bool (the others stay 0), for ``active`` (P,) people.
    h (P, D, D), g (P, D), lam (P,) → δ (P, D)."""
    p, nd = g.shape
    idx = np.flatnonzero(free)
    k = idx.size
    out = np.zeros((p, nd))
    a = np.empty((k, k))
    b = np.empty(k)
    for i in range(p):
        if not active[i]:
            continue
        mean = 0.0
        for d in range(nd):
            mean += h[i, d, d]
        mean /= nd
        for u in range(k):
            for v in range(k):
                a[u, v] = h[i, idx[u], idx[v]]
            dd = max(h[i, idx[u], idx[u]], damping_floor * mean)
            a[u, u] += lam[i] * dd + 1e-12
            b[u] = -g[i, idx[u]]
        _cholesky_solve(a, b)
        for u in range(k):
            out[i, idx[u]] = b[u]
    return out


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _cholesky_solve(a: np.ndarray, b: np.ndarray) -> None:
    """Solve a x = b in place for a symmetric positive definite a (K, K): a becomes its
    Cholesky factor L (lower), b becomes x."""
    k = a.shape[0]
    for j in range(k):
        s = a[j, j]
        for q in range(j):
            s -= a[j, q] * a[j, q]
        d = math.sqrt(max(s, 1e-300))
        a[j, j] = d
        for i in range(j + 1, k):
            s = a[i, j]
            for q in range(j):
                s -= a[i, q] * a[j, q]
            a[i, j] = s / d
    for i in range(k):  # L y = b
        s = b[i]
        for q in range(i):
            s -= a[i, q] * b[q]
        b[i] = s / a[i, i]
    for i in range(k - 1, -1, -1):  # Lᵀ x = y
        s = b[i]
        for q in range(i + 1, k):
            s -= a[q, i] * b[q]
        b[i] = s / a[i, i]


# --------------------------------------------------------------------------- appearance

_HSV_SHIFT = 12


def _hsv_tables() -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's 8-bit BGR → HSV division tables (``color_hsv``): saturation 255 / v and hue
    180 / (6 · diff), in fixed point (12 bits), rounded as ``saturate_cast<int>``."""
    i = np.arange(256, dtype=np.float64)
    with np.errstate(divide="ignore"):
        sdiv = np.where(i > 0, np.round((255 << _HSV_SHIFT) / i), 0)
        hdiv = np.where(i > 0, np.round((180 << _HSV_SHIFT) / (6.0 * i)), 0)
    return sdiv.astype(np.int64), hdiv.astype(np.int64)


SDIV, HDIV = _hsv_tables()


@nb.njit(cache=True, nogil=True)
def sample_grids(
    boxes: np.ndarray, width: int, height: int, max_pixels: int
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (P, 4) int x0, y0, x1, y1 clipped to a width × height frame (one under 2 px
    wide or tall: all 0, no pixels), and the step (P,) of the regular grid that samples each
    to about max_pixels pixels (1: every pixel), for ``hs_counts``."""
    p = boxes.shape[0]
    out = np.zeros((p, 4), np.int64)
    steps = np.ones(p, np.int64)
    for i in range(p):
        x0, x1 = min(max(boxes[i, 0], 0), width), min(max(boxes[i, 2], 0), width)
        y0, y1 = min(max(boxes[i, 1], 0), height), min(max(boxes[i, 3], 0), height)
        bw, bh = x1 - x0, y1 - y0
        if bw >= 2 and bh >= 2:
            out[i, 0], out[i, 1], out[i, 2], out[i, 3] = x0, y0, x1, y1
        steps[i] = max(1, math.ceil(math.sqrt(max(bw * bh, 0) / max_pixels)))
    return out, steps


@nb.njit(cache=True, nogil=True)
def hs_counts(
    frame: np.ndarray,
    boxes: np.ndarray,
    steps: np.ndarray,
    bins_h: int,
    bins_s: int,
    sdiv: np.ndarray,
    hdiv: np.ndarray,
) -> np.ndarray:
    """Hue/saturation counts (P, bins_h, bins_s) of the pixels of each box (P, 4) int x0, y0,
    x1, y1 of a BGR uint8 frame (H, W, 3), every steps[p]-th row and column; hue and
    saturation exactly as ``cv2.cvtColor(…, COLOR_BGR2HSV)`` (hue 0–179, saturation 0–255),
    binned as ``cv2.calcHist`` with ranges [0, 180) × [0, 256)."""
    p = boxes.shape[0]
    out = np.zeros((p, bins_h, bins_s))
    half = 1 << (_HSV_SHIFT - 1)
    for k in range(p):
        x0, y0, x1, y1, st = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3], steps[k]
        for y in range(y0, y1, st):
            for x in range(x0, x1, st):
                b = np.int64(frame[y, x, 0])
                g = np.int64(frame[y, x, 1])
                r = np.int64(frame[y, x, 2])
                v = max(b, max(g, r))
                diff = v - min(b, min(g, r))
                s = (diff * sdiv[v] + half) >> _HSV_SHIFT
                if v == r:
                    h = g - b
                elif v == g:
                    h = b - r + 2 * diff
                else:
                    h = r - g + 4 * diff
                h = (h * hdiv[diff] + half) >> _HSV_SHIFT
                if h < 0:
                    h += 180
                out[k, (h * bins_h) // 180, (s * bins_s) // 256] += 1.0
    return out


@nb.njit(cache=True, nogil=True)
def zxy_quaternions(angles: np.ndarray) -> np.ndarray:
    """Euler angles (N, 3) [x, y, z] radians → unit quaternions (N, 4) x, y, z, w of
    q_z(z) ⊗ q_x(x) ⊗ q_y(y) (the rotation Rz @ Rx @ Ry), with w ≥ 0."""
    n = angles.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        cx, sx = math.cos(0.5 * angles[i, 0]), math.sin(0.5 * angles[i, 0])
        cy, sy = math.cos(0.5 * angles[i, 1]), math.sin(0.5 * angles[i, 1])
        cz, sz = math.cos(0.5 * angles[i, 2]), math.sin(0.5 * angles[i, 2])
        x = cz * sx * cy - sz * cx * sy
        y = cz * cx * sy + sz * sx * cy
        z = cz * sx * sy + sz * cx * cy
        w = cz * cx * cy - sz * sx * sy
        sign = -1.0 if w < 0 else 1.0
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = sign * x, sign * y, sign * z, sign * w
    return out


# --------------------------------------------------------------------------- 1€ filter


@nb.njit(cache=True, nogil=True)
def one_euro_step(
    x: np.ndarray,
    prev: np.ndarray,
    prev_dx: np.ndarray,
    dt: np.ndarray,
    min_cutoff: float,
    beta: float,
    d_cutoff: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One 1€ step (``one_euro``) of N filters of K values each: x, prev, prev_dx (N, K),
    dt (N,) seconds → filtered values and their low-passed speeds (N, K). A non-finite x
    holds the previous value (``one_euro.OneEuroBank``)."""
    n, k = x.shape
    out = np.empty((n, k))
    out_dx = np.empty((n, k))
    tau_d = 1.0 / (2.0 * math.pi * d_cutoff)
    for i in range(n):
        a_d = 1.0 / (1.0 + tau_d / dt[i])
        for j in range(k):
            v = x[i, j]
            if not math.isfinite(v):
                v = prev[i, j]
            dx = (v - prev[i, j]) / dt[i]
            dx = a_d * dx + (1.0 - a_d) * prev_dx[i, j]
            tau = 1.0 / (2.0 * math.pi * (min_cutoff + beta * abs(dx)))
            a = 1.0 / (1.0 + tau / dt[i])
            out[i, j] = a * v + (1.0 - a) * prev[i, j]
            out_dx[i, j] = dx
    return out, out_dx


@nb.njit(cache=True, nogil=True)
def one_euro_rows(
    rows: np.ndarray, x: np.ndarray, t: float, bank_x: np.ndarray, bank_dx: np.ndarray,
    bank_t: np.ndarray, bank_dt: np.ndarray, started: np.ndarray, min_cutoff: float,
    beta: float, d_cutoff: float,
) -> np.ndarray:  # fmt: skip
    """``OneEuroBank.step`` in place on the bank's state (N rows of K values: bank_x,
    bank_dx (N, K), bank_t, bank_dt (N,), started (N,) bool): rows (R,) take x (R, K) at t
    seconds. A row not started starts at x (0 where not finite); a started one runs one 1€
    step (``one_euro_step``) over t − its last time (its previous dt when that is not
    positive). Returns the filtered rows (R, K)."""
    r = rows.shape[0]
    out = np.empty(x.shape)
    for u in range(r):
        i = rows[u]
        if not started[i]:
            for j in range(x.shape[1]):
                v = x[u, j]
                out[u, j] = v if math.isfinite(v) else 0.0
            bank_x[i] = out[u]
            bank_dx[i] = 0.0
            bank_t[i] = t
            started[i] = True
            continue
        dt = t - bank_t[i]
        if not dt > 0:
            dt = bank_dt[i]
        new, new_dx = one_euro_step(x[u : u + 1], bank_x[i : i + 1], bank_dx[i : i + 1],
                                    np.full(1, dt), min_cutoff, beta, d_cutoff)  # fmt: skip
        out[u] = new[0]
        bank_x[i], bank_dx[i] = new[0], new_dx[0]
        bank_t[i], bank_dt[i] = t, dt
    return out


# --------------------------------------------------------------------------- floor roots


@nb.njit(cache=True, nogil=True)
def cv_predict(
    x: np.ndarray, cov: np.ndarray, dt: np.ndarray, accel_sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity prediction (``roots.predict``) of P states (P, 4) x, z, vx, vz with
    covariances (P, 4, 4) over dt (P,) seconds, white-noise acceleration accel_sigma m/s²."""
    p = x.shape[0]
    xo = np.empty_like(x)
    co = np.empty_like(cov)
    a2 = accel_sigma * accel_sigma
    f = np.eye(4)
    q = np.zeros((4, 4))
    for i in range(p):
        t = dt[i]
        f[0, 2] = f[1, 3] = t
        for a in range(2):
            q[a, a] = a2 * t**4 / 4
            q[a, a + 2] = q[a + 2, a] = a2 * t**3 / 2
            q[a + 2, a + 2] = a2 * t**2
        xo[i] = f @ x[i]
        co[i] = f @ cov[i] @ f.T + q
    return xo, co


@nb.njit(cache=True, nogil=True)
def cv_correct(
    x: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    r: np.ndarray,
    skipped: np.ndarray,
    gate: float,
    max_outliers: int,
    manoeuvre_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kalman correction of P predicted states by floor measurements z (P, 2) with
    covariances r (P, 2, 2), gated as ``roots.correct`` documents; returns the states,
    covariances and which measurements were skipped (P,) bool."""
    p = x.shape[0]
    xo = x.copy()
    co = cov.copy()
    skip = np.zeros(p, np.bool_)
    for i in range(p):
        c = cov[i].copy()
        i0, i1 = z[i, 0] - x[i, 0], z[i, 1] - x[i, 1]
        s00, s01, s11 = c[0, 0] + r[i, 0, 0], c[0, 1] + r[i, 0, 1], c[1, 1] + r[i, 1, 1]
        s10 = c[1, 0] + r[i, 1, 0]
        det = s00 * s11 - s01 * s10
        d2 = (i0 * (s11 * i0 - s01 * i1) + i1 * (-s10 * i0 + s00 * i1)) / det
        outlier = d2 > gate * gate
        if outlier and skipped[i] < max_outliers:
            skip[i] = True
            continue
        if outlier:  # a manoeuvre: widen by the innovation, then take it
            jump = np.array([[i0 * i0, i0 * i1], [i1 * i0, i1 * i1]])
            c[0:2, 0:2] += jump
            c[2:4, 2:4] += jump / manoeuvre_s**2
            s00, s01 = c[0, 0] + r[i, 0, 0], c[0, 1] + r[i, 0, 1]
            s10, s11 = c[1, 0] + r[i, 1, 0], c[1, 1] + r[i, 1, 1]
            det = s00 * s11 - s01 * s10
        inv = np.array([[s11, -s01], [-s10, s00]]) / det
        k = np.ascontiguousarray(c[:, 0:2]) @ inv  # (4, 2)
        xo[i] = x[i] + k @ np.array([i0, i1])
        kh = np.zeros((4, 4))
        kh[:, 0:2] = k
        new = (np.eye(4) - kh) @ c
        co[i] = 0.5 * (new + new.T)
    return xo, co, skip


@nb.njit(cache=True, nogil=True)
def translation_lsq(
    rel: np.ndarray, du: np.ndarray, dv: np.ndarray, w: np.ndarray, fx: float, fy: float
) -> np.ndarray:
    """Weighted least-squares root translations (P, 3) of ``fitting.translation_from_2d``:
    rel (P, J, 3) the placed-to-be skeleton, du / dv (P, J) the 2D targets minus the
    principal point, w (P, J) weights; the rows fx (X + tx) = du (Z + tz) and
    fy (Y + ty) = dv (Z + tz) per joint, their 3 × 3 normal equations (+ 1e-9 I) solved."""
    p, nj = w.shape
    out = np.empty((p, 3))
    for i in range(p):
        a = np.eye(3) * 1e-9
        b = np.zeros(3)
        for j in range(nj):
            wt = w[i, j]
            u, v = du[i, j], dv[i, j]
            b1 = u * rel[i, j, 2] - fx * rel[i, j, 0]
            b2 = v * rel[i, j, 2] - fy * rel[i, j, 1]
            a[0, 0] += wt * fx * fx
            a[0, 2] -= wt * fx * u
            a[1, 1] += wt * fy * fy
            a[1, 2] -= wt * fy * v
            a[2, 2] += wt * (u * u + v * v)
            b[0] += wt * fx * b1
            b[1] += wt * fy * b2
            b[2] -= wt * (u * b1 + v * b2)
        a[2, 0], a[2, 1] = a[0, 2], a[1, 2]
        out[i] = np.linalg.solve(a, b)
    return out


# --------------------------------------------------------------------------- torso boxes


@nb.njit(cache=True, nogil=True)
def torso_box_pixels(
    points: np.ndarray, confidence: np.ndarray, torso: np.ndarray, fallback: np.ndarray,
    min_confidence: float, width: int, height: int,
) -> np.ndarray:  # fmt: skip
    """(P, 4) int torso boxes x0, y0, x1, y1 (``identity.torso_boxes``): points (P, J, 2)
    px and confidence (P, J), the torso joints (T,), fallback (P, 4) person boxes. With at
    least 3 confident finite torso joints, their box shrunk by 10 % horizontally; else the
    upper-middle part of the person box; NaN → 0, then clipped to the image and rounded
    (half to even)."""
    p, t = points.shape[0], torso.shape[0]
    out = np.empty((p, 4))
    for i in range(p):
        n = 0
        lx = ly = np.inf
        hx = hy = -np.inf
        for u in range(t):
            k = torso[u]
            x, y = points[i, k, 0], points[i, k, 1]
            if confidence[i, k] >= min_confidence and math.isfinite(x) and math.isfinite(y):
                n += 1
                lx, ly, hx, hy = min(lx, x), min(ly, y), max(hx, x), max(hy, y)
        if n >= 3:
            w = hx - lx
            out[i, 0], out[i, 1], out[i, 2], out[i, 3] = lx + 0.1 * w, ly, hx - 0.1 * w, hy
        else:
            x0, y0, x1, y1 = fallback[i, 0], fallback[i, 1], fallback[i, 2], fallback[i, 3]
            fw, fh = x1 - x0, y1 - y0
            out[i, 0], out[i, 1] = x0 + 0.25 * fw, y0 + 0.2 * fh
            out[i, 2], out[i, 3] = x1 - 0.25 * fw, y0 + 0.55 * fh
    box = np.empty((p, 4), np.int64)
    for i in range(p):
        for a in range(4):
            v = out[i, a]
            v = 0.0 if math.isnan(v) else v
            v = min(max(v, 0.0), float(width if a % 2 == 0 else height))
            box[i, a] = np.int64(np.rint(v))
    return box


# --------------------------------------------------------------------------- identity


@nb.njit(cache=True, nogil=True)
def pose_distances(
    x2: np.ndarray,
    cx: np.ndarray,
    y2: np.ndarray,
    cy: np.ndarray,
    scale: np.ndarray,
    x3: np.ndarray,
    y3: np.ndarray,
    min_confidence: float,
    big: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The 2D and 3D pose dissimilarities (N, M) of ``identity.pose_distances``: x2 (N, J, 2)
    px with confidences cx (N, J) against y2 (M, J, 2), cy (M, J), in units of scale (M,) px
    (``big`` where no joint is confident in both); x3 (N, J, 3) against y3 (M, J, 3)
    root-relative metres, the mean joint distance."""
    n, nj = cx.shape
    m = cy.shape[0]
    d2 = np.empty((n, m))
    d3 = np.empty((n, m))
    for a in range(n):
        for b in range(m):
            s2, c, s3 = 0.0, 0, 0.0
            for j in range(nj):
                if cx[a, j] >= min_confidence and cy[b, j] >= min_confidence:
                    s2 += math.sqrt((x2[a, j, 0] - y2[b, j, 0]) ** 2
                                    + (x2[a, j, 1] - y2[b, j, 1]) ** 2)  # fmt: skip
                    c += 1
                s3 += math.sqrt((x3[a, j, 0] - y3[b, j, 0]) ** 2 + (x3[a, j, 1] - y3[b, j, 1]) ** 2
                                + (x3[a, j, 2] - y3[b, j, 2]) ** 2)  # fmt: skip
            d2[a, b] = s2 / c / max(scale[b], 1.0) if c > 0 else big
            d3[a, b] = s3 / nj
    return d2, d3


# --------------------------------------------------------------------------- placement


@nb.njit(cache=True, nogil=True)
def planted_feet(
    positions: np.ndarray, foot_joints: np.ndarray, foot_heights: np.ndarray, up: np.ndarray,
    height: float,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``floor.planted_feet``: positions (P, J, 3) camera frame, the foot joints (F,) and
    their planted heights (F,), the floor's up (3,) and camera height → per person the foot
    lowest above its planted height (P,) int, and that height (P,) metres."""
    p = positions.shape[0]
    k = np.zeros(p, np.int64)
    best = np.empty(p)
    for i in range(p):
        best[i] = np.inf
        for f in range(foot_joints.shape[0]):
            q = positions[i, foot_joints[f]]
            above = q[0] * up[0] + q[1] * up[1] + q[2] * up[2] + height - foot_heights[f]
            if above < best[i]:  # the first of equals, as argmin
                best[i], k[i] = above, f
    return k, best


@nb.njit(cache=True, nogil=True)
def ring_add(
    points: np.ndarray, offsets: np.ndarray, people: np.ndarray, total: np.ndarray,
    outer: np.ndarray, count: int, feet: np.ndarray, heights: np.ndarray, ids: np.ndarray,
) -> None:  # fmt: skip
    """``FloorEstimator.add``'s ring buffer: feet (K, 3) with their heights (K,) and person
    ids (K,) go into points / offsets / people (M, ...) from position ``count`` on (the oldest
    first out, K ≤ M), and the held feet's running sum (3,) and sum of outer products (3, 3)
    follow, in place."""
    m = points.shape[0]
    for n in range(feet.shape[0]):
        at = (count + n) % m
        if count + n >= m:  # the oldest foot leaves the sums
            for a in range(3):
                total[a] -= points[at, a]
                for b in range(3):
                    outer[a, b] -= points[at, a] * points[at, b]
        for a in range(3):
            total[a] += feet[n, a]
            for b in range(3):
                outer[a, b] += feet[n, a] * feet[n, b]
            points[at, a] = feet[n, a]
        offsets[at], people[at] = heights[n], ids[n]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def feet_distances(
    positions: np.ndarray, feet: np.ndarray, foot_joints: np.ndarray, foot_heights: np.ndarray,
    use_plane: bool, up: np.ndarray, height: float, box_h: np.ndarray, foot_px: np.ndarray,
    log_size: np.ndarray, var_size: np.ndarray, fy: float, contact_sigma: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Each person's distance this frame (``Tracker._place``): positions (P, J, 3) from the
    fit; feet (P,) each one's planted foot, an index into foot_joints (F,) with planted
    heights foot_heights (F,); the floor's up (3,) and camera height; box heights box_h (P,)
    px and the planted foot's pixel noise foot_px (P,); the learnt log size factors (P,) and
    their variances. The size is a constant per person, refined by every floor measurement
    of its distance (a static Kalman filter); this frame's distance fuses that size (plus
    the fit's own jitter, 3 px of box height) with the distance at which the planted foot's
    ray meets the floor, by their variances. The foot's noise: its pixel noise × cot(angle
    below the horizon), plus contact_sigma over the camera height; the plane's own error is
    common to every frame and person (and to the sizes learnt from it), so it does not weigh
    here. A foot whose floor distance is off the fit's by a factor 2 or more
    (|log| ≥ 0.7) is not taken. use_plane False: no floor, the size alone. Returns per
    person the log factor on the fit's distance, its sd, the log size factor and its variance
    after this frame, and the log ratio of the planted foot's floor distance to its fitted
    distance (NaN: no floor, or the foot's ray does not meet it)."""
    p = positions.shape[0]
    log_d = log_size.copy()
    sd = np.empty(p)
    new_log = log_size.copy()
    new_var = var_size.copy()
    ratio = np.full(p, np.nan)
    for i in range(p):
        var_pred = var_size[i] + (3.0 / box_h[i]) ** 2
        if not use_plane:
            sd[i] = math.sqrt(var_pred)
            continue
        q = positions[i, foot_joints[feet[i]]]
        c = foot_heights[feet[i]]
        along_up = q[0] * up[0] + q[1] * up[1] + q[2] * up[2]
        dist = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2)
        sin_b = -along_up / max(dist, 1e-9)  # the foot's angle below the horizon
        log_floor = np.log((c - height) / along_up)
        cot_b = math.sqrt(max(1.0 - sin_b * sin_b, 0.0)) / sin_b
        meets = sin_b > 0.02 and math.isfinite(log_floor) and height > c
        if meets:
            ratio[i] = log_floor
        ok = meets and abs(log_floor) < 0.7
        w_pred = 1.0 / var_pred
        if not ok:
            sd[i] = 1.0 / math.sqrt(w_pred)
            continue
        var_floor = (cot_b * foot_px[i] / fy) ** 2 + (contact_sigma / (height - c)) ** 2
        w_floor = 1.0 / var_floor
        log_d[i] = (w_floor * log_floor + w_pred * log_size[i]) / (w_floor + w_pred)
        sd[i] = 1.0 / math.sqrt(w_floor + w_pred)
        gain = var_size[i] / (var_size[i] + var_floor)
        new_log[i] = log_size[i] + gain * (log_floor - log_size[i])
        new_var[i] = (1.0 - gain) * var_size[i]
    return log_d, sd, new_log, new_var, ratio


@nb.njit(cache=True, nogil=True)
def floor_roots(
    positions: np.ndarray, log_distance: np.ndarray, sd_log: np.ndarray, foot_px: np.ndarray,
    fx: float, rot: np.ndarray, camera_height: float, x: np.ndarray, cov: np.ndarray,
    dt: np.ndarray, skipped: np.ndarray, fresh: np.ndarray, accel_sigma: float, gate: float,
    max_outliers: int, manoeuvre_s: float, initial_speed_sigma: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The root's floor measurement and one step of its filter (``Tracker._place``,
    ``roots.py``): each root (positions[:, 0], camera frame) scaled by exp(log_distance) into
    the world frame (rot (3, 3), the camera at camera_height); its floor position measured
    with sd horizontal distance × sd_log (+ 2 cm) along the view ray and × foot_px / fx
    (+ 2 cm) across it; the states x (P, 4) / cov (P, 4, 4) predicted over dt (P,) and
    corrected (skipped: measurements skipped in a row before), or started at the measurement
    where ``fresh``. Returns the world roots (P, 3), the states, covariances and which
    measurements were skipped (P,) bool."""
    p = positions.shape[0]
    root_w = np.empty((p, 3))
    z = np.empty((p, 2))
    r = np.empty((p, 2, 2))
    for i in range(p):
        s = math.exp(log_distance[i])
        for a in range(3):
            root_w[i, a] = s * (rot[a, 0] * positions[i, 0, 0] + rot[a, 1] * positions[i, 0, 1]
                                + rot[a, 2] * positions[i, 0, 2])  # fmt: skip
        root_w[i, 1] += camera_height
        z[i, 0], z[i, 1] = root_w[i, 0], root_w[i, 2]
        horiz = math.sqrt(z[i, 0] ** 2 + z[i, 1] ** 2)
        ux, uz = (z[i, 0] / horiz, z[i, 1] / horiz) if horiz > 1e-6 else (0.0, 1.0)
        a2 = (horiz * sd_log[i] + 0.02) ** 2
        c2 = (horiz * foot_px[i] / fx + 0.02) ** 2
        r[i, 0, 0] = a2 * ux * ux + c2 * uz * uz
        r[i, 0, 1] = r[i, 1, 0] = (a2 - c2) * ux * uz
        r[i, 1, 1] = a2 * uz * uz + c2 * ux * ux
    xp, cp = cv_predict(x, cov, dt, accel_sigma)
    xo, co, skip = cv_correct(xp, cp, z, r, skipped, gate, max_outliers, manoeuvre_s)
    for i in range(p):
        if fresh[i]:  # at rest at the measurement
            xo[i] = 0.0
            co[i] = 0.0
            xo[i, 0], xo[i, 1] = z[i, 0], z[i, 1]
            co[i, 0:2, 0:2] = r[i]
            co[i, 2, 2] = co[i, 3, 3] = initial_speed_sigma**2
            skip[i] = False
    return root_w, xo, co, skip


@nb.njit(cache=True, nogil=True)
def floor_frames(
    positions: np.ndarray, size: np.ndarray, x: np.ndarray, height: np.ndarray,
    rot: np.ndarray, camera_height: float, world_q: np.ndarray, root_q: np.ndarray,
    cov: np.ndarray, skipped: np.ndarray, uncertain_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The placed people (P, J, 3) in the world frame and the camera frame: each person's
    root-relative skeleton (positions, camera frame) × size (P,), turned into the world (rot
    (3, 3), as the quaternion world_q (4,) x, y, z, w), at the filtered floor position
    x[:, :2] (P, 4) and root height (P,); the roots' world rotations (P, 4), world_q ⊗
    root_q (the camera-relative root rotations (P, 4)), with w ≥ 0; the floor position's
    standard deviation along its worst axis (P,) (the square root of the larger eigenvalue of
    cov's (P, 4, 4) position block, in closed form)
    and the root state (P,) int8: 1 uncertain (that sd above uncertain_m, or the
    measurement skipped), else 2."""
    p, nj = positions.shape[0], positions.shape[1]
    world = np.empty((p, nj, 3))
    camera = np.empty((p, nj, 3))
    quat = np.empty((p, 4))
    sd = np.empty(p)
    state = np.empty(p, np.int8)
    ax, ay, az, aw = world_q[0], world_q[1], world_q[2], world_q[3]
    for i in range(p):
        root = (x[i, 0], height[i], x[i, 1])
        for j in range(nj):
            d0 = (positions[i, j, 0] - positions[i, 0, 0]) * size[i]
            d1 = (positions[i, j, 1] - positions[i, 0, 1]) * size[i]
            d2 = (positions[i, j, 2] - positions[i, 0, 2]) * size[i]
            for a in range(3):
                world[i, j, a] = root[a] + rot[a, 0] * d0 + rot[a, 1] * d1 + rot[a, 2] * d2
            w0, w1, w2 = world[i, j, 0], world[i, j, 1] - camera_height, world[i, j, 2]
            for a in range(3):
                camera[i, j, a] = w0 * rot[0, a] + w1 * rot[1, a] + w2 * rot[2, a]
        bx, by, bz, bw = root_q[i, 0], root_q[i, 1], root_q[i, 2], root_q[i, 3]
        q0 = aw * bx + ax * bw + ay * bz - az * by
        q1 = aw * by - ax * bz + ay * bw + az * bx
        q2 = aw * bz + ax * by - ay * bx + az * bw
        q3 = aw * bw - ax * bx - ay * by - az * bz
        sign = -1.0 if q3 < 0 else 1.0
        quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3] = sign * q0, sign * q1, sign * q2, sign * q3
        a, b, c = cov[i, 0, 0], 0.5 * (cov[i, 0, 1] + cov[i, 1, 0]), cov[i, 1, 1]
        sd[i] = math.sqrt(0.5 * (a + c) + math.sqrt((0.5 * (a - c)) ** 2 + b * b))
        state[i] = 1 if sd[i] > uncertain_m or skipped[i] else 2
    return world, camera, quat, sd, state


# --------------------------------------------------------------------------- detections


@nb.njit(cache=True, nogil=True)
def detection_inputs(
    joints_2d: np.ndarray, confidence: np.ndarray, joints_3d: np.ndarray, boxes: np.ndarray,
    keep: np.ndarray, body_confidence: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
           np.ndarray, np.ndarray]:  # fmt: skip
    """One frame's detections at rows keep (N,) as Stage III takes them (``tracker
    ._Detections``): from joints_2d (P, J, 2) px, confidence (P, J), joints_3d (P, J, 3) m
    and boxes (P, 4), float64 j2d (0 where not finite), conf (clipped to [0, 1]; 0 where
    NaN or the 2D is not finite), j3d (0 where not finite) with fin3 (N, J) bool, boxes (NaN
    → 0), the filters' inputs j2d_or_nan / j3d_or_nan (NaN where not finite), and body boxes
    (N, 4): the box of the joints with conf ≥ body_confidence (zeros with none)."""
    n, nj = keep.shape[0], confidence.shape[1]
    j2d = np.zeros((n, nj, 2))
    conf = np.zeros((n, nj))
    j3d = np.zeros((n, nj, 3))
    fin3 = np.zeros((n, nj), np.bool_)
    out_boxes = np.zeros((n, 4))
    j2d_nan = np.full((n, nj, 2), np.nan)
    j3d_nan = np.full((n, nj, 3), np.nan)
    bodies = np.zeros((n, 4))
    for i in range(n):
        k = keep[i]
        for a in range(4):  # as np.nan_to_num
            v = np.float64(boxes[k, a])
            out_boxes[i, a] = 0.0 if math.isnan(v) else min(max(v, -_MAX), _MAX)
        lx = ly = np.inf
        hx = hy = -np.inf
        for j in range(nj):
            x, y = np.float64(joints_2d[k, j, 0]), np.float64(joints_2d[k, j, 1])
            fx, fy = math.isfinite(x), math.isfinite(y)
            if fx:
                j2d_nan[i, j, 0] = x
            if fy:
                j2d_nan[i, j, 1] = y
            c = np.float64(confidence[k, j])
            if fx and fy and not math.isnan(c):
                j2d[i, j, 0], j2d[i, j, 1] = x, y
                conf[i, j] = min(max(c, 0.0), 1.0)
                if conf[i, j] >= body_confidence:
                    lx, ly, hx, hy = min(lx, x), min(ly, y), max(hx, x), max(hy, y)
            elif fx and fy:
                j2d[i, j, 0], j2d[i, j, 1] = x, y
            p0, p1, p2 = (np.float64(joints_3d[k, j, 0]), np.float64(joints_3d[k, j, 1]),
                          np.float64(joints_3d[k, j, 2]))  # fmt: skip
            if math.isfinite(p0) and math.isfinite(p1) and math.isfinite(p2):
                fin3[i, j] = True
                j3d[i, j, 0], j3d[i, j, 1], j3d[i, j, 2] = p0, p1, p2
                j3d_nan[i, j, 0], j3d_nan[i, j, 1], j3d_nan[i, j, 2] = p0, p1, p2
        if math.isfinite(lx):
            bodies[i, 0], bodies[i, 1], bodies[i, 2], bodies[i, 3] = lx, ly, hx, hy
    return j2d, conf, j3d, fin3, out_boxes, j2d_nan, j3d_nan, bodies


@nb.njit(cache=True, nogil=True)
def covered_share(torsos: np.ndarray, bodies: np.ndarray) -> np.ndarray:
    """``identity.covered_share``: per torso box (P, 4) the largest share of its area inside
    another person's body box (P, 4)."""
    p = torsos.shape[0]
    out = np.zeros(p)
    for i in range(p):
        area = max((torsos[i, 2] - torsos[i, 0]) * (torsos[i, 3] - torsos[i, 1]), 1.0)
        for k in range(p):
            if k == i:
                continue
            w = max(min(torsos[i, 2], bodies[k, 2]) - max(torsos[i, 0], bodies[k, 0]), 0.0)
            h = max(min(torsos[i, 3], bodies[k, 3]) - max(torsos[i, 1], bodies[k, 1]), 0.0)
            out[i] = max(out[i], w * h / area)
    return out


@nb.njit(cache=True, nogil=True)
def smooth_normalise(
    counts: np.ndarray, rows_h: np.ndarray, taps_h: np.ndarray, rows_s: np.ndarray,
    taps_s: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """Histograms (P, A, B) smoothed along both axes and normalised to sum 1 (an empty one
    stays 0), as float32. The smoothing along an axis of n bins is a banded (n, n) matrix
    given by its non-zero entries: row i's columns rows_*[i] (n, T) and weights taps_*[i]
    (n, T) (padded with weight 0)."""
    p, na, nb_ = counts.shape
    out = np.zeros((p, na, nb_), np.float32)
    tmp = np.empty((na, nb_))
    sm = np.empty((na, nb_))
    filled = np.empty(na, np.bool_)  # rows of the counts with any pixel (most are empty)
    for i in range(p):
        for a in range(na):
            filled[a] = False
            for b in range(nb_):
                if counts[i, a, b] != 0.0:
                    filled[a] = True
                    break
            if not filled[a]:
                tmp[a] = 0.0
                continue
            for b in range(nb_):
                s = 0.0
                for t in range(rows_s.shape[1]):
                    s += counts[i, a, rows_s[b, t]] * taps_s[b, t]
                tmp[a, b] = s
        total = 0.0
        for a in range(na):
            near = False
            for t in range(rows_h.shape[1]):
                near |= filled[rows_h[a, t]] and taps_h[a, t] != 0.0
            if not near:
                sm[a] = 0.0
                continue
            for b in range(nb_):
                s = 0.0
                for t in range(rows_h.shape[1]):
                    s += taps_h[a, t] * tmp[rows_h[a, t], b]
                sm[a, b] = s
                total += s
        if total > 0:
            for a in range(na):
                for b in range(nb_):
                    out[i, a, b] = sm[a, b] / total
    return out


# --------------------------------------------------------------------------- tracks


@nb.njit(cache=True, nogil=True)
def absorb(
    seen: np.ndarray, rows: np.ndarray, t_us: int, last_us: np.ndarray, hits: np.ndarray,
    frames: np.ndarray, velocity: np.ndarray, raw_2d: np.ndarray, conf: np.ndarray,
    raw_3d: np.ndarray, finite_3d: np.ndarray, box: np.ndarray, score: np.ndarray,
    detection: np.ndarray, appearance: np.ndarray, appearance_us: np.ndarray,
    appearance_n: np.ndarray, bone_sum: np.ndarray, bone_count: np.ndarray,
    det_index: np.ndarray, det_j2d: np.ndarray, det_conf: np.ndarray, det_j3d: np.ndarray,
    det_fin3: np.ndarray, det_boxes: np.ndarray, det_scores: np.ndarray,
    det_hists: np.ndarray, det_has_hist: np.ndarray, det_covered: np.ndarray,
    parents: np.ndarray, refresh_s: float, max_covered: float, appearance_frames: int,
    bone_frames: int,
) -> None:  # fmt: skip
    """``Tracker._absorb`` up to activation, in place on the track fields (``tracker
    ._FIELDS``): each seen track (rows of the table, unique) takes its detection (rows of
    the frame's detections): its 2D velocity (px/s over the joints confident (≥ 0.3) in
    both frames, at least 3, halfway to the last), raw inputs, appearance (the running mean
    of the histograms of its first ``appearance_frames`` uncovered torsos, again after each
    ``refresh_s``) and, while it is young (≤ ``bone_frames`` frames), its bone lengths."""
    nj = conf.shape[1]
    for u in range(seen.shape[0]):
        k, d = seen[u], rows[u]
        dt = (t_us - last_us[k]) * 1e-6
        n = 0
        sx = sy = 0.0
        for j in range(nj):
            if conf[k, j] >= 0.3 and det_conf[d, j] >= 0.3:
                n += 1
                sx += det_j2d[d, j, 0] - raw_2d[k, j, 0]
                sy += det_j2d[d, j, 1] - raw_2d[k, j, 1]
        if hits[k] > 0 and dt > 0 and n >= 3:
            velocity[k, 0] = 0.5 * velocity[k, 0] + 0.5 * (sx / n / dt)
            velocity[k, 1] = 0.5 * velocity[k, 1] + 0.5 * (sy / n / dt)
        last_us[k] = t_us
        detection[k] = det_index[d]
        hits[k] += 1
        frames[k] += 1
        raw_2d[k] = det_j2d[d]
        conf[k] = det_conf[d]
        raw_3d[k] = det_j3d[d]
        finite_3d[k] = det_fin3[d]
        box[k] = det_boxes[d]
        score[k] = det_scores[d]
        if (t_us - appearance_us[k]) * 1e-6 >= refresh_s:
            appearance_us[k], appearance_n[k] = t_us, 0
        clear = det_has_hist[d] and det_covered[d] <= max_covered
        if clear and appearance_n[k] < appearance_frames:
            a = np.float32(appearance_n[k])
            if a > 0:
                appearance[k] = (appearance[k] * a + det_hists[d]) / (a + np.float32(1.0))
            else:
                appearance[k] = det_hists[d]
            appearance_n[k] += 1
        if frames[k] <= bone_frames:
            for j in range(nj):
                par = parents[j]
                if par < 0 or not (det_fin3[d, j] and det_fin3[d, par]):
                    continue
                bone_sum[k, j] += math.sqrt(
                    (det_j3d[d, j, 0] - det_j3d[d, par, 0]) ** 2
                    + (det_j3d[d, j, 1] - det_j3d[d, par, 1]) ** 2
                    + (det_j3d[d, j, 2] - det_j3d[d, par, 2]) ** 2
                )
                bone_count[k, j] += 1.0


@nb.njit(cache=True, nogil=True)
def warm_start(
    theta: np.ndarray, offsets: np.ndarray, scale: np.ndarray, target_2d: np.ndarray,
    weight_2d: np.ndarray, camera: np.ndarray, parents: np.ndarray, dof_joint: np.ndarray,
    dof_axis: np.ndarray, rotation: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """Last frame's poses θ (P, D) re-placed on this frame's 2D (``Tracker._fit``): each
    posed, scaled root-relative skeleton (offsets (P, J, 3), scale (P,)) gets the closed-form
    root translation of ``fitting.translation_from_2d`` (targets (P, J, 2) px with weights
    (P, J); camera fx, fy, cx, cy), kept where at least 3 joints weigh > 0.05 and the
    solution is finite and ≥ 0.3 m in front of the camera. Returns the new θ (P, D)."""
    p, nj = offsets.shape[0], offsets.shape[1]
    out = theta.copy()
    local = np.empty((1, nj, 3, 3))
    world = np.empty((1, nj, 3, 3))
    rel = np.empty((1, nj, 3))
    axes = np.empty((1, nj, 3, 3))
    du = np.empty((1, nj))
    dv = np.empty((1, nj))
    w = np.empty((1, nj))
    for i in range(p):
        angles = _angles_one(theta[i], dof_joint, dof_axis, rotation, nj)
        _fk_one(angles, offsets[i], parents, local[0], world[0], rel[0], axes[0])
        enough = 0
        for j in range(nj):
            for a in range(3):
                rel[0, j, a] *= scale[i]
            du[0, j] = target_2d[i, j, 0] - camera[2]
            dv[0, j] = target_2d[i, j, 1] - camera[3]
            w[0, j] = weight_2d[i, j]
            enough += weight_2d[i, j] > 0.05
        t = translation_lsq(rel, du, dv, w, camera[0], camera[1])[0]
        if enough >= 3 and np.isfinite(t).all() and t[2] >= 0.3:
            out[i, 0:3] = t
    return out


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _dot(x: np.ndarray, y: np.ndarray) -> float:
    """Σ x·y of two (K,) vectors (reassociated: vectorised)."""
    s = 0.0
    for q in range(x.shape[0]):
        s += x[q] * y[q]
    return s


@nb.njit(cache=True, nogil=True)
def match_cost(
    hists: np.ndarray, j2d: np.ndarray, conf: np.ndarray, j3d: np.ndarray, rows: np.ndarray,
    appearance: np.ndarray, raw_2d: np.ndarray, velocity: np.ndarray, dt: np.ndarray,
    track_conf: np.ndarray, box: np.ndarray, raw_3d: np.ndarray, w_app: float, w_2d: float,
    w_3d: float, max_cost: float, gate_2d: float, min_confidence: float, big: float,
) -> np.ndarray:  # fmt: skip
    """The first matching stage's cost (N, M) of N detections against the M tracks at rows
    of the track table (``Tracker._match``): the weighted sum of the appearance
    (``identity.appearance_distance`` of the histograms (N, A, B) against the tracks'),
    2D and 3D pose dissimilarities (``identity.pose_distances``: the tracks' last raw 2D
    moved by their velocity (px/s) over dt (M,) s, scaled by their box heights), +inf
    outside the 2D gate or above max_cost."""
    n, m = hists.shape[0], rows.shape[0]
    k = hists.shape[1] * hists.shape[2]
    nj = raw_2d.shape[1]
    sa = np.sqrt(hists.reshape(n, k).astype(np.float64))
    sb = np.empty((m, k))
    predicted = np.empty((m, nj, 2))
    tc = np.empty((m, nj))
    box_h = np.empty(m)
    r3 = np.empty((m, nj, 3))
    for b in range(m):
        t = rows[b]
        sb[b] = np.sqrt(appearance[t].reshape(k).astype(np.float64))
        for j in range(nj):
            predicted[b, j, 0] = raw_2d[t, j, 0] + velocity[t, 0] * dt[b]
            predicted[b, j, 1] = raw_2d[t, j, 1] + velocity[t, 1] * dt[b]
        tc[b], r3[b] = track_conf[t], raw_3d[t]
        box_h[b] = max(box[t, 3] - box[t, 1], 1.0)
    d2, d3 = pose_distances(j2d, conf, predicted, tc, box_h, j3d, r3, min_confidence, big)
    ta, tb = sa.sum(axis=1), sb.sum(axis=1)  # 0: an empty histogram
    cost = np.empty((n, m))
    for a in range(n):
        for b in range(m):
            bc = _dot(sa[a], sb[b])
            app = 1.0 if ta[a] == 0 or tb[b] == 0 else math.sqrt(min(max(1.0 - bc, 0.0), 1.0))
            c = w_app * app + w_2d * d2[a, b] + w_3d * d3[a, b]
            cost[a, b] = np.inf if d2[a, b] > gate_2d or c > max_cost else c
    return cost


@nb.njit(cache=True, nogil=True)
def principal_extents(total: np.ndarray, outer: np.ndarray, n: int) -> np.ndarray:
    """``floor._extents``: (3,) root-mean-square extents along the principal axes, largest
    first, of n points given by their sum (3,) and sum of outer products (3, 3). The
    covariance's eigenvalues in closed form (Smith's trigonometric solution of the symmetric
    3 × 3 case; ``np.linalg.eigvalsh`` costs a compiled kernel a Python round trip)."""
    c = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            c[a, b] = outer[a, b] / n - (total[a] / n) * (total[b] / n)
    off = c[0, 1] ** 2 + c[0, 2] ** 2 + c[1, 2] ** 2
    ev = np.empty(3)
    if off == 0.0:
        ev[0], ev[1], ev[2] = c[0, 0], c[1, 1], c[2, 2]
        ev = np.sort(ev)[::-1].copy()
    else:
        q = (c[0, 0] + c[1, 1] + c[2, 2]) / 3.0
        p = math.sqrt(((c[0, 0] - q) ** 2 + (c[1, 1] - q) ** 2 + (c[2, 2] - q) ** 2
                       + 2.0 * off) / 6.0)  # fmt: skip
        b00, b11, b22 = (c[0, 0] - q) / p, (c[1, 1] - q) / p, (c[2, 2] - q) / p
        b01, b02, b12 = c[0, 1] / p, c[0, 2] / p, c[1, 2] / p
        det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
               + b02 * (b01 * b12 - b11 * b02))  # fmt: skip
        phi = math.acos(min(max(0.5 * det, -1.0), 1.0)) / 3.0
        ev[0] = q + 2.0 * p * math.cos(phi)
        ev[2] = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
        ev[1] = 3.0 * q - ev[0] - ev[2]
    return np.sqrt(np.maximum(ev, 0.0))


@nb.njit(cache=True, nogil=True)
def track_offsets(
    rows: np.ndarray, bone_sum: np.ndarray, bone_count: np.ndarray, rest_lengths: np.ndarray,
    rest_unit: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """The bone offsets (R, J, 3) of the tracks at rows: the rest directions (J, 3) × each
    bone's learnt mean length (bone_sum / bone_count; the rest length where none was
    learnt)."""
    r, nj = rows.shape[0], rest_lengths.shape[0]
    offsets = np.empty((r, nj, 3))
    for u in range(r):
        k = rows[u]
        for j in range(nj):
            n = bone_count[k, j]
            length = bone_sum[k, j] / max(n, 1.0) if n > 0 else rest_lengths[j]
            for a in range(3):
                offsets[u, j, a] = rest_unit[j, a] * length
    return offsets


@nb.njit(cache=True, nogil=True)
def track_problem(
    rows: np.ndarray, bone_sum: np.ndarray, bone_count: np.ndarray, rest_lengths: np.ndarray,
    rest_unit: np.ndarray, finite_3d: np.ndarray, in_3d: np.ndarray, in_2d: np.ndarray,
    conf: np.ndarray, joint_weights_2d: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The fit's inputs for the tracks at rows (``Tracker._problem`` as ``FitProblem.new``
    builds them): offsets (R, J, 3), the rest directions (J, 3) × each bone's learnt mean
    length (bone_sum / bone_count; the rest length where none was learnt); target_3d (R, J,
    3) the filtered 3D where finite (else 0) with weight_3d (R, J) 1 there; target_2d (R, J,
    2) the filtered 2D where finite with weight_2d (R, J) = joint_weights_2d × confidence
    clipped to [0, 1] (0 where the 2D or the confidence is not finite)."""
    r, nj = rows.shape[0], conf.shape[1]
    offsets = track_offsets(rows, bone_sum, bone_count, rest_lengths, rest_unit)
    t3 = np.zeros((r, nj, 3))
    w3 = np.zeros((r, nj))
    t2 = np.zeros((r, nj, 2))
    w2 = np.zeros((r, nj))
    for u in range(r):
        k = rows[u]
        for j in range(nj):
            x0, x1, x2 = in_3d[k, j, 0], in_3d[k, j, 1], in_3d[k, j, 2]
            if finite_3d[k, j] and math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2):
                t3[u, j, 0], t3[u, j, 1], t3[u, j, 2] = x0, x1, x2
                w3[u, j] = 1.0
            y0, y1, c = in_2d[k, j, 0], in_2d[k, j, 1], conf[k, j]
            if math.isfinite(y0) and math.isfinite(y1) and math.isfinite(c):
                t2[u, j, 0], t2[u, j, 1] = y0, y1
                w2[u, j] = min(max(c, 0.0), 1.0) * joint_weights_2d[j]
    return offsets, t3, w3, t2, w2


@nb.njit(cache=True, nogil=True)
def posed(
    theta: np.ndarray, offsets: np.ndarray, scale: np.ndarray, camera: np.ndarray,
    parents: np.ndarray, dof_joint: np.ndarray, dof_axis: np.ndarray, rotation: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The fitted people's output (``Tracker._people``): joint positions (P, J, 3) camera
    frame (root translation + scale × the posed skeleton, as ``forward_kinematics``), their
    parent-relative quaternions (P, J, 4) (``zxy_quaternions``) and their projections (P, J,
    2) px (``Camera.project``, z ≥ 1 mm; camera fx, fy, cx, cy)."""
    p, nj = offsets.shape[0], offsets.shape[1]
    positions = np.empty((p, nj, 3))
    quats = np.empty((p, nj, 4))
    px = np.empty((p, nj, 2))
    local = np.empty((nj, 3, 3))
    world = np.empty((nj, 3, 3))
    rel = np.empty((nj, 3))
    axes = np.empty((nj, 3, 3))
    for i in range(p):
        angles = _angles_one(theta[i], dof_joint, dof_axis, rotation, nj)
        _fk_one(angles, offsets[i], parents, local, world, rel, axes)
        quats[i] = zxy_quaternions(angles)
        for j in range(nj):
            for a in range(3):
                positions[i, j, a] = theta[i, a] + scale[i] * rel[j, a]
            z = max(positions[i, j, 2], 1e-3)
            px[i, j, 0] = camera[0] * positions[i, j, 0] / z + camera[2]
            px[i, j, 1] = camera[1] * positions[i, j, 1] / z + camera[3]
    return positions, quats, px


@nb.njit(cache=True, nogil=True)
def place_tracks(
    rows: np.ndarray, positions: np.ndarray, feet: np.ndarray, foot_joints: np.ndarray,
    foot_heights: np.ndarray, use_plane: bool, up: np.ndarray, camera_height: float,
    rot: np.ndarray, fx: float, fy: float, box: np.ndarray, has_size: np.ndarray,
    log_size: np.ndarray, size_var: np.ndarray, has_root: np.ndarray, root_x: np.ndarray,
    root_cov: np.ndarray, root_us: np.ndarray, root_outliers: np.ndarray, t_us: int,
    on_floor: bool, size_sigma: float, size_drift: float, foot_sigma_px: float,
    foot_sigma_rel: float, contact_sigma: float, accel_sigma: float, gate: float,
    max_outliers: int, manoeuvre_s: float, initial_speed_sigma: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """``Tracker._place`` for the tracks at rows (P,), in place on their fields of the track
    table (``tracker._FIELDS``: the learnt size, the root filter): each one's distance from
    its planted foot (``feet_distances``; its box height sets the foot's pixel noise, a
    track without a size starts from 0 ± size_sigma, every frame adds size_drift), then the
    root's floor measurement and filter step (``floor_roots``; a track without a filter
    state, or every track when not on_floor, starts at its measurement). Returns per person
    the size factor (P,), the world root before the filter (P, 3), the filtered states
    (P, 4), covariances (P, 4, 4), which measurements were skipped (P,) bool, and the log
    ratio of the planted foot's floor distance to its fitted one (P,) (``feet_distances``;
    NaN: none)."""
    p = rows.shape[0]
    box_h = np.empty(p)
    foot_px = np.empty(p)
    ls = np.empty(p)
    vs = np.empty(p)
    x = np.empty((p, 4))
    cov = np.empty((p, 4, 4))
    dt = np.empty(p)
    skipped = np.empty(p, np.int64)
    fresh = np.empty(p, np.bool_)
    for u in range(p):
        k = rows[u]
        box_h[u] = max(box[k, 3] - box[k, 1], 1.0)
        foot_px[u] = foot_sigma_px + foot_sigma_rel * box_h[u]
        ls[u] = log_size[k] if has_size[k] else 0.0
        vs[u] = (size_var[k] if has_size[k] else size_sigma**2) + size_drift**2
        x[u], cov[u] = root_x[k], root_cov[k]
        dt[u] = (t_us - root_us[k]) * 1e-6
        skipped[u] = root_outliers[k]
        fresh[u] = not has_root[k] or not on_floor
    log_d, sd_log, ls, vs, ratio = feet_distances(positions, feet, foot_joints, foot_heights,
                                                  use_plane, up, camera_height, box_h,
                                                  foot_px, ls, vs, fy, contact_sigma)  # fmt: skip
    root_w, x, cov, outlier = floor_roots(positions, log_d, sd_log, foot_px, fx, rot,
                                          camera_height, x, cov, dt, skipped, fresh,
                                          accel_sigma, gate, max_outliers, manoeuvre_s,
                                          initial_speed_sigma)  # fmt: skip
    size = np.empty(p)
    for u in range(p):
        k = rows[u]
        log_size[k], size_var[k], has_size[k] = ls[u], vs[u], True
        size[u] = math.exp(ls[u])
        root_x[k], root_cov[k], root_us[k], has_root[k] = x[u], cov[u], t_us, True
        root_outliers[k] = root_outliers[k] + 1 if outlier[u] else 0
    return size, root_w, x, cov, outlier, ratio


@nb.njit(cache=True, nogil=True)
def assignment(
    cost: np.ndarray, rows: np.ndarray, cols: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``identity.assign`` after the optimal pairs (rows, cols) of cost (N, M) (+inf:
    forbidden) are known; with no pairs given and one row or one column, the pair is its
    cheapest entry. Returns the allowed pairs (K, 2) [row, col] and the unmatched rows and
    columns."""
    n, m = cost.shape
    if rows.shape[0] == 0 and (n == 1 or m == 1) and n * m > 0:
        k = np.argmin(cost.ravel())
        rows, cols = np.array([k // m]), np.array([k % m])
    keep = np.zeros(rows.shape[0], np.bool_)
    for i in range(rows.shape[0]):
        keep[i] = math.isfinite(cost[rows[i], cols[i]])
    matches = np.empty((keep.sum(), 2), np.int64)
    free_rows, free_cols = np.ones(n, np.bool_), np.ones(m, np.bool_)
    q = 0
    for i in range(rows.shape[0]):
        if keep[i]:
            matches[q, 0], matches[q, 1] = rows[i], cols[i]
            free_rows[rows[i]] = free_cols[cols[i]] = False
            q += 1
    return matches, np.flatnonzero(free_rows), np.flatnonzero(free_cols)


@nb.njit(cache=True, nogil=True)
def track_fit(
    rows: np.ndarray, bone_sum: np.ndarray, bone_count: np.ndarray, rest_lengths: np.ndarray,
    rest_unit: np.ndarray, finite_3d: np.ndarray, in_3d: np.ndarray, in_2d: np.ndarray,
    conf: np.ndarray, joint_weights_2d: np.ndarray, scale: np.ndarray, theta: np.ndarray,
    theta_prev: np.ndarray, has_prev: np.ndarray, start: np.ndarray, camera: np.ndarray,
    parents: np.ndarray, joint_dofs: np.ndarray, dof_joint: np.ndarray, dof_axis: np.ndarray,
    rotation: np.ndarray, lower: np.ndarray, upper: np.ndarray, tz: int,
    reg_weights: np.ndarray, free: np.ndarray, w3d: float, w2d: float, max_iter: int,
    tol: float, lam0: float, damping_floor: float,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """One frame's fit of the tracks at rows that have a pose (``fitting.fit_tracks``):
    their problem (``track_problem``), their start poses (R, D) (last frame's θ, or a young
    track's fresh one) re-placed on this frame's 2D (``warm_start``), the LM (``lm_fit``)
    with the temporal terms of their last two poses (theta_prev where has_prev, else the
    last pose again), and the result clipped into the limits. Returns θ (R, D) and each
    one's RMS distance (R,) metres of the fitted root-relative joints from the 3D
    prediction."""
    r = rows.shape[0]
    offsets, t3, w3, t2, w2 = track_problem(rows, bone_sum, bone_count, rest_lengths,
                                            rest_unit, finite_3d, in_3d, in_2d, conf,
                                            joint_weights_2d)  # fmt: skip
    nd = theta.shape[1]
    prev = np.empty((r, nd))
    prev2 = np.empty((r, nd))
    sc = np.empty(r)
    has1 = np.ones(r, np.bool_)
    has2 = np.empty(r, np.bool_)
    for u in range(r):
        k = rows[u]
        prev[u] = theta[k]
        has2[u] = has_prev[k]
        prev2[u] = theta_prev[k] if has_prev[k] else theta[k]
        sc[u] = scale[k]
    theta0 = warm_start(start, offsets, sc, t2, w2, camera, parents, dof_joint, dof_axis,
                        rotation)  # fmt: skip
    out, terms, _, _ = lm_fit(theta0, offsets, parents, sc, t3, np.sqrt(w3d * w3), t2,
                              np.sqrt(w2d * w2), camera, joint_dofs, dof_joint, dof_axis,
                              rotation, lower, upper, prev, prev2, has1, has2, tz, reg_weights,
                              free, max_iter, tol, lam0, damping_floor)  # fmt: skip
    rms = np.empty(r)
    for u in range(r):
        n3 = max(w3[u].sum(), 1e-9)
        rms[u] = math.sqrt(terms[u, 0] / max(w3d, 1e-30) / n3)
        for d in range(nd):
            out[u, d] = min(max(out[u, d], lower[d]), upper[d])
    return out, rms


@nb.njit(cache=True, nogil=True)
def track_pose(
    rows: np.ndarray, bone_sum: np.ndarray, bone_count: np.ndarray, rest_lengths: np.ndarray,
    rest_unit: np.ndarray, scale: np.ndarray, theta: np.ndarray, camera: np.ndarray,
    parents: np.ndarray, dof_joint: np.ndarray, dof_axis: np.ndarray, rotation: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The tracks at rows as output (``Tracker._people``): their bone offsets
    (``track_offsets``) and, from their poses θ and size factors, the joint positions,
    quaternions and projections of ``posed``."""
    offsets = track_offsets(rows, bone_sum, bone_count, rest_lengths, rest_unit)
    r = rows.shape[0]
    th = np.empty((r, theta.shape[1]))
    sc = np.empty(r)
    for u in range(r):
        th[u], sc[u] = theta[rows[u]], scale[rows[u]]
    positions, quats, px = posed(th, offsets, sc, camera, parents, dof_joint, dof_axis,
                                 rotation)  # fmt: skip
    return offsets, positions, quats, px


@nb.njit(cache=True, nogil=True)
def joint_states(
    confidence: np.ndarray, finite_3d: np.ndarray, tracked: float, inferred: float
) -> np.ndarray:
    """Per joint (P, J) int8: 2 tracked (confidence ≥ tracked), 1 inferred (≥ inferred, or a
    finite 3D prediction), 0 not tracked."""
    out = np.zeros(confidence.shape, np.int8)
    for i in range(confidence.shape[0]):
        for j in range(confidence.shape[1]):
            c = confidence[i, j]
            out[i, j] = 2 if c >= tracked else (1 if c >= inferred or finite_3d[i, j] else 0)
    return out


@nb.njit(cache=True, nogil=True)
def _floor_residuals(
    x: np.ndarray, rays: np.ndarray, log_dist: np.ndarray, offsets: np.ndarray,
    person: np.ndarray, count: np.ndarray, ridge: float, depth_sigma: float, size_sigma: float,
    prior: np.ndarray, prior_sd: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The floor fit's residuals (N + K + 3,) and their Jacobian (N + K + 3, 3) at x (pitch,
    roll, camera height) (``floor.fit_floor``: per foot its log distance against the plane's
    along its ray less its person's profiled log size error, over depth_sigma; per person that
    error over size_sigma; the priors)."""
    n, k = rays.shape[0], count.shape[0]
    cp, sp, cr, sr = math.cos(x[0]), math.sin(x[0]), math.cos(x[1]), math.sin(x[1])
    up = (cp * sr, -cp * cr, -sp)
    d_pitch = (-sp * sr, sp * cr, -cp)
    d_roll = (cp * cr, cp * sr, 0.0)
    r = np.empty(n)
    jr = np.zeros((n, 3))
    for i in range(n):
        b = -(rays[i, 0] * up[0] + rays[i, 1] * up[1] + rays[i, 2] * up[2])
        below = max(b, 1e-3)  # sine of the angle below the horizon
        drop = max(x[2] - offsets[i], 1e-3)  # camera height above the planted joint
        r[i] = log_dist[i] - math.log(drop) + math.log(below)
        if b > 1e-3:
            jr[i, 0] = -(rays[i, 0] * d_pitch[0] + rays[i, 1] * d_pitch[1]
                         + rays[i, 2] * d_pitch[2]) / below  # fmt: skip
            jr[i, 1] = -(rays[i, 0] * d_roll[0] + rays[i, 1] * d_roll[1]) / below
        if x[2] - offsets[i] > 1e-3:
            jr[i, 2] = -1.0 / drop
    size = np.zeros(k)
    js = np.zeros((k, 3))
    for i in range(n):
        size[person[i]] += r[i]
        for a in range(3):
            js[person[i], a] += jr[i, a]
    for q in range(k):
        size[q] /= count[q] + ridge
        for a in range(3):
            js[q, a] /= count[q] + ridge
    f = np.empty(n + k + 3)
    jac = np.zeros((n + k + 3, 3))
    for i in range(n):
        f[i] = (r[i] - size[person[i]]) / depth_sigma
        for a in range(3):
            jac[i, a] = (jr[i, a] - js[person[i], a]) / depth_sigma
    for q in range(k):
        f[n + q] = size[q] / size_sigma
        for a in range(3):
            jac[n + q, a] = js[q, a] / size_sigma
    for a in range(3):
        f[n + k + a] = (x[a] - prior[a]) / prior_sd[a]
        jac[n + k + a, a] = 1.0 / prior_sd[a]
    return f, jac


@nb.njit(cache=True, nogil=True)
def _soft_l1(
    f: np.ndarray, jac: np.ndarray, f_scale: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """The soft-L1 cost ½ Σ C² ρ((f / C)²), ρ(z) = 2(√(1 + z) − 1), of residuals f (M,) with
    Jacobian jac (M, 3) and C = f_scale, and the Gauss-Newton system of its Triggs-corrected
    residuals (as scipy's ``least_squares`` scales them): JᵀJ (3, 3) and Jᵀf (3,)."""
    cost = 0.0
    system = np.zeros((3, 4))
    c2 = f_scale * f_scale
    for i in range(f.shape[0]):
        z = f[i] * f[i] / c2
        s = math.sqrt(1.0 + z)
        cost += c2 * (s - 1.0)
        d1 = 1.0 / s
        d2 = -0.5 / (s * s * s) / c2
        w = max(d1 + 2.0 * d2 * f[i] * f[i], 1e-15)
        sw = math.sqrt(w)
        fs = f[i] * d1 / sw
        for a in range(3):
            ja = jac[i, a] * sw
            system[a, 3] += ja * fs
            for b in range(3):
                system[a, b] += ja * jac[i, b] * sw
    return cost, system[:, :3], system[:, 3]


@nb.njit(cache=True, nogil=True)
def floor_fit(
    x0: np.ndarray, lower: np.ndarray, upper: np.ndarray, rays: np.ndarray,
    log_dist: np.ndarray, offsets: np.ndarray, person: np.ndarray, count: np.ndarray,
    ridge: float, depth_sigma: float, size_sigma: float, prior: np.ndarray,
    prior_sd: np.ndarray, f_scale: float, ftol: float, xtol: float, max_iter: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """``floor.fit_floor``'s robust least squares from x0 (pitch, roll, camera height) within
    bounds lower / upper (3,): Levenberg–Marquardt on the soft-L1 cost (``_soft_l1``), a step
    taken when it lowers the cost, until the cost falls by less than ftol of itself or the
    step is under xtol × (xtol + |x|). Returns x (3,), the Triggs-corrected JᵀJ (3, 3) at x
    (scipy's ``res.jac.T @ res.jac``) and the residuals (N + K + 3,) at x."""
    x = x0.copy()
    for a in range(3):
        x[a] = min(max(x[a], lower[a]), upper[a])
    f, jac = _floor_residuals(x, rays, log_dist, offsets, person, count, ridge, depth_sigma,
                              size_sigma, prior, prior_sd)  # fmt: skip
    cost, jtj, jtf = _soft_l1(f, jac, f_scale)
    lam = 1e-3
    for _ in range(max_iter):
        a_damped = jtj.copy()
        for a in range(3):
            a_damped[a, a] += lam * max(jtj[a, a], 1e-12)
        step = np.linalg.solve(a_damped, -jtf)
        x_new = x + step
        for a in range(3):
            x_new[a] = min(max(x_new[a], lower[a]), upper[a])
        f_new, jac_new = _floor_residuals(x_new, rays, log_dist, offsets, person, count, ridge,
                                          depth_sigma, size_sigma, prior, prior_sd)  # fmt: skip
        cost_new, jtj_new, jtf_new = _soft_l1(f_new, jac_new, f_scale)
        moved = math.sqrt(((x_new - x) ** 2).sum())
        if cost_new < cost:
            drop = cost - cost_new
            x, f, cost, jtj, jtf = x_new, f_new, cost_new, jtj_new, jtf_new
            lam = max(lam / 3.0, 1e-9)
            if drop < ftol * cost or moved < xtol * (xtol + math.sqrt((x**2).sum())):
                break
        else:
            lam *= 4.0
            if lam > 1e9 or moved < xtol * (xtol + math.sqrt((x**2).sum())):
                break
    return x, jtj, f


@nb.njit(cache=True, nogil=True)
def floor_evidence(
    positions: np.ndarray, conf: np.ndarray, ankles: np.ndarray, tracked: float,
    foot_joints: np.ndarray, foot_heights: np.ndarray, up: np.ndarray, height: float,
    ids: np.ndarray, points: np.ndarray, offsets: np.ndarray, people: np.ndarray,
    total: np.ndarray, outer: np.ndarray, count: int,
) -> tuple[np.ndarray, int]:  # fmt: skip
    """``Tracker._place``'s floor evidence: each person's planted foot over the current
    floor (``planted_feet``; positions (P, J, 3) camera frame), and, of the people whose
    ankles (2,) both have conf (P, J) ≥ tracked, that foot, its planted height and their id
    (ids (P,)) into the floor's ring (``ring_add``, the last M of them where more). Returns
    the planted feet (P,) (indices into foot_joints) and how many feet went in."""
    feet, _ = planted_feet(positions, foot_joints, foot_heights, up, height)
    p = positions.shape[0]
    seen = np.zeros(p, np.bool_)
    for i in range(p):
        seen[i] = conf[i, ankles[0]] >= tracked and conf[i, ankles[1]] >= tracked
    n = min(int(seen.sum()), points.shape[0])
    q = np.empty((n, 3))
    c = np.empty(n)
    who = np.empty(n, np.int64)
    skip = int(seen.sum()) - n  # the first of them, when more than the ring holds
    u = 0
    for i in range(p):
        if seen[i]:
            if skip > 0:
                skip -= 1
                continue
            q[u] = positions[i, foot_joints[feet[i]]]
            c[u], who[u] = foot_heights[feet[i]], ids[i]
            u += 1
    ring_add(points, offsets, people, total, outer, count, q, c, who)
    return feet, n


@nb.njit(cache=True, nogil=True)
def place_frame(
    rows: np.ndarray, positions: np.ndarray, root_q: np.ndarray, feet: np.ndarray,
    foot_joints: np.ndarray, foot_heights: np.ndarray, use_plane: bool, up: np.ndarray,
    camera_height: float, rot: np.ndarray, world_q: np.ndarray, fx: float, fy: float,
    t_us: int, on_floor: bool, settings: np.ndarray, box: np.ndarray, has_size: np.ndarray,
    log_size: np.ndarray, size_var: np.ndarray, has_root: np.ndarray, root_x: np.ndarray,
    root_cov: np.ndarray, root_us: np.ndarray, root_outliers: np.ndarray,
    off_floor: np.ndarray, shown: np.ndarray, h_x: np.ndarray, h_dx: np.ndarray,
    h_t: np.ndarray, h_dt: np.ndarray, h_started: np.ndarray,
) -> tuple[np.ndarray, ...]:  # fmt: skip
    """``Tracker._place`` after the floor's evidence, for the tracks at rows (P,), in place
    on the track table: distance from the feet and the root filter (``place_tracks``), the
    root's height above the floor by its 1€ bank (h_x … h_started, ``one_euro_rows``; the
    unfiltered height where not on_floor), both frames (``floor_frames``), and the count of
    frames in a row too small for the floor (off_floor; ``TrackerOptions.off_floor_*``:
    reported rows stay shown until that count reaches its frames, new ones hide from the
    first; a frame in which more than half of the bodies measured are too small counts for
    none of them); a row not hidden is marked shown. settings (16,): size_sigma, size_drift,
    foot_sigma_px, foot_sigma_rel, contact_sigma, accel_sigma, gate, max_outliers,
    manoeuvre_s, initial_speed_sigma, uncertain_m, log off_floor_ratio, off_floor_frames,
    and the height 1€'s min_cutoff, beta, d_cutoff (``tracker._place_settings``). Returns
    the world and camera joints (P, J, 3), the roots' world rotations (P, 4), the floor
    position's sd (P,), the root states (P,) int8, the size factors (P,) and hidden (P,)."""
    s = settings
    size, root_w, x, cov, outlier, ratio = place_tracks(
        rows, positions, feet, foot_joints, foot_heights, use_plane, up, camera_height, rot, fx,
        fy, box, has_size, log_size, size_var, has_root, root_x, root_cov, root_us,
        root_outliers, t_us, on_floor, s[0], s[1], s[2], s[3], s[4], s[5], s[6], int(s[7]),
        s[8], s[9],
    )  # fmt: skip
    p = rows.shape[0]
    height = np.empty(p)
    if on_floor:
        filtered = one_euro_rows(rows, root_w[:, 1:2].copy(), t_us * 1e-6, h_x, h_dx, h_t, h_dt,
                                 h_started, s[13], s[14], s[15])  # fmt: skip
        height[:] = filtered[:, 0]
    else:
        height[:] = root_w[:, 1]
    world, camera, quat, sd, state = floor_frames(positions, size, x, height, rot,
                                                  camera_height, world_q, root_q, cov, outlier,
                                                  s[10])  # fmt: skip
    # Too small only beside others who fit: when most of the frame's bodies are too small,
    # the floor is what is wrong (a given plane off, or one not found yet), not the people.
    measured, small = 0, 0
    for u in range(p):
        measured += math.isfinite(ratio[u])
        small += ratio[u] < s[11]
    counts = 2 * small <= measured
    hidden = np.zeros(p, np.bool_)
    for u in range(p):
        k = rows[u]
        if ratio[u] < s[11]:
            if counts:
                off_floor[k] += 1
        elif math.isfinite(ratio[u]):
            off_floor[k] = 0
        hidden[u] = off_floor[k] >= (s[12] if shown[k] else 1)
        if not hidden[u]:
            shown[k] = True
    return world, camera, quat, sd, state, size, hidden


# --------------------------------------------------------------------------- lifecycle
TENTATIVE, ACTIVE, LOST = 0, 1, 2  # track states (``tracker``'s)


@nb.njit(cache=True, nogil=True)
def match_split(
    state: np.ndarray, last_us: np.ndarray, t_us: int, retention_s: float, coast_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """``Tracker._match``'s split of the tracks (state (N,) int8, last seen last_us (N,)) at
    t_us: which to keep (N,) bool (all but those lost for longer than retention_s), and, over
    the kept ones in order, each one's age (K,) seconds, those seen within coast_s or not
    lost (recent, indices into the kept) and those lost for longer (gone)."""
    n = state.shape[0]
    keep = np.empty(n, np.bool_)
    for i in range(n):
        keep[i] = state[i] != LOST or (t_us - last_us[i]) * 1e-6 <= retention_s
    k = int(keep.sum())
    age = np.empty(k)
    is_recent = np.empty(k, np.bool_)
    u = 0
    for i in range(n):
        if keep[i]:
            age[u] = (t_us - last_us[i]) * 1e-6
            is_recent[u] = state[i] != LOST or age[u] <= coast_s
            u += 1
    return keep, age, np.flatnonzero(is_recent), np.flatnonzero(~is_recent)


@nb.njit(cache=True, nogil=True)
def lifecycle_marks(
    det_of: np.ndarray, state: np.ndarray, ids: np.ndarray, tentative_lost: np.ndarray,
    last_us: np.ndarray, t_us: int, coast_s: float,
) -> np.ndarray:  # fmt: skip
    """``Tracker._lifecycle`` in place: tracks unseen this frame (det_of (N,) < 0) that were
    not lost become lost (one without an id, tentative_lost); returns which stay (N,) bool:
    all but the tentative ones lost for longer than coast_s."""
    n = state.shape[0]
    stay = np.empty(n, np.bool_)
    for i in range(n):
        if det_of[i] < 0 and state[i] != LOST:
            state[i] = LOST
            if ids[i] < 0:
                tentative_lost[i] = True
        stay[i] = not (tentative_lost[i] and (t_us - last_us[i]) * 1e-6 > coast_s)
    return stay


@nb.njit(cache=True, nogil=True)
def activate(
    seen: np.ndarray, hits: np.ndarray, state: np.ndarray, ids: np.ndarray, min_hits: int,
    first_frame: bool, next_id: int,
) -> int:  # fmt: skip
    """``Tracker._absorb``'s activation in place: each seen track (rows, in track order)
    that is tentative becomes active with min_hits hits (or on the tracker's first frame);
    each active one without an id gets the next, from next_id. Returns the next id after."""
    for u in range(seen.shape[0]):
        k = seen[u]
        if state[k] == TENTATIVE and (hits[k] >= min_hits or first_frame):
            state[k] = ACTIVE
        if state[k] == ACTIVE and ids[k] < 0:
            ids[k] = next_id
            next_id += 1
    return next_id
