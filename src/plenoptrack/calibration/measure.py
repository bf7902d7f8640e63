"""Measuring the dot cards: dot observations of every target image, consistent indices.

:func:`measure_targets` decodes each target image, makes its perspective views, finds and
indexes the dots in every view (:func:`~plenoptrack.calibration.targets.detect_target`)
and calls :func:`reconcile_planes`, so that one physical dot has one ``(i, j)`` at every
depth; the per-dot tables of non-planar targets then give the known positions. For VDW it
also locates every dot in thin-lens object space from focal stacks
(:func:`~plenoptrack.calibration.measure_vdw.measure_stack_dots`). :func:`dot_table`
groups observations by physical dot into the padded arrays that triangulation takes.

Observation tables have one row per (image, view, dot), with the columns of
:func:`~plenoptrack.calibration.targets.detect_target` plus ``plane`` (index into the
target list) and ``file``; units as in ``docs/conventions.md``.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd

from plenoptrack.calibration.manifest import TargetImage
from plenoptrack.calibration.measure_vdw import measure_stack_dots
from plenoptrack.calibration.models.thinlens import ThinLensModel
from plenoptrack.calibration.targets import detect_target, observation_columns
from plenoptrack.camera import Camera
from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import read_image
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.lightfield.decode import decode_white
from plenoptrack.mla.grid import MicrolensGrid

__all__ = ["apply_dot_tables", "dot_keys", "dot_table", "measure_targets",
           "reconcile_planes"]


def measure_targets(
    targets: list[TargetImage],
    grid: MicrolensGrid,
    *,
    spacing_mm: float,
    camera: Camera | None = None,
    samples1d: int = DEFAULT_SAMPLES1D,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    origin_px: tuple[float, float] | None = None,
    centroid: str = "weighted",
    vdw: bool = False,
    progress=None,
) -> pd.DataFrame:
    """Dot observations of every target image, indices consistent across depths.

    ``white`` (flat field) is decoded once for all images; ``dark`` is subtracted from
    every target image and from the white image.

    Returns
    -------
    DataFrame
        The rows of :func:`~plenoptrack.calibration.targets.detect_target` for every
        image plus ``plane`` (index into ``targets``) and ``file``; ``attrs["skipped_views"]`` maps
        file name -> views without usable dots; with ``vdw`` also
        ``attrs["stack_dots"]``: focal-stack dot positions per plane (for VDW).
    """
    cam = camera if camera is not None else grid.camera
    parts, skipped, stacks = [], {}, []
    if white is not None:
        white = decode_white(white, grid, samples1d=samples1d, dark=dark)
    for k, tg in enumerate(targets):
        raw = read_image(tg.path) if tg.image is None else np.asarray(tg.image, np.float32)
        grid.check_image(raw, tg.path)
        lf = decode(raw, grid, samples1d=samples1d, white=white, dark=dark, camera=cam,
                    raw_path=tg.path)
        views = perspective_views(lf)
        z = tg.z_mm if tg.z_mm is not None else float(np.median(tg.dots.Z_mm))
        try:
            obs = detect_target(views, spacing_mm=spacing_mm, z_mm=z, origin_px=origin_px,
                                method=centroid)
        except PlenoptrackError as exc:
            raise PlenoptrackError(exc.reason, tg.path) from None
        skipped[tg.path.name] = obs.attrs.get("skipped_views", [])
        # kept until all images are done: the dots (the other columns follow from the
        # views' geometry, rebuilt once for all images below), a third of the table
        parts.append(({c: obs[c].to_numpy().copy() for c in _DOT_COLUMNS},
                      _geometry(views), z, tg.path.name))
        if vdw:
            stacks.append((k, views, None))
        # the image, its light field and views go before the next image is read (the
        # focal stacks of VDW keep the views)
        del raw, lf, views, obs
        if progress is not None:
            progress(1)
    obs = _observation_table(parts, spacing_mm)
    obs = _reconcile(obs, spacing_mm)  # the table is ours: no copy
    if any(tg.dots is not None for tg in targets):
        obs = apply_dot_tables(obs, targets, spacing_mm)
    obs.attrs["skipped_views"] = skipped
    if vdw:
        obs.attrs["stack_dots"] = _stack_dots(stacks, obs, cam)
    return obs


#: Columns of :func:`detect_target`'s table that measure_targets keeps per image.
_DOT_COLUMNS = ("view", "i", "j", "row", "col")


def _geometry(views):
    """The views' geometry without their images (for the columns that follow from it)."""
    return replace(views, images=np.empty((views.n_views, 0, 0), dtype=np.float32))


def _observation_table(parts: list, spacing_mm: float) -> pd.DataFrame:
    """The observation table of every image from the dots ``parts`` (columns of
    :data:`_DOT_COLUMNS`, views' geometry, depth, file name per image), written image by
    image into the columns of the whole table (the dots of each image are dropped as
    they are used)."""
    total = sum(len(p[0]["view"]) for p in parts)
    out: dict[str, np.ndarray] = {}
    at = 0
    for k in range(len(parts)):
        dots, geom, z, name = parts[k]
        parts[k] = None
        n = len(dots["view"])
        c = observation_columns(geom, dots["view"], dots["i"], dots["j"], dots["row"],
                                dots["col"], spacing_mm=spacing_mm, z_mm=z)
        c["plane"] = np.full(n, k, dtype=np.int64)
        c["file"] = np.empty(n, dtype=object)
        c["file"][:] = name  # one reference to one str (np.full would make n of them)
        for col, a in c.items():
            if col not in out:
                out[col] = np.empty(total, dtype=a.dtype)
            out[col][at:at + n] = a
        at += n
        del dots, c
    return pd.DataFrame(out, copy=False)


def reconcile_planes(obs: pd.DataFrame, spacing_mm: float) -> pd.DataFrame:
    """Make the grid indices of all target planes refer to the same physical dots.

    Each plane's origin dot is the one imaged nearest the sensor centre; when the card's
    image drifts between depths (camera tilt, off-axis traverse) that can be a different
    physical dot. Planes are walked outwards from the one in the middle of the depth
    range; the centre-view image of the reference origin is predicted at the next plane
    (scaled about the image centre by the change of lattice spacing for the first step,
    then extrapolated linearly in Z from the two previous planes), and that plane's
    indices are shifted so the dot nearest the prediction becomes (0, 0). This assumes the
    drift between neighbouring planes is below half a dot spacing on the first step and
    smooth after it (true for a traverse along the viewing direction with planes a few mm
    apart).
    """
    return _reconcile(obs.copy(), spacing_mm)


def _reconcile(obs: pd.DataFrame, spacing_mm: float) -> pd.DataFrame:
    """:func:`reconcile_planes` in place: ``obs`` is changed and returned."""
    planes = np.sort(obs.plane.unique())
    if len(planes) < 2:
        return obs
    info = {}
    for k in planes:
        c = obs[(obs.plane == k) & (obs.du_px == 0) & (obs.dv_px == 0)]
        a = np.column_stack([np.ones(len(c)), c.i, c.j])
        near = (np.abs(c.i) <= 4) & (np.abs(c.j) <= 4)
        use = near.to_numpy() if near.sum() >= 6 else np.ones(len(c), bool)
        coef = np.linalg.lstsq(a[use], c[["s_mm", "t_mm"]].to_numpy()[use], rcond=None)[0]
        z = float(c.Z_mm.median())
        info[k] = (z, coef)  # coef rows: origin, d/di, d/dj (s, t mm)
    zs = np.array([info[k][0] for k in planes])
    ref = planes[int(np.argmin(np.abs(zs - np.median(zs))))]
    order_up = [k for k in planes[np.argsort(zs)] if info[k][0] > info[ref][0]]
    order_dn = [k for k in planes[np.argsort(-zs)] if info[k][0] < info[ref][0]]
    centre_st = np.zeros(2)  # the s, t origin is the optical axis (microlens plane centre)
    for chain in (order_up, order_dn):
        hist = [(info[ref][0], info[ref][1][0])]  # (z, s-t position of the reference origin)
        prev = ref
        for k in chain:
            z, coef = info[k]
            if len(hist) >= 2:
                (z1, p1), (z2, p2) = hist[-2], hist[-1]
                pred = p2 + (p2 - p1) * (z - z2) / (z2 - z1) if z2 != z1 else p2
            else:
                sc = (np.linalg.norm(coef[1:], axis=1).mean()
                      / np.linalg.norm(info[prev][1][1:], axis=1).mean())
                pred = centre_st + (hist[-1][1] - centre_st) * sc
            ij = np.linalg.solve(coef[1:].T, pred - coef[0])
            di, dj = (int(np.rint(q)) for q in ij)
            if di or dj:
                m = obs.plane == k
                obs.loc[m, "i"] -= di
                obs.loc[m, "j"] -= dj
            hist.append((z, coef[0] + di * coef[1] + dj * coef[2]))
            prev = k
    obs["X_mm"] = obs.i * float(spacing_mm)
    obs["Y_mm"] = obs.j * float(spacing_mm)
    return obs



def apply_dot_tables(obs: pd.DataFrame, targets: list[TargetImage],
                     spacing_mm: float) -> pd.DataFrame:
    """Replace (X, Y, Z) by the per-dot tables of non-planar targets
    (:attr:`TargetImage.dots`; rows of dots a table does not list are dropped). Returns a
    new table; ``obs`` is left as it was."""
    obs = obs.copy()
    for k, tg in enumerate(targets):
        if tg.dots is None:
            continue
        m = obs.plane == k
        known = tg.dots.set_index(["i", "j"])[["X_mm", "Y_mm", "Z_mm"]]
        keys = pd.MultiIndex.from_arrays([obs.loc[m, "i"], obs.loc[m, "j"]])
        have = keys.isin(known.index)
        idx = obs.index[m][have]
        obs.loc[idx, ["X_mm", "Y_mm", "Z_mm"]] = known.loc[keys[have]].to_numpy()
        obs = obs.drop(index=obs.index[m][~have])
    return obs.reset_index(drop=True)


def dot_keys(obs: pd.DataFrame) -> np.ndarray:
    """One key per physical dot ``(plane, i, j)`` of each observation, ordered as the
    triples: one integer (N,) (mixed radix), or the triples (N, 3) where the index ranges
    are too wide for one."""
    cols = [obs[c].to_numpy().astype(np.int64) for c in ("plane", "i", "j")]
    if not len(obs):
        return np.zeros(0, dtype=np.int64)
    spans = [int(a.max()) - int(a.min()) + 1 for a in cols]
    if float(np.prod(spans, dtype=float)) >= 2.0**62:
        return np.column_stack(cols)
    key = np.zeros(len(obs), dtype=np.int64)
    for a, span in zip(cols, spans, strict=True):
        key = key * span + (a - a.min())
    return key


def dot_table(obs: pd.DataFrame, min_views: int = 5
              ) -> tuple[list[tuple[int, int, int]], np.ndarray, np.ndarray, np.ndarray]:
    """Group observations by physical dot seen in at least ``min_views`` views: ``keys``
    (list of (plane, i, j), sorted), truth ``(P, 3)`` (known X, Y, Z, mm, of the dot's
    first observation), and padded ``uv``, ``st`` ``(P, V, 2)`` arrays (mm; NaN where
    missing; columns: the views present, in increasing order), as triangulation takes
    them."""
    view = obs.view.to_numpy()
    views = np.unique(view)
    col = np.full(views.max() + 1, -1, dtype=np.int64)
    col[views] = np.arange(len(views))
    cols = [obs[c].to_numpy().astype(np.int64) for c in ("plane", "i", "j")]
    key = dot_keys(obs)
    _, first, inv, counts = np.unique(key, axis=0 if key.ndim == 2 else None,
                                      return_index=True, return_inverse=True,
                                      return_counts=True)
    inv = inv.ravel()
    good = counts >= min_views
    pid = np.where(good, np.cumsum(good) - 1, -1)
    rows = np.flatnonzero(good[inv])
    p = pid[inv[rows]]
    v = col[view[rows]]
    n_dots = int(good.sum())
    uv = np.full((n_dots, len(views), 2), np.nan)
    st = np.full_like(uv, np.nan)
    uv[p, v] = obs[["u_mm", "v_mm"]].to_numpy()[rows]
    st[p, v] = obs[["s_mm", "t_mm"]].to_numpy()[rows]
    head = first[good]
    keys = list(zip(*(a[head].tolist() for a in cols), strict=True))
    truth = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float)[head]
    return keys, truth, uv, st


# ----------------------------------------------------------------------------- helpers


def _stack_dots(stacks, obs, cam) -> pd.DataFrame:
    """Thin-lens (x, y, z) of every dot from focal stacks (VDW input), per plane."""
    lens = cam.optics
    out = []
    for k, views, _ in stacks:
        o = obs[obs.plane == k]
        centre = o[(o.du_px == 0) & (o.dv_px == 0)]
        # thin-lens depth of the card from its disparity (identity-pose thin lens)
        tl = ThinLensModel(lens, np.zeros(3), np.zeros(3),
                           np.array([[-1.0, 1.0], [-1.0, 1.0], [-40.0, 40.0]]))
        z_guess = _thin_depth(tl, o)
        d = measure_stack_dots(views, centre, lens=lens, z_guess_mm=z_guess)
        d = d.merge(centre[["i", "j", "X_mm", "Y_mm", "Z_mm"]], on=["i", "j"], how="inner")
        d["plane"] = k
        out.append(d)
    return pd.concat(out, ignore_index=True)


def _thin_depth(tl: ThinLensModel, o: pd.DataFrame) -> float:
    """Median thin-lens depth of the 9 dots seen in the most views, mm."""
    _, _, uv, st = dot_table(o)
    best = np.argsort(-np.isfinite(st[..., 0]).sum(axis=1), kind="stable")[:9]
    b = tl.triangulate_many(uv[best], st[best], reject=False)
    return float(np.median(b.xyz[:, 2]))
