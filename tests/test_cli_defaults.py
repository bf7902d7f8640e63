"""The command line repeats no library default: every ``locate`` option that sets a
:class:`LocateParams` field has the field's default; shared defaults and method lists
come from :mod:`plenoptrack.defaults`."""

from __future__ import annotations

import math
from dataclasses import fields

import typer

from plenoptrack.cli import app
from plenoptrack.locate.perspective import LocateParams

#: CLI option name -> LocateParams field, where they differ
RENAMED = {"z_lim": "z_lim_mm", "radii": "radii_mm", "threshold_window": "threshold_window_px"}


def _command(*path: str):
    cmd = typer.main.get_command(app)
    for p in path:
        cmd = cmd.commands[p]
    return cmd


def _same(a, b) -> bool:
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isinf(a):
        return a == b
    return a == b


def test_locate_options_have_the_library_defaults():
    opts = {p.name: p for p in _command("locate").params}
    defaults = LocateParams()
    checked = 0
    for f in fields(LocateParams):
        name = next((k for k, v in RENAMED.items() if v == f.name), f.name)
        if name not in opts:
            continue  # internal parameters (add_radius_px, max_rounds) have no option
        default = opts[name].default
        if isinstance(default, list):
            default = tuple(default)
        assert _same(default, getattr(defaults, f.name)), (name, default)
        checked += 1
    assert checked >= 16


def test_method_list_and_samples_default_are_defined_once():
    from plenoptrack.calibration.registry import METHODS
    from plenoptrack.defaults import CALIBRATION_METHODS, DEFAULT_SAMPLES1D

    assert set(METHODS) == set(CALIBRATION_METHODS)
    opts = {p.name: p.default for p in _command("locate").params}
    assert opts["samples1d"] == DEFAULT_SAMPLES1D == LocateParams().samples1d
    fit = {p.name: p.default for p in _command("calibrate", "fit").params}
    assert fit["samples1d"] == DEFAULT_SAMPLES1D and fit["method"] == CALIBRATION_METHODS[0]
