"""Are the pipeline's results unchanged? Bit-for-bit check of a refactoring (issue 11).

Runs the command-line tool, as a user does, on the benchmark rigs and writes every result
(calibrations, particle and particle-image tables, views, refocused images, focal stacks)
to ``--out``, with a ``manifest.json`` of their SHA-256 digests. Run it before and after a
change, then ``--compare BEFORE AFTER``: every file must be identical (JSON files are
compared without their volatile keys: creation time, package version, seconds).

The rigs (made once with the command-line tool and cached in ``--data``; the inputs are
the same files for both runs):

* ``small``: 1600 x 1064 px hexagonal MLA rotated 0.3 deg, distortion k1 = 0.05, 11 dot
  cards tilted (3, -2) deg over Z = -10..10 mm; calibrated with each method
  (``dlfc``, ``vdw``, ``thinlens``); a sparse (40) and a dense (400) sphere frame located
  with the DLFC, with and without deblending, binary centroids; views, refocus, focal stack;
* ``rect``: 1200 x 900 px rectangular MLA rotated -0.4 deg, 50 mm f/2.8 main lens, DLFC;
  40 spheres;
* ``seed`` (``--full``): the seed's 6600 x 4400 px sensor, k1 = 0.05, tilted cards
  (4 rays per pixel), DLFC; 500 spheres (4 rays per pixel).

The simulated images themselves are also re-made in ``--out`` for the small rig and
hashed, so a change to the simulator shows too.

Usage::

    python benchmarks/check_identical.py --out /tmp/before [--full]
    python benchmarks/check_identical.py --out /tmp/after [--full]
    python benchmarks/check_identical.py --compare /tmp/before /tmp/after
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

DATA = Path(os.environ.get("PLENOPTRACK_CHECK_DATA", "/tmp/plenoptrack_check_data"))
VOLATILE = {"created", "plenoptrack", "version_info", "seconds", "elapsed_s", "t_s",
            "machine"}
TILT = ["--tilt-deg", "3", "-2"]


def _cli() -> list[str]:
    exe = shutil.which("plenoptrack")
    return [exe] if exe else [sys.executable, "-m", "plenoptrack"]


def run(args: list[str], cwd: Path) -> None:
    t = time.perf_counter()
    r = subprocess.run(_cli() + args, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed in {cwd}:\n{r.stderr[-3000:]}")
    print(f"  {time.perf_counter() - t:6.1f} s  {' '.join(args)[:110]}", flush=True)


def rig_inputs(name: str, data: Path) -> list[list[str]]:
    """Commands that make the rig's inputs (camera, white, cards, frames) in ``data``."""
    if name == "small":
        cam = ["simulate", "camera", "--preset", "small", "--rotation-deg", "0.3",
               "--distortion-k1", "0.05", "-o", "cam.toml"]
        rays_cards, frames = "16", [("sparse", "40", "16"), ("dense", "400", "4")]
    elif name == "rect":
        cam = ["simulate", "camera", "--preset", "small", "--layout", "rect",
               "--rotation-deg", "-0.4", "--width-px", "1200", "--height-px", "900",
               "--focal-length-mm", "50", "--f-number", "2.8", "-o", "cam.toml"]
        rays_cards, frames = "16", [("sparse", "40", "16")]
    else:
        cam = ["simulate", "camera", "--preset", "seed", "--distortion-k1", "0.05",
               "-o", "cam.toml"]
        rays_cards, frames = "4", [("s500", "500", "4")]
    steps = [cam,
             ["simulate", "white", "--camera", "cam.toml", "-o", "white.tif"],
             ["simulate", "targets", "--camera", "cam.toml", "-o", "targets", "--z-mm",
              "-10", "10", "--planes", "11", "--spacing-mm", "0.8", "--dot-diameter-mm",
              "0.4", "--rays-per-pixel", rays_cards, *TILT]]
    for label, n, rays in frames:
        steps.append(["simulate", "particles", "--camera", "cam.toml", "-n", n,
                      "--diameter-mm", "0.5", "1.0", "--z-lim", "-8", "8", "--seed", "7",
                      "--rays-per-pixel", rays, *TILT, "-o", f"{label}.tif"])
    return steps


def results(name: str, data: Path, out: Path) -> list[list[str]]:
    """Commands whose outputs are compared (paths in ``out`` are absolute)."""
    o = str(out)
    methods = ["dlfc", "vdw", "thinlens"] if name == "small" else ["dlfc"]
    cmds = [["mla", "calibrate", "white.tif", "--camera", "cam.toml", "-o", f"{o}/mla.json"]]
    for m in methods:
        cmds.append(["calibrate", "fit", "targets/targets.csv", "-m", f"{o}/mla.json",
                     "--spacing-mm", "0.8", "--white", "white.tif", "--method", m,
                     "-o", f"{o}/cal_{m}.json", "--report", f"{o}/report_{m}"])
    frames = {"small": ["sparse", "dense"], "rect": ["sparse"], "seed": ["s500"]}[name]
    for f in frames:
        base = ["locate", f"{f}.tif", "-m", f"{o}/mla.json", "-c", f"{o}/cal_dlfc.json",
                "--background", "white.tif"]
        cmds.append(base + ["-o", f"{o}/{f}.csv", "--images", f"{o}/{f}_images.csv"])
        if name == "small":
            cmds.append(base + ["--no-deblend", "--centroid", "binary",
                                "-o", f"{o}/{f}_nodeblend_binary.csv"])
    if name == "small":
        cmds += [
            ["calibrate", "check", f"{o}/cal_dlfc.json", "targets/card_z+00.00mm.tif",
             "--z-mm", "0", "-m", f"{o}/mla.json", "--white", "white.tif",
             "-o", f"{o}/check_z0.csv"],
            ["views", "sparse.tif", "-m", f"{o}/mla.json", "--white", "white.tif",
             "-o", f"{o}/views"],
            ["refocus", "sparse.tif", "-m", f"{o}/mla.json", "--white", "white.tif",
             "--alpha", "1.02", "--supersample", "2", "-o", f"{o}/refocus_alpha.tif"],
            ["focal-stack", "sparse.tif", "-m", f"{o}/mla.json", "--white", "white.tif",
             "-c", f"{o}/cal_dlfc.json", "--z-min", "-4", "--z-max", "4", "--n", "5",
             "-o", f"{o}/stack.tif"],
        ]
    return cmds


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def digest(path: Path, out: Path) -> str:
    """SHA-256 of a result file; the run's own folder ``out`` (recorded in JSON files and
    TIFF descriptions) is replaced by a placeholder, so two runs into different folders
    compare equal."""
    root = str(out.resolve())
    if path.suffix == ".json":
        text = json.dumps(_strip(json.loads(path.read_text().replace(root, "<OUT>"))),
                          sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()
    if path.suffix in (".tif", ".tiff"):
        import tifffile

        h = hashlib.sha256()
        with tifffile.TiffFile(path) as tf:
            for page in tf.pages:
                h.update(page.asarray().tobytes())
                h.update((page.description or "").replace(root, "<OUT>").encode())
        return h.hexdigest()
    return hashlib.sha256(path.read_bytes().replace(root.encode(), b"<OUT>")).hexdigest()


def make(out: Path, data: Path, rigs: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for name in rigs:
        d = data / name
        marker = d / "inputs.done"
        if not marker.exists():
            d.mkdir(parents=True, exist_ok=True)
            print(f"[{name}] making the inputs in {d}")
            for step in rig_inputs(name, d):
                run(step, d)
            marker.write_text("ok\n")
        o = out / name
        o.mkdir(exist_ok=True)
        print(f"[{name}] results -> {o}")
        for cmd in results(name, d, o.resolve()):
            run(cmd, d)
    # the simulator itself: the small rig's white image and sparse frame made again
    sim = out / "simulated"
    sim.mkdir(exist_ok=True)
    for step in rig_inputs("small", sim)[:2] + [rig_inputs("small", sim)[3]]:
        run(step, sim)
    write_manifest(out)


def write_manifest(out: Path) -> None:
    files = sorted(p for p in out.rglob("*") if p.is_file() and p.name != "manifest.json")
    manifest = {str(p.relative_to(out)): digest(p, out) for p in files}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(f"{len(manifest)} files -> {out / 'manifest.json'}")


def compare(a: Path, b: Path) -> int:
    ma = json.loads((a / "manifest.json").read_text())
    mb = json.loads((b / "manifest.json").read_text())
    bad = 0
    for k in sorted(set(ma) | set(mb)):
        if ma.get(k) != mb.get(k):
            bad += 1
            print(f"DIFFERS: {k}" if k in ma and k in mb else
                  f"ONLY IN {'before' if k in ma else 'after'}: {k}")
    print(f"{len(set(ma) & set(mb))} files compared, {bad} differ")
    return 1 if bad else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--full", action="store_true", help="also the 29 MP seed rig")
    ap.add_argument("--compare", type=Path, nargs=2, metavar=("BEFORE", "AFTER"))
    ap.add_argument("--rehash", type=Path, metavar="OUT",
                    help="rewrite OUT/manifest.json from the files in OUT")
    a = ap.parse_args()
    if a.compare:
        raise SystemExit(compare(*a.compare))
    if a.rehash:
        write_manifest(a.rehash)
        return
    if a.out is None:
        ap.error("--out or --compare is required")
    make(a.out, a.data, ["small", "rect"] + (["seed"] if a.full else []))


if __name__ == "__main__":
    main()
