"""Backward ray tracer of an unfocused plenoptic camera.

For each sensor pixel, ``rays_per_pixel`` samples are drawn: a jittered, stratified
sub-pixel position ``p`` and, independently stratified, a point ``x_ml`` on the microlens
whose micro-image ``p`` lies in (nearest scaled microlens centre). The microlens is focused
at infinity onto the sensor, so the ray reaching ``p`` through it travelled with slope
``sigma = (p - c) / f_mu`` (``c`` the microlens centre) and crossed the main-lens plane at
``A = x_ml - sigma l_i``; rays with ``|A| > D / 2`` are blocked (vignetting). In object space
(thin lens) the ray runs through ``-A`` at the lens and through the distorted conjugate
``P = -x_ml / M * (1 + k1 r^2 + k2 r^4)`` of ``x_ml`` on the nominal focal plane
(image-aligned frame). The pixel value is the mean radiance over the samples (blocked rays
count as zero). Point sources are integrated analytically per sub-pixel sample.

The light-field coordinates of a ray are ``(u, v) = A`` and ``(s, t) = x_ml`` (physical
camera frame, mm).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
import pandas as pd
from numba import njit, prange

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.simulate.geometry import Pose, Rig, micro_image_centres
from plenoptrack.simulate.scenes import KIND_NONE, KIND_PLANE, KIND_SPHERE, Parts

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0

# indices into the float parameter vector
(G_PP, G_CX, G_CY, G_FMU, G_LI, G_LO, G_M, G_DH, G_K, G_R, G_K1, G_K2, G_OX, G_OY,
 G_A1X, G_A1Y, G_A2X, G_A2Y, G_I00, G_I01, G_I10, G_I11, G_RHO, G_BG, G_HD) = range(25)
G_LEN = 25
# indices into the int parameter vector
I_W, I_LI0, I_LJ0, I_NLI, I_NLJ, I_M, I_SEED = range(7)


@njit(cache=True, inline="always")
def _mix(z):
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True, inline="always")
def _uniform(state):
    state = state + _GAMMA
    return state, np.float64(_mix(state) >> _S11) * _INV53


@njit(cache=True, inline="always")
def _nearest(fi, fj, a1x, a1y, a2x, a2y):
    """Nearest lattice node to fractional lattice coordinates (checks the cell corners)."""
    i0 = math.floor(fi)
    j0 = math.floor(fj)
    best = 1e300
    bi = 0
    bj = 0
    for di in range(2):
        for dj in range(2):
            ei = fi - (i0 + di)
            ej = fj - (j0 + dj)
            dx = ei * a1x + ej * a2x
            dy = ei * a1y + ej * a2y
            d2 = dx * dx + dy * dy
            if d2 < best:
                best = d2
                bi = i0 + di
                bj = j0 + dj
    return bi, bj, best


@njit(cache=True)
def _surface_hit(surf, ox, oy, oz, dx, dy, dz, tmin, tmax):
    """Nearest hit (t, radiance) of the camera-frame ray o + t d with the dot surface."""
    kind = int(surf[0])
    if kind == KIND_NONE:
        return np.inf, 0.0
    # camera -> target: q = Rt (p - T)
    px = ox - surf[10]
    py = oy - surf[11]
    pz = oz - surf[12]
    qx = surf[1] * px + surf[2] * py + surf[3] * pz
    qy = surf[4] * px + surf[5] * py + surf[6] * pz
    qz = surf[7] * px + surf[8] * py + surf[9] * pz
    ex = surf[1] * dx + surf[2] * dy + surf[3] * dz
    ey = surf[4] * dx + surf[5] * dy + surf[6] * dz
    ez = surf[7] * dx + surf[8] * dy + surf[9] * dz
    z0 = surf[13]
    rs = surf[14]
    t = np.inf
    if kind == KIND_PLANE:
        if abs(ez) < 1e-300:
            return np.inf, 0.0
        t = (z0 - qz) / ez
    else:
        zc = z0 + rs
        cx = qx
        cz = qz - zc
        if kind == KIND_SPHERE:
            cy = qy
            aa = ex * ex + ey * ey + ez * ez
            bb = cx * ex + cy * ey + cz * ez
            cc = cx * cx + cy * cy + cz * cz - rs * rs
        else:
            aa = ex * ex + ez * ez
            bb = cx * ex + cz * ez
            cc = cx * cx + cz * cz - rs * rs
        disc = bb * bb - aa * cc
        if disc < 0.0 or aa <= 0.0:
            return np.inf, 0.0
        t = (-bb - math.sqrt(disc)) / aa
    if not (t > tmin and t < tmax):
        return np.inf, 0.0
    hx = qx + t * ex
    hy = qy + t * ey
    hz = qz + t * ez
    if hx < surf[23] or hx > surf[24] or hy < surf[25] or hy > surf[26]:
        return np.inf, 0.0
    sp = surf[15]
    rd2 = surf[16] * surf[16]
    x0 = surf[17]
    y0 = surf[18]
    ic = round((hx - x0) / sp)
    jc = round((hy - y0) / sp)
    for di in range(-1, 2):
        for dj in range(-1, 2):
            i = ic + di
            j = jc + dj
            if i < surf[19] or i > surf[20] or j < surf[21] or j > surf[22]:
                continue
            nx = x0 + i * sp
            ny = y0 + j * sp
            if kind == KIND_PLANE:
                nz = z0
            else:
                q = rs * rs - nx * nx
                if kind == KIND_SPHERE:
                    q -= ny * ny
                if q < 0.0:
                    continue
                nz = z0 + rs - math.sqrt(q)
            d2 = (hx - nx) ** 2 + (hy - ny) ** 2 + (hz - nz) ** 2
            if d2 < rd2:
                return t, surf[27]
    return t, surf[28]


@njit(cache=True)
def _point_weight(g, pt, ppx, ppy, sgx, sgy, li, lj):
    """Irradiance (per unit power, times pixel area over aperture area) that point ``pt``
    delivers at sensor point ``p`` through lens ``(li, lj)``; 0 when it does not."""
    l_i = g[G_LI]
    l_o = g[G_LO]
    zz = pt[2]
    beta = l_o / (l_o + zz)
    b = 1.0 - beta
    a = -1.0 / g[G_M]
    qx = beta * pt[0] + b * sgx * l_i
    qy = beta * pt[1] + b * sgy * l_i
    qn = math.sqrt(qx * qx + qy * qy)
    k1 = g[G_K1]
    k2 = g[G_K2]
    r2 = g[G_R] * g[G_R]
    rho = qn / (a + b)
    gg = 1.0
    gr = 0.0
    if k1 != 0.0 or k2 != 0.0:
        for _ in range(20):
            gg = 1.0 + k1 * rho * rho / r2 + k2 * rho**4 / (r2 * r2)
            gr = 2.0 * k1 * rho / r2 + 4.0 * k2 * rho**3 / (r2 * r2)
            f = rho * (a * gg + b) - qn
            fp = a * gg + b + a * rho * gr
            if fp == 0.0:
                break
            step = f / fp
            rho -= step
            if abs(step) < 1e-14:
                break
        gg = 1.0 + k1 * rho * rho / r2 + k2 * rho**4 / (r2 * r2)
        gr = 2.0 * k1 * rho / r2 + 4.0 * k2 * rho**3 / (r2 * r2)
    if qn > 0.0:
        sx = qx / qn * rho
        sy = qy / qn * rho
    else:
        sx = 0.0
        sy = 0.0
    # the ray must cross the microlens plane inside lens (li, lj)
    fx = sx - g[G_OX]
    fy = sy - g[G_OY]
    fi = g[G_I00] * fx + g[G_I01] * fy
    fj = g[G_I10] * fx + g[G_I11] * fy
    ni, nj, _ = _nearest(fi, fj, g[G_A1X], g[G_A1Y], g[G_A2X], g[G_A2Y])
    if ni != li or nj != lj:
        return 0.0
    ax = sx - sgx * l_i
    ay = sy - sgy * l_i
    if ax * ax + ay * ay > g[G_DH] * g[G_DH]:
        return 0.0
    lr = a * (gg + rho * gr)
    lt = a * gg
    det = (lr * lt) / ((lr + b) * (lt + b))
    jac = (l_i / g[G_FMU]) ** 2 * abs(det)
    return jac * g[G_PP] * g[G_PP] / (math.pi * g[G_DH] * g[G_DH]) * pt[3]


@njit(cache=True, parallel=True)
def _render_rows(g, ip, row0, out, spheres, sph_ptr, sph_idx, points, pt_ptr, pt_idx, surf):
    """Render sensor rows ``row0 .. row0 + out.shape[0]`` into ``out`` (mean radiance)."""
    nrows = out.shape[0]
    w = ip[I_W]
    m = ip[I_M]
    n = m * m
    seed = np.uint64(ip[I_SEED])
    pp = g[G_PP]
    k = g[G_K]
    l_i = g[G_LI]
    l_o = g[G_LO]
    f_mu = g[G_FMU]
    dh2 = g[G_DH] * g[G_DH]
    inv_m = 1.0 / m
    have_surf = int(surf[0]) != KIND_NONE
    for rr in prange(nrows):
        row = row0 + rr
        perm = np.empty(n, np.int64)
        for col in range(w):
            pxc = (col - g[G_CX]) * pp
            pyc = (row - g[G_CY]) * pp
            # whole pixel in the dark gap between micro-images?
            fx = pxc / k - g[G_OX]
            fy = pyc / k - g[G_OY]
            _, _, d2 = _nearest(g[G_I00] * fx + g[G_I01] * fy, g[G_I10] * fx + g[G_I11] * fy,
                                g[G_A1X], g[G_A1Y], g[G_A2X], g[G_A2Y])
            dmin = math.sqrt(d2) * k - g[G_HD]
            if dmin > 0.0 and dmin * l_i / f_mu - g[G_RHO] > g[G_DH]:
                out[rr, col] = 0.0
                continue
            state = _mix(seed * _GAMMA + np.uint64(row * w + col) + np.uint64(1))
            for q in range(n):
                perm[q] = q
            for q in range(n - 1, 0, -1):
                state, u = _uniform(state)
                r = int(u * (q + 1))
                tmp = perm[q]
                perm[q] = perm[r]
                perm[r] = tmp
            acc = 0.0
            for kk in range(n):
                state, u1 = _uniform(state)
                state, u2 = _uniform(state)
                state, u3 = _uniform(state)
                state, u4 = _uniform(state)
                ppx = pxc + (((kk % m) + u1) * inv_m - 0.5) * pp
                ppy = pyc + (((kk // m) + u2) * inv_m - 0.5) * pp
                fx = ppx / k - g[G_OX]
                fy = ppy / k - g[G_OY]
                li, lj, _ = _nearest(g[G_I00] * fx + g[G_I01] * fy,
                                     g[G_I10] * fx + g[G_I11] * fy,
                                     g[G_A1X], g[G_A1Y], g[G_A2X], g[G_A2Y])
                cx = g[G_OX] + li * g[G_A1X] + lj * g[G_A2X]
                cy = g[G_OY] + li * g[G_A1Y] + lj * g[G_A2Y]
                sgx = (ppx - cx) / f_mu
                sgy = (ppy - cy) / f_mu
                ia = li - ip[I_LI0]
                ja = lj - ip[I_LJ0]
                lidx = -1
                if ia >= 0 and ia < ip[I_NLI] and ja >= 0 and ja < ip[I_NLJ]:
                    lidx = ia * ip[I_NLJ] + ja
                if lidx >= 0:
                    for e in range(pt_ptr[lidx], pt_ptr[lidx + 1]):
                        acc += _point_weight(g, points[pt_idx[e]], ppx, ppy, sgx, sgy, li, lj)
                # point on the microlens: stratum perm[kk] of the lattice cell, folded
                # into the lens's Voronoi cell
                q = perm[kk]
                ca = ((q % m) + u3) * inv_m - 0.5
                cb = ((q // m) + u4) * inv_m - 0.5
                oi, oj, _ = _nearest(ca, cb, g[G_A1X], g[G_A1Y], g[G_A2X], g[G_A2Y])
                ca -= oi
                cb -= oj
                xml = cx + ca * g[G_A1X] + cb * g[G_A2X]
                yml = cy + ca * g[G_A1Y] + cb * g[G_A2Y]
                ax = xml - sgx * l_i
                ay = yml - sgy * l_i
                if ax * ax + ay * ay > dh2:
                    continue
                rq = (xml * xml + yml * yml) / (g[G_R] * g[G_R])
                gd = 1.0 + g[G_K1] * rq + g[G_K2] * rq * rq
                px_ = -xml / g[G_M] * gd
                py_ = -yml / g[G_M] * gd
                dx = (px_ + ax) / l_o
                dy = (py_ + ay) / l_o
                best = np.inf
                rad = g[G_BG]
                if lidx >= 0:
                    dd = dx * dx + dy * dy + 1.0
                    for e in range(sph_ptr[lidx], sph_ptr[lidx + 1]):
                        sp = spheres[sph_idx[e]]
                        ocx = px_ - sp[0]
                        ocy = py_ - sp[1]
                        ocz = -sp[2]
                        bb = ocx * dx + ocy * dy + ocz
                        cc = ocx * ocx + ocy * ocy + ocz * ocz - sp[3] * sp[3]
                        disc = bb * bb - dd * cc
                        if disc < 0.0:
                            continue
                        t = (-bb - math.sqrt(disc)) / dd
                        if t > -l_o and t < best:
                            best = t
                            rad = sp[4]
                if have_surf:
                    t, r_s = _surface_hit(surf, px_, py_, 0.0, dx, dy, 1.0, -l_o, best)
                    if t < best:
                        best = t
                        rad = r_s
                acc += rad
            out[rr, col] = acc / n


# ------------------------------------------------------------------------ python side
@dataclass
class SimResult:
    """A simulated frame and its ground truth.

    Attributes
    ----------
    image : ndarray of float32, shape (H, W)
        Counts, indexed ``[row, column]`` (``[y_px, x_px]``). With noise: integers in
        ``[0, 2**bit_depth - 1]`` stored as float32; without: the noise-free expectation.
    truth : dict of DataFrame
        ``"micro_images"`` (see :func:`micro_image_centres`) and, by scene, ``"dots"``
        (``i, j, x_mm, y_mm, z_mm`` target frame), ``"spheres"`` (``x_mm, y_mm, z_mm,
        diameter_mm``), ``"points"`` (``x_mm, y_mm, z_mm, power``). Object tables also have
        the image-aligned camera-frame position ``x_cam_mm, y_cam_mm, z_cam_mm`` and the
        chief-ray (central-view) image: microlens-plane ``s_mm, t_mm`` and sensor
        ``x_px, y_px`` (``(s, t)`` scaled like the micro-image centres).
    camera : Camera
    meta : dict
        ``seed, rays_per_pixel, exposure, white_level_counts, gain_e_per_count,
        full_well_e, read_noise_e, bit_depth, noise, tilt_deg, translation_mm, seconds``.
    """

    image: np.ndarray
    truth: dict[str, pd.DataFrame]
    camera: Camera
    meta: dict[str, Any] = field(default_factory=dict)


def _params(rig: Rig, background: float) -> np.ndarray:
    g = np.zeros(G_LEN)
    inv = np.linalg.inv(rig.basis.T)  # frac = inv @ (x - o)
    g[G_PP] = rig.pixel_pitch
    g[G_CX], g[G_CY] = rig.centre_px
    g[G_FMU] = rig.f_mu
    g[G_LI] = rig.l_i
    g[G_LO] = rig.l_o
    g[G_M] = rig.M
    g[G_DH] = rig.aperture_radius
    g[G_K] = rig.scale
    g[G_R] = rig.half_diagonal
    g[G_K1] = rig.k1
    g[G_K2] = rig.k2
    g[G_OX], g[G_OY] = rig.offset
    g[G_A1X], g[G_A1Y] = rig.basis[0]
    g[G_A2X], g[G_A2Y] = rig.basis[1]
    g[G_I00], g[G_I01], g[G_I10], g[G_I11] = inv.ravel()
    g[G_RHO] = rig.cell_circumradius
    g[G_BG] = background
    g[G_HD] = rig.pixel_pitch / math.sqrt(2.0)
    return g


def _candidates(rig: Rig, lens_ij: np.ndarray, objs: np.ndarray, radius: np.ndarray):
    """CSR list (ptr, idx) per lens of the objects whose footprint can meet the bundle of
    rays through that lens (cone from the aperture through the lens cell)."""
    nl = len(lens_ij)
    if len(objs) == 0:
        return np.zeros(nl + 1, np.int64), np.zeros(0, np.int64)
    from scipy.spatial import cKDTree

    st = rig.lens_centres(lens_ij)
    pc = rig.conjugate(st)  # image-aligned nominal-plane conjugates of the lens centres
    # bound on |P(x_ml) - P(c)| over a cell: cell radius times the largest radial slope
    rmax2 = (1.5 * rig.half_diagonal) ** 2
    r2 = np.linspace(0.0, rmax2, 257)
    qq = r2 / rig.half_diagonal**2
    slope = np.maximum(np.abs(1 + rig.k1 * qq + rig.k2 * qq * qq),
                       np.abs(1 + 3 * rig.k1 * qq + 5 * rig.k2 * qq * qq))
    rho_p = rig.cell_circumradius / -rig.M * float(slope.max())
    pmax = float(np.hypot(pc[:, 0], pc[:, 1]).max())
    x, y, z = objs[:, 0], objs[:, 1], objs[:, 2]
    r = radius
    grow = 1.0 + z / rig.l_o
    zz = np.abs(z) + r
    reach = (r + rho_p * (1.0 + zz / rig.l_o) + rig.aperture_radius * zz / rig.l_o
             + pmax * r / rig.l_o)
    qr = reach / grow * 1.02 + 1e-6
    centres = np.column_stack([x, y]) / grow[:, None]
    tree = cKDTree(pc)
    hits = tree.query_ball_point(centres, qr)
    obj = np.concatenate([np.full(len(h), o, np.int64) for o, h in enumerate(hits)])
    lens = np.concatenate([np.asarray(h, np.int64) for h in hits])
    order = np.lexsort((obj, lens))
    lens, obj = lens[order], obj[order]
    ptr = np.zeros(nl + 1, np.int64)
    np.add.at(ptr, lens + 1, 1)
    return np.cumsum(ptr), obj


def _split_rays(rays_per_pixel: int) -> int:
    m = int(round(math.sqrt(rays_per_pixel)))
    if rays_per_pixel < 1 or m * m != rays_per_pixel:
        raise PlenoptrackError(
            f"rays_per_pixel must be a square number (1, 4, 16, 64, ...), got {rays_per_pixel}"
        )
    return m


def render_radiance(
    camera: Camera,
    scene: Any,
    *,
    rays_per_pixel: int = 64,
    seed: int = 0,
    tilt_deg: Sequence[float] = (0.0, 0.0),
    translation_mm: Sequence[float] = (0.0, 0.0, 0.0),
    progress: Callable[[int], None] | None = None,
    rows_per_chunk: int = 64,
) -> tuple[np.ndarray, dict[str, pd.DataFrame]]:
    """Noise-free relative irradiance image (1 = a pixel that sees radiance 1 through its
    whole aperture patch) and the scene's ground truth. See :func:`render`."""
    rig = Rig.from_camera(camera)
    pose = Pose(tuple(tilt_deg), tuple(translation_mm))
    m = _split_rays(int(rays_per_pixel))
    if not (isinstance(seed, (int, np.integer)) and 0 <= int(seed) < 2**62):
        raise PlenoptrackError(f"seed must be a non-negative integer, got {seed!r}")
    scenes = list(scene) if isinstance(scene, (list, tuple)) else [scene]
    if not scenes:
        raise PlenoptrackError("the scene is empty")
    parts = Parts()
    truth: dict[str, pd.DataFrame] = {"micro_images": micro_image_centres(camera)}
    for sc in scenes:
        if not hasattr(sc, "_parts"):
            raise PlenoptrackError(f"not a simulator scene: {type(sc).__name__}")
        sc._parts(rig, pose, parts)
        for key, df in sc._truth(rig, pose).items():
            truth[key] = pd.concat([truth[key], df], ignore_index=True) if key in truth else df
    spheres = (np.concatenate(parts.spheres) if parts.spheres else np.zeros((0, 5)))
    points = (np.concatenate(parts.points) if parts.points else np.zeros((0, 4)))
    surf = parts.surface if parts.surface is not None else np.zeros(30)

    i0, i1, j0, j1 = rig.lens_index_range(margin=2)
    ni, nj = i1 - i0 + 1, j1 - j0 + 1
    ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
    lens_ij = np.stack([ii.ravel(), jj.ravel()], axis=1)
    sph_ptr, sph_idx = _candidates(rig, lens_ij, spheres, spheres[:, 3])
    pt_ptr, pt_idx = _candidates(rig, lens_ij, points, np.zeros(len(points)))

    g = _params(rig, parts.background)
    ip = np.array([rig.width_px, i0, j0, ni, nj, m, int(seed)], dtype=np.int64)
    h, w = rig.height_px, rig.width_px
    out = np.empty((h, w), dtype=np.float32)
    spheres = np.ascontiguousarray(spheres, dtype=np.float64)
    points = np.ascontiguousarray(points, dtype=np.float64)
    surf = np.ascontiguousarray(surf, dtype=np.float64)
    step = max(1, int(rows_per_chunk))
    for r0 in range(0, h, step):
        r1 = min(h, r0 + step)
        _render_rows(g, ip, r0, out[r0:r1], spheres, sph_ptr, sph_idx, points, pt_ptr, pt_idx,
                     surf)
        if progress is not None:
            progress(r1 - r0)
    return out, truth


def render(
    camera: Camera,
    scene: Any,
    *,
    rays_per_pixel: int = 64,
    seed: int = 0,
    noise: bool = True,
    exposure: float = 0.7,
    tilt_deg: Sequence[float] = (0.0, 0.0),
    translation_mm: Sequence[float] = (0.0, 0.0, 0.0),
    progress: Callable[[int], None] | None = None,
    threads: int | None = None,
) -> SimResult:
    """Render a raw plenoptic frame of ``scene`` with ``camera``.

    Parameters
    ----------
    camera : Camera
        The rig (sensor, microlens array, main lens; see ``docs/conventions.md``).
    scene : scene or list of scenes
        :class:`White`, :func:`DotCard`, :class:`DotSurface`, :class:`SphereField`,
        :class:`PointSource`, or a list of them (target frame).
    rays_per_pixel : int
        Samples per pixel, a square number ``m * m``: an ``m x m`` jittered grid of
        sub-pixel positions, each paired (random permutation) with one stratum of an
        ``m x m`` jittered grid over the microlens cell.
    seed : int
        Seeds the jitter (per pixel, reproducible for any thread count) and the noise.
    noise : bool
        Add photon (Poisson on electrons) and read noise and quantise to the bit depth;
        False returns the noise-free expectation (clipped to the full scale).
    exposure : float
        Fraction of the full well a white pixel (radiance 1, unvignetted) collects.
    tilt_deg, translation_mm : sequence of float
        Pose of the target frame: ``p_cam = R_y(about_y) R_x(about_x) q + T`` with
        ``tilt_deg = (about_x, about_y)`` (see :class:`~plenoptrack.simulate.geometry.Pose`).
    progress : callable, optional
        Called with the number of sensor rows finished after each chunk.
    threads : int, optional
        Numba threads to use (default: all).

    Returns
    -------
    SimResult
        ``image`` in counts (float32, ``[row, column]``), ``truth`` tables, ``meta``.
    """
    if not (isinstance(exposure, (int, float)) and 0 < exposure <= 10 and math.isfinite(exposure)):
        raise PlenoptrackError(f"exposure must be a positive fraction of full well, got {exposure}")
    t0 = time.perf_counter()
    old = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        rad, truth = render_radiance(camera, scene, rays_per_pixel=rays_per_pixel, seed=seed,
                                     tilt_deg=tilt_deg, translation_mm=translation_mm,
                                     progress=progress)
    finally:
        numba.set_num_threads(old)
    sen = camera.sensor
    full = float(2**sen.bit_depth - 1)
    gain = float(sen.full_well_e) / full  # electrons per count
    img = rad  # converted in place, in row chunks (bounded temporary memory)
    e_per_rad = np.float32(exposure * sen.full_well_e)
    inv_gain = np.float32(1.0 / gain)
    rng = np.random.default_rng([int(seed), 0x5EED])
    step = max(1, 4_000_000 // max(1, img.shape[1]))
    for r0 in range(0, img.shape[0], step):
        blk = img[r0:r0 + step]
        electrons = blk * e_per_rad
        if noise:
            e = rng.poisson(electrons).astype(np.float32)
            if sen.read_noise_e > 0:
                e += rng.standard_normal(e.shape, dtype=np.float32) * np.float32(
                    sen.read_noise_e)
            blk[...] = np.clip(np.rint(e * inv_gain), 0, full)
        else:
            blk[...] = np.clip(electrons * inv_gain, 0, full)
    pose = Pose(tuple(tilt_deg), tuple(translation_mm))
    meta = {
        "seed": int(seed), "rays_per_pixel": int(rays_per_pixel), "exposure": float(exposure),
        "white_level_counts": float(exposure * sen.full_well_e / gain),
        "gain_e_per_count": gain, "full_well_e": float(sen.full_well_e),
        "read_noise_e": float(sen.read_noise_e), "bit_depth": int(sen.bit_depth),
        "noise": bool(noise), "tilt_deg": list(pose.tilt_deg),
        "translation_mm": list(pose.translation_mm),
        "seconds": time.perf_counter() - t0,
    }
    return SimResult(image=img, truth=truth, camera=camera, meta=meta)
