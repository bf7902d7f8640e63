"""Figure: the real letters refocused without optics, at three shifts, K = 1 and K = 4.

Data: ``../shared/data/cwi-letters-rect`` (a real rectangular-MLA camera, 1280 x 960 8-bit
raw, white and dark frames; micro-images ~48 px across). The microlens grid is calibrated
from the white image minus the dark frame, as ``plenoptrack mla calibrate WHITE --dark
DARK -o mla.json`` does, with no camera; the raw frame is decoded with the white image and
dark frame (``samples1d = 41``: 1313 views, reaching 20.4 px of the 24.1 px cell radius)
and refocused by pixel-unit shift (``docs/conventions.md``, "Refocusing in pixel
units"). The middle shift is where the views agree best on the letters (least variance
across shifted views); the outer two are 2.5 either side of it. Top row: K = 1 (one
pixel per microlens, 25 x 18 px); bottom row: the same planes supersampled K = 4
(97 x 69 px). The script prints the sharpness (Tenengrad) of the letter region over a
sweep of shifts and the refocus times, and saves them to
``benchmarks/results/letters_refocus.json``.

Run: ``python benchmarks/make_letters_figure.py [--data DIR] [-o docs/images/letters_refocus.png]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from plenoptrack.io import read_image
from plenoptrack.lightfield import decode, perspective_views, refocus
from plenoptrack.mla import calibrate_white

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "cwi-letters-rect"
SHIFTS = (-3.0, -0.5, 2.0)
SAMPLES1D = 41
REGION_X_PX = (400.0, 1060.0)  # the letters, in micro-image-centre sensor px
REGION_Y_PX = (100.0, 870.0)


def tenengrad(img: np.ndarray) -> float:
    """Mean squared Sobel gradient of a NaN-free image (interior pixels)."""
    from scipy import ndimage

    f = img.astype(float)
    g2 = ndimage.sobel(f, 1) ** 2 + ndimage.sobel(f, 0) ** 2
    return float(g2[1:-1, 1:-1].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("-o", "--out", type=Path, default=REPO / "docs" / "images" /
                    "letters_refocus.png")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = args.data
    white = read_image(d / "letters_ULF_M1_white.png")
    dark = read_image(d / "letters_ULF_M1_dark.png")
    grid = calibrate_white(white, dark=dark)
    print(f"grid: {grid.layout}, {grid.n_lenses} lenses, pitch {grid.pitch_px:.3f} px, "
          f"cell radius {grid.radius_px:.2f} px")
    lf = decode(read_image(d / "letters_ULF_M1.png"), grid, samples1d=SAMPLES1D,
                white=white, dark=dark)
    v = perspective_views(lf)
    print(f"{v.n_views} views of {v.shape[1]} x {v.shape[0]} px")
    fig, axes = plt.subplots(2, len(SHIFTS), figsize=(3.4 * len(SHIFTS), 5.6))
    for row, k in enumerate((1, 4)):
        refocus(v, shift_px=0.0, supersample=k)  # compile / warm up
        for col, s in enumerate(SHIFTS):
            t0 = time.perf_counter()
            img = refocus(v, shift_px=s, supersample=k)
            dt = time.perf_counter() - t0
            geo = v.geometry(k)
            st = geo["step_px"]
            x = geo["x0_px"] + np.arange(img.shape[1]) * st
            y = geo["y0_px"] + np.arange(img.shape[0]) * st
            sub = img[np.ix_((y >= REGION_Y_PX[0]) & (y <= REGION_Y_PX[1]),
                             (x >= REGION_X_PX[0]) & (x <= REGION_X_PX[1]))]
            print(f"K = {k}, shift_px = {s:+.1f}: {img.shape[1]} x {img.shape[0]} px, "
                  f"{dt * 1e3:.1f} ms, Tenengrad of the letters {tenengrad(sub):.4f}")
            ax = axes[row, col]
            cmap = plt.get_cmap("gray").copy()
            cmap.set_bad("black")
            lo, hi = np.nanpercentile(img, [1, 99])
            ax.imshow(img, cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest",
                      extent=(x[0] - st / 2, x[-1] + st / 2, y[-1] + st / 2, y[0] - st / 2))
            ax.set_title(f"shift_px = {s:+.1f}, K = {k}", fontsize=10)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle("Real letters (cwi-letters-rect) refocused without optics", fontsize=11)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    _sweep(v)


def _letters(v, img: np.ndarray, k: int) -> np.ndarray:
    geo = v.geometry(k)
    st = geo["step_px"]
    x = geo["x0_px"] + np.arange(img.shape[1]) * st
    y = geo["y0_px"] + np.arange(img.shape[0]) * st
    return img[np.ix_((y >= REGION_Y_PX[0]) & (y <= REGION_Y_PX[1]),
                      (x >= REGION_X_PX[0]) & (x <= REGION_X_PX[1]))]


def _sweep(v) -> None:
    """Focus of the letter region over shifts -2.5 .. 2.5 (step 0.5), K = 1 and 4, and the
    refocus time (median of 10 warm calls); saved as JSON."""
    sys.path.insert(0, str(Path(__file__).parent))
    from _results import save, table

    shifts = np.arange(-2.5, 2.51, 0.5)
    rows, curves, times = [], {}, {}
    for k in (1, 4):
        f = np.array([tenengrad(_letters(v, refocus(v, shift_px=float(s), supersample=k), k))
                      for s in shifts])
        curves[k] = (f / f.max()).round(4).tolist()
        dts = []
        for _ in range(10):
            t0 = time.perf_counter()
            refocus(v, shift_px=0.0, supersample=k)
            dts.append(time.perf_counter() - t0)
        times[k] = float(np.median(dts))
        rows.append([k, float(shifts[int(np.argmax(f))]), round(times[k] * 1e3, 2)])
    save("letters_refocus", title="Refocusing the real letters without optics (K = 1, 4)",
         script="benchmarks/make_letters_figure.py",
         tables=[table("Peak of the letter region's Tenengrad focus over shift -2.5 .. 2.5 "
                       "(step 0.5); refocus time of one plane (median of 10 warm calls)",
                       ["K", "peak shift_px", "ms per plane"], rows),
                 table("Focus of the letter region (Tenengrad, relative to its peak)",
                       ["shift_px", "K = 1", "K = 4"],
                       [[float(s), a, b] for s, a, b in zip(shifts, curves[1], curves[4],
                                                             strict=True)])],
         notes=[f"{v.n_views} views (samples1d = {SAMPLES1D}) of {v.shape[1]} x "
                f"{v.shape[0]} px; grid from the white image minus the dark frame, no "
                "camera"])
    print(f"focus peaks: {rows}")


if __name__ == "__main__":
    main()
