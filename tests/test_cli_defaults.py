"""The command line repeats no library default: every ``locate`` option that sets a
:class:`LocateParams` field has the field's name (through ``OPTION_OF``), default and
help; errors that name a parameter are printed with its option; shared defaults and
method lists come from :mod:`plenoptrack.defaults`; the command line starts without the
numerical libraries."""

from __future__ import annotations

import math
import subprocess
import sys
import typing
from dataclasses import fields

import pytest
import typer
from _cli import fails

from plenoptrack.cli import app
from plenoptrack.cli.common import flag_of as common_flag_of
from plenoptrack.cli.locate import FOCUS_OPTION_OF, OPTION_OF, cli_error
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.locate.params import HELP, LocateParams

#: LocateParams fields with no option (tuned constants of the pipeline's rules)
NO_OPTION = {"add_radius_px", "max_rounds", "add_rms_factor", "depth_margin",
             "min_deblended_fraction", "inconsistent_factor", "inconsistent_floor_pitch",
             "ghost_fraction", "ghost_deblended_fraction", "duplicate_fraction",
             "duplicate_floor_px", "duplicate_rms_factor"}
#: locate options that set no LocateParams field (inputs, outputs, the method)
NOT_PARAMS = {"raw", "mla", "calibration", "out", "method", "background", "dark", "camera",
              "images_out", "plot"}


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


def test_locate_options_have_the_library_names_defaults_and_help():
    opts = {p.name: p for p in _command("locate").params}
    defaults = LocateParams()
    names = {f.name for f in fields(LocateParams)}
    # every field is either an option or one of the listed internal parameters
    assert set(OPTION_OF) | NO_OPTION == names and not set(OPTION_OF) & NO_OPTION
    # every option is a field or one of the listed inputs / outputs
    assert set(opts) == set(OPTION_OF.values()) | set(FOCUS_OPTION_OF.values()) | NOT_PARAMS
    for field_name, option in OPTION_OF.items():
        p = opts[option]
        default = tuple(p.default) if isinstance(p.default, list) else p.default
        assert _same(default, getattr(defaults, field_name)), (option, default)
        assert p.help == HELP[field_name], option
        assert common_flag_of(field_name, OPTION_OF) in p.opts, (field_name, p.opts)
    assert set(HELP) == names and all(HELP.values())


def test_method_lists_and_samples_default_are_defined_once():
    from plenoptrack.calibration.models.registry import METHODS
    from plenoptrack.defaults import (
        CALIBRATION_METHODS,
        CENTROID_METHODS,
        DEFAULT_SAMPLES1D,
        SIZE_METHODS,
    )
    from plenoptrack.locate import segment, shape

    assert set(METHODS) == set(CALIBRATION_METHODS)
    opts = {p.name: p.default for p in _command("locate").params}
    assert opts["samples1d"] == DEFAULT_SAMPLES1D == LocateParams().samples1d
    fit = {p.name: p.default for p in _command("calibrate", "fit").params}
    assert fit["samples1d"] == DEFAULT_SAMPLES1D and fit["method"] == CALIBRATION_METHODS[0]
    # the stages' own lists agree with the shared ones the parameters are checked against
    assert tuple(shape.METHODS) == SIZE_METHODS and shape.DEFAULT_METHOD == SIZE_METHODS[0]
    assert set(typing.get_args(segment.Centroid)) == set(CENTROID_METHODS)
    assert LocateParams().centroid == CENTROID_METHODS[0]


def test_parameter_errors_are_printed_with_their_option():
    e = ParameterError("radii_mm", "must satisfy 0 <= MIN < MAX, got (2.0, 1.0)")
    assert str(e) == "radii_mm must satisfy 0 <= MIN < MAX, got (2.0, 1.0)"
    assert isinstance(e, PlenoptrackError)
    assert str(cli_error(e)) == "--radii must satisfy 0 <= MIN < MAX, got (2.0, 1.0)"
    assert str(cli_error(e, "raw.tif")) == ("raw.tif: --radii must satisfy 0 <= MIN < MAX, "
                                            "got (2.0, 1.0)")
    # a parameter without an option keeps its name; other errors pass unchanged
    assert str(cli_error(ParameterError("ghost_fraction", "must lie in 0 .. 1, got 2"))) \
        == "ghost_fraction must lie in 0 .. 1, got 2"
    assert str(cli_error(PlenoptrackError("bad", "a.json"), "raw.tif")) == "a.json: bad"
    assert common_flag_of("threshold_window_px", OPTION_OF) == "--threshold-window"
    assert common_flag_of("split_merged", OPTION_OF) == "--split-merged"
    assert common_flag_of("ghost_fraction", OPTION_OF) == "ghost_fraction"  # no option
    assert common_flag_of("spacing_mm") == "--spacing-mm"  # a verb without a table


@pytest.mark.parametrize(("args", "message"), [
    (["--eccentricity", "0.5", "0.2"], "--eccentricity must satisfy 0 <= MIN < MAX <= 1"),
    (["--radii", "1", "0.5"], "--radii must satisfy 0 <= MIN < MAX"),
    (["--threshold-window", "2"], "--threshold-window must be >= 3"),
    (["--min-views", "1"], "--min-views must be >= 2"),
    (["--f-number", "-2"], "--f-number must be positive"),
    (["--centroid", "peak"], "--centroid must be one of weighted, binary"),
    (["--size-method", "area"], "--size-method must be one of contrast, otsu"),
    (["--z-lim", "3", "-3"], "--z-lim must satisfy MIN < MAX"),
])
def test_bad_option_values(tmp_path, capsys, args, message):
    """Checked before any file is read: one line naming the option, exit code 2."""
    line = fails(capsys, "locate", tmp_path / "raw.tif", "-m", tmp_path / "mla.json", "-c",
                 tmp_path / "cal.json", "-o", tmp_path / "p.csv", *args, match=message)
    assert line.startswith(f"error: {message}"), line


def test_the_command_line_starts_without_numerical_libraries():
    code = ("import sys, plenoptrack.cli, plenoptrack.cli.locate, plenoptrack.locate.params; "
            "print(sorted(m for m in ('numpy', 'pandas', 'numba', 'scipy') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]", out


def test_focus_options_have_the_library_defaults():
    """--method focus: every option sets a FocusParams field and defaults to it; those it
    shares with the perspective method have one default."""
    from plenoptrack.locate.params import FocusParams

    opts = {p.name: p for p in _command("locate").params}
    d = FocusParams()
    names = {f.name for f in fields(FocusParams)}
    assert set(FOCUS_OPTION_OF) <= names
    for field_name, option in FOCUS_OPTION_OF.items():
        want = getattr(d, field_name)
        got = opts[option].default
        assert (tuple(got) if isinstance(want, tuple) and got is not None else got) == want, \
            field_name
