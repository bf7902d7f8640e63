"""The run manifest of a batch (``OUTDIR/manifest.json``): what the results were made from.

It records the inputs (path, size in bytes and SHA-256 of the MLA, calibration, camera,
background and dark files), the frame list (source, count, SHA-256 of its ``frame`` and
``file`` columns), the method and every one of its parameters, the chunk size the parts
are cut by, and one entry per run (start, end, workers, scheduler, counts, package
versions).

Its **identity** (:func:`identity`) is the SHA-256 of the inputs' checksums, the frame
list's checksum, the method and the parameters: every part written carries it, and a run
into a folder whose manifest has another identity is refused (:class:`ManifestMismatch`)
-- the results of one folder always come from one set of inputs and parameters. Paths
are not part of it (a data folder may move between runs); file contents are.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
from dataclasses import asdict, is_dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from plenoptrack.errors import PlenoptrackError

__all__ = ["FORMAT", "MANIFEST", "VERSION", "ManifestMismatch", "build_manifest",
           "differences", "file_record", "identity", "open_manifest", "package_versions",
           "plain_params", "record_run"]

FORMAT = "plenoptrack.batch"
VERSION = 1
#: The manifest's file name in the output folder.
MANIFEST = "manifest.json"
_PACKAGES = ("numpy", "scipy", "pandas", "pyarrow", "numba", "dask", "distributed",
             "scikit-image", "scikit-learn", "tifffile")


class ManifestMismatch(PlenoptrackError):
    """A batch into a folder that holds the results of other inputs or parameters.

    Attributes
    ----------
    differences : list of (name, there, here)
        What differs: ``params.<field>`` for a parameter, ``method``, ``inputs.<role>``
        for a file's contents, ``frames`` for the frame list, ``chunk``.
    """

    def __init__(self, differences: list[tuple[str, Any, Any]], path: str | os.PathLike):
        self.differences = differences
        shown = "; ".join(f"{n}: {_short(a)} there, {_short(b)} here"
                          for n, a, b in differences[:4])
        more = f"; and {len(differences) - 4} more" if len(differences) > 4 else ""
        super().__init__(f"the folder holds a batch made with other inputs or parameters "
                         f"({shown}{more}); use another output folder, or the same "
                         f"inputs and parameters to resume", path)


def _short(v: Any) -> str:
    if isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v):
        return f"sha256 {v[:12]}"
    if isinstance(v, list):
        return " ".join(_short(x) for x in v)
    return "none" if v is None else str(v)


def _plain(v: Any) -> Any:
    """JSON-ready: tuples as lists, non-finite floats as strings ("inf", "nan")."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if hasattr(v, "item") and not isinstance(v, str):  # numpy scalar
        return _plain(v.item())
    return v


def plain_params(params: Any) -> dict[str, Any]:
    """Every field of a parameters dataclass as JSON-ready values."""
    if not is_dataclass(params):
        raise TypeError(f"expected a parameters dataclass, got {type(params).__name__}")
    return _plain(asdict(params))


def file_record(path: str | os.PathLike | None) -> dict[str, Any] | None:
    """``path`` (absolute), ``size`` (bytes) and ``sha256`` of a file, or None.

    Raises
    ------
    PlenoptrackError
        When the file does not exist.
    """
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise PlenoptrackError("no such file", p)
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
    return {"path": str(p.resolve()), "size": p.stat().st_size, "sha256": h.hexdigest()}


def package_versions() -> dict[str, str]:
    """Versions of Python, plenoptrack and the numerical packages a result depends on."""
    from importlib.metadata import PackageNotFoundError, version

    import plenoptrack

    out = {"python": platform.python_version(), "plenoptrack": plenoptrack.__version__}
    for name in _PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


def build_manifest(*, frames_source: dict[str, Any], n_frames: int, frames_sha256: str,
                   files: dict[str, str | None], method: str, params: Any,
                   optics: dict[str, float] | None, chunk: int) -> dict[str, Any]:
    """A new manifest (no run recorded yet).

    Parameters
    ----------
    frames_source : dict
        How the frame list was given (``kind``: csv / folder / glob / files, ``source``).
    n_frames : int
    frames_sha256 : str
        :func:`plenoptrack.batch.frames.frames_digest` of the list.
    files : dict
        Input file by role (``mla``, ``calibration``, ``camera``, ``background``,
        ``dark``), None where not given.
    method : str
    params : LocateParams or FocusParams
        As given (optics unset = the camera's).
    optics : dict or None
        The optics used (main-lens focal length mm, f-number, magnification).
    chunk : int
        Frames per part.
    """
    doc = {
        "format": FORMAT, "version": VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "inputs": {role: file_record(p) for role, p in files.items()},
        "frames": {**frames_source, "count": int(n_frames), "sha256": frames_sha256},
        "method": method, "params": plain_params(params),
        "optics": _plain(optics) if optics else None,
        "chunk": int(chunk), "runs": [],
    }
    doc["identity"] = identity(doc)
    return doc


def identity(manifest: dict[str, Any]) -> str:
    """SHA-256 of what the results depend on: the inputs' contents, the frame list, the
    method and its parameters (module docstring)."""
    key = {"inputs": {r: (None if v is None else v["sha256"])
                      for r, v in manifest["inputs"].items()},
           "frames": manifest["frames"]["sha256"], "method": manifest["method"],
           "params": manifest["params"]}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def differences(old: dict[str, Any], new: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """What makes two manifests' results differ: ``(name, old value, new value)``."""
    out: list[tuple[str, Any, Any]] = []
    if old.get("method") != new["method"]:
        out.append(("method", old.get("method"), new["method"]))
    else:
        op, np_ = old.get("params", {}), new["params"]
        for k in sorted(set(op) | set(np_)):
            if op.get(k) != np_.get(k):
                out.append((f"params.{k}", op.get(k), np_.get(k)))
    for role in sorted(set(old.get("inputs", {})) | set(new["inputs"])):
        a, b = old.get("inputs", {}).get(role), new["inputs"].get(role)
        sa, sb = (None if a is None else a["sha256"]), (None if b is None else b["sha256"])
        if sa != sb:
            out.append((f"inputs.{role}", sa, sb))
    of, nf = old.get("frames", {}), new["frames"]
    if of.get("sha256") != nf["sha256"]:
        out.append(("frames", f"{of.get('count')} frames", f"{nf['count']} frames"
                    + (" (other names)" if of.get("count") == nf["count"] else "")))
    return out


def open_manifest(outdir: str | os.PathLike, new: dict[str, Any], *,
                  chunk_given: bool) -> dict[str, Any]:
    """The manifest a run continues: the folder's own when it matches ``new``, else
    ``new`` (a folder without a manifest).

    A folder whose manifest has the same identity is resumed with its chunk size
    (``chunk_given``: the caller asked for a chunk size; another one than the folder's
    is refused, since its parts are cut by it).

    Raises
    ------
    ManifestMismatch
        The folder holds results of other inputs or parameters.
    PlenoptrackError
        The manifest is unreadable or of another format.
    """
    from plenoptrack.io import read_json

    path = Path(outdir) / MANIFEST
    if not path.exists():
        return new
    old = read_json(path)
    if not isinstance(old, dict) or old.get("format") != FORMAT:
        raise PlenoptrackError(f"not a {FORMAT} manifest", path)
    if old.get("version") != VERSION:
        raise PlenoptrackError(f"manifest version {old.get('version')} is not supported "
                               f"(this release reads version {VERSION})", path)
    if old.get("identity") != identity(old):
        raise PlenoptrackError("the manifest was edited (its identity does not match its "
                               "contents)", path)
    diff = differences(old, new)
    if diff:
        raise ManifestMismatch(diff, path)
    if chunk_given and int(old["chunk"]) != int(new["chunk"]):
        raise ManifestMismatch([("chunk", old["chunk"], new["chunk"])], path)
    # inputs may have moved: keep the paths of this run
    old["inputs"] = new["inputs"]
    old["frames"] = {**old["frames"], **{k: v for k, v in new["frames"].items()
                                          if k in ("kind", "source")}}
    return old


def record_run(outdir: str | os.PathLike, manifest: dict[str, Any],
               run: dict[str, Any]) -> None:
    """Write the manifest with ``run`` as its latest run entry (replacing an entry with
    the same ``id``), atomically."""
    from plenoptrack.io import write_json

    runs = [r for r in manifest.get("runs", []) if r.get("id") != run.get("id")]
    manifest["runs"] = [*runs, _plain(run)]
    write_json(Path(outdir) / MANIFEST, manifest)
