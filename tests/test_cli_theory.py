"""The theory verb and the CLI's error contract."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from plenoptrack.simulate import seed_camera


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plenoptrack", *args], capture_output=True,
                          text=True, timeout=120)


def test_theory_json_from_options():
    r = run("theory", "--focal-length-mm", "105", "--magnification", "-0.35",
            "--microlens-pitch-mm", "0.077", "--microlens-focal-length-mm", "0.308",
            "--pixel-pitch-mm", "0.0055", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for key in ("dof_mm", "dz_mm", "dx_mm", "z_near_mm", "z_far_mm", "l_o_mm", "l_i_mm"):
        assert key in d
    assert d["dof_mm"] == pytest.approx(70.9, abs=0.06)  # seed Table 1, M = 0.35
    assert d["dx_mm"] == pytest.approx(0.220, abs=1e-3)
    assert d["l_o_mm"] == pytest.approx(405, abs=0.5)


def test_theory_from_camera_file_with_override(tmp_path):
    p = tmp_path / "cam.toml"
    p.write_text(seed_camera().to_toml())
    a = json.loads(run("theory", "--camera", str(p), "--json").stdout)
    b = json.loads(run("theory", "--camera", str(p), "--magnification", "-0.25",
                       "--json").stdout)
    assert a["dof_mm"] == pytest.approx(34.6, abs=0.06)
    assert b["dof_mm"] == pytest.approx(140.4, abs=0.06)
    assert a["micro_image_diameter_px"] == pytest.approx(9.333, abs=1e-3)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["theory", "--magnification", "-0.5"], "theory needs --focal-length-mm"),
        (["theory", "--focal-length-mm", "105", "--magnification", "0.5",
          "--microlens-pitch-mm", "0.077", "--microlens-focal-length-mm", "0.308",
          "--pixel-pitch-mm", "0.0055"], "must be negative"),
        (["theory", "--camera", "absent.toml"], "absent.toml: no such file"),
        (["theory", "--bogus"], "No such option"),
        (["theory", "--magnification", "abc"], "Invalid value"),
    ],
)
def test_errors_are_one_line_exit_2(args, fragment):
    r = run(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0]
    assert "Traceback" not in r.stderr


def test_console_script_and_help():
    r = run("--help")
    assert r.returncode == 0 and "theory" in r.stdout


OPTICS = ("--focal-length-mm", "105", "--microlens-pitch-mm", "0.077",
          "--microlens-focal-length-mm", "0.308", "--pixel-pitch-mm", "0.0055")


def test_theory_range_json_matches_single_points_and_seed_table1(tmp_path):
    png = tmp_path / "theory.png"
    r = run("theory", *OPTICS, "--magnification", "-0.25", "-0.75", "--n", "11", "--json",
            "--plot", str(png))
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert [round(x["magnification"], 3) for x in rows] == pytest.approx(
        [-0.25 - 0.05 * k for k in range(11)])
    single = json.loads(run("theory", *OPTICS, "--magnification", "-0.35", "--json").stdout)
    assert rows[2]["dof_mm"] == pytest.approx(single["dof_mm"], rel=1e-12)
    assert rows[2]["dof_mm"] == pytest.approx(70.9, abs=0.06)  # seed Table 1, M = 0.35
    assert rows[0]["dof_mm"] == pytest.approx(140.4, abs=0.06)  # M = 0.25
    dz = [x["dz_mm"] for x in rows]
    dx = [x["dx_mm"] for x in rows]
    assert all(a > b for a, b in zip(dz, dz[1:], strict=False))
    assert all(a > b for a, b in zip(dx, dx[1:], strict=False))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_theory_list_by_repeated_option_and_table():
    r = run("theory", *OPTICS, "--magnification", "-0.35", "--magnification", "-0.5")
    assert r.returncode == 0, r.stderr
    assert "70.9" in r.stdout and "34.6" in r.stdout and "154.00" in r.stdout
    bad = run("theory", *OPTICS, "--magnification", "-0.35", "--n", "5")
    assert bad.returncode == 2 and "--n needs exactly two" in bad.stderr
