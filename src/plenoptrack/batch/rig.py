"""What every frame of a batch shares, loaded once: grid, calibration, optics, background.

:class:`BatchInputs` names the files and parameters of a batch (small and plain: it is
what the client sends to each worker); :func:`load_rig` loads and decodes them into a
:class:`Rig` -- the microlens grid, the calibration, the camera, the background decoded
once (:func:`plenoptrack.lightfield.decode.decode_white`) and the dark frame -- and
:meth:`Rig.locate` runs one frame through the same steps as ``plenoptrack locate``
(:func:`plenoptrack.locate.pipeline.frame_views`, then
:func:`~plenoptrack.locate.pipeline.locate_views` or
:func:`~plenoptrack.locate.focus.locate_focus`): the same particles, without decoding
the background again for every frame.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.defaults import LOCATE_METHODS
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.locate.params import FocusParams, LocateParams

__all__ = ["BatchInputs", "Rig", "load_rig"]


@dataclass(frozen=True)
class BatchInputs:
    """The files and parameters every frame of a batch is located with.

    Attributes
    ----------
    mla, calibration : str
        Microlens grid (MLA JSON) and calibration (CAL JSON), absolute paths.
    method : str
        ``perspective`` or ``focus`` (:data:`plenoptrack.defaults.LOCATE_METHODS`).
    params : LocateParams or FocusParams
        The method's parameters (optics left unset are the camera's).
    camera, background, dark : str or None
        Camera TOML overriding the files' optics; background (flat-field) image the views
        are divided by; dark frame subtracted from every frame and from the background.
    """

    mla: str
    calibration: str
    method: str = LOCATE_METHODS[0]
    params: LocateParams | FocusParams | None = None
    camera: str | None = None
    background: str | None = None
    dark: str | None = None

    def files(self) -> dict[str, str | None]:
        """The input files by role (``mla``, ``calibration``, ``camera``, ``background``,
        ``dark``)."""
        return {"mla": self.mla, "calibration": self.calibration, "camera": self.camera,
                "background": self.background, "dark": self.dark}

    def method_params(self) -> LocateParams | FocusParams:
        """``params``, or the method's defaults; checked."""
        if self.method not in LOCATE_METHODS:
            raise ParameterError("method", f"must be one of {', '.join(LOCATE_METHODS)}, "
                                 f"got {self.method!r}")
        p = self.params
        if p is None:
            p = FocusParams() if self.method == "focus" else LocateParams()
        want = FocusParams if self.method == "focus" else LocateParams
        if not isinstance(p, want):
            raise ParameterError("params", f"--method {self.method} takes {want.__name__}, "
                                 f"got {type(p).__name__}")
        p.validate()
        return p


@dataclass
class Rig:
    """The loaded inputs of a batch (:func:`load_rig`), reused for every frame.

    Attributes
    ----------
    grid : MicrolensGrid
    calibration : CalibrationFile
    camera : Camera
        The optics used (``--camera``, else the calibration's, else the MLA file's).
    background : WhiteField or None
        The background decoded once, with the method's ``samples1d``.
    dark : ndarray (H, W) or None
    method : str
    params : LocateParams or FocusParams
        With the optics resolved from the camera (perspective method).
    dtypes : dict or None
        Column dtypes of the last particles table located (the empty table of a chunk
        whose every frame failed gets them; float64 before any frame is located).
    """

    grid: Any
    calibration: Any
    camera: Any
    background: Any
    dark: np.ndarray | None
    method: str
    params: LocateParams | FocusParams
    dtypes: dict[str, Any] | None = None

    def empty_table(self) -> pd.DataFrame:
        """A particles table without rows, with the method's columns and dtypes."""
        dt = self.dtypes or {}
        return pd.DataFrame({c: pd.Series([], dtype=dt.get(c, "float64"))
                             for c in self.columns})

    @property
    def columns(self) -> list[str]:
        """The particle columns of the method (a chunk whose every frame failed has them,
        with no rows)."""
        if self.method == "focus":
            from plenoptrack.locate.focus import FOCUS_COLUMNS

            return list(FOCUS_COLUMNS)
        from plenoptrack.locate.pipeline import PARTICLE_COLUMNS

        return list(PARTICLE_COLUMNS)

    def locate(self, image: np.ndarray, path: str | None = None
               ) -> tuple[pd.DataFrame, dict[str, Any]]:
        """Particles of one raw frame, and its counts and seconds.

        Parameters
        ----------
        image : ndarray (H, W)
            Raw frame, ``[y_px, x_px]`` counts.
        path : str, optional
            Its file, for messages.

        Returns
        -------
        particles : DataFrame
            The particles table of ``plenoptrack locate`` (target frame, mm).
        info : dict
            ``n_particles``, ``n_images`` (particle images, perspective method),
            ``t_views_s`` (decode and views), ``t_locate_s`` and ``warning`` (the first
            warning of the frame, or "").

        Raises
        ------
        PlenoptrackError
            The frame does not fit the grid, or cannot be located.
        """
        from plenoptrack.locate.pipeline import frame_views

        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            views = frame_views(image, self.grid, samples1d=self.params.samples1d,
                                camera=self.camera, background=self.background,
                                dark=self.dark, raw_path=path)
            t1 = time.perf_counter()
            if self.method == "focus":
                from plenoptrack.locate.focus import locate_focus

                res = locate_focus(views, self.calibration, params=self.params)
                n_images = -1
            else:
                from plenoptrack.locate.pipeline import locate_views

                res = locate_views(views, self.calibration.model, params=self.params)
                n_images = int(res.info.n_images)
        t2 = time.perf_counter()
        self.dtypes = res.particles.dtypes.to_dict()
        warn = next((str(w.message).splitlines()[0] for w in caught
                     if issubclass(w.category, UserWarning)), "")
        return res.particles, {"n_particles": len(res.particles), "n_images": n_images,
                               "t_views_s": t1 - t0, "t_locate_s": t2 - t1, "warning": warn}


def load_rig(inputs: BatchInputs, *, decode_background: bool = True) -> Rig:
    """Load the grid, the calibration and the optics, and decode the background once.

    Parameters
    ----------
    inputs : BatchInputs
    decode_background : bool
        False: read and check the background, but do not decode it (the client's check of
        the inputs before the workers load them).

    Returns
    -------
    Rig

    Raises
    ------
    PlenoptrackError
        A file is missing or invalid, the files disagree (grid fingerprint, optics,
        image size), or there are no optics to locate particles with; a
        :class:`~plenoptrack.errors.ParameterError` for an impossible parameter.
    """
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.camera import Camera, choose_camera
    from plenoptrack.io import read_image
    from plenoptrack.lightfield.decode import check_camera_matches, decode_white
    from plenoptrack.mla.grid import MicrolensGrid

    params = inputs.method_params()
    grid = MicrolensGrid.load(inputs.mla)
    cal = CalibrationFile.load(inputs.calibration, grid)
    explicit = Camera.from_toml(inputs.camera) if inputs.camera is not None else None
    cam, src = choose_camera(explicit, [(cal.camera, inputs.calibration),
                                        (grid.camera, inputs.mla)],
                             explicit_source=inputs.camera)
    check_camera_matches(grid, cam, src)
    if cam is None:
        raise PlenoptrackError("no camera description: give --camera CAMERA.toml, or use a "
                               "calibration or MLA file made with one", inputs.mla)
    if isinstance(params, LocateParams):
        try:
            params = params.with_optics(cam)
        except ParameterError as exc:
            raise ParameterError(exc.parameter, exc.detail, src) from None
    dark = None
    if inputs.dark is not None:
        dark = read_image(inputs.dark)
        grid.check_image(dark, inputs.dark)
    bg = None
    if inputs.background is not None:
        bg = read_image(inputs.background, keep_counts=True)
        grid.check_image(bg, inputs.background)
        if decode_background:
            bg = decode_white(bg, grid, samples1d=params.samples1d, dark=dark,
                              white_path=inputs.background,
                              dark_path=inputs.dark)
        else:
            bg = None
    return Rig(grid=grid, calibration=cal, camera=cam, background=bg, dark=dark,
               method=inputs.method, params=params)


def absolute(path: str | Path | None) -> str | None:
    """``path`` made absolute (the workers may run elsewhere), or None."""
    return None if path is None else str(Path(path).resolve())
