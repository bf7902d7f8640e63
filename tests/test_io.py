"""Image reading/validation and atomic writes."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import tifffile
from PIL import Image

from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import atomic_path, read_image, read_json, write_json, write_table, write_tiff


@pytest.mark.parametrize("dtype, vmax", [(np.uint8, 255), (np.uint16, 4095), (np.uint16, 65535)])
def test_integer_tiffs_read_as_counts(tmp_path, dtype, vmax):
    arr = (np.arange(120).reshape(10, 12) * (vmax // 119)).astype(dtype)
    p = tmp_path / "a.tif"
    tifffile.imwrite(p, arr)
    out = read_image(p)
    assert out.dtype == np.float32 and out.shape == (10, 12)
    np.testing.assert_array_equal(out, arr.astype(np.float32))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_keep_counts_returns_integer_images_as_stored(tmp_path, dtype):
    """``keep_counts``: 8- and 16-bit frames as stored (for the decoding to sample without
    a float copy), other types float32 as without it."""
    arr = np.random.default_rng(1).integers(0, np.iinfo(dtype).max, (9, 11)).astype(dtype)
    tifffile.imwrite(tmp_path / "a.tif", arr)
    out = read_image(tmp_path / "a.tif", keep_counts=True)
    assert out.dtype == dtype and out.flags.c_contiguous
    np.testing.assert_array_equal(out, arr)
    tifffile.imwrite(tmp_path / "f.tif", arr.astype(np.float32))
    assert read_image(tmp_path / "f.tif", keep_counts=True).dtype == np.float32
    tifffile.imwrite(tmp_path / "i.tif", arr.astype(np.int32))
    assert read_image(tmp_path / "i.tif", keep_counts=True).dtype == np.float32


def test_png_8_and_16_bit(tmp_path):
    a8 = np.random.default_rng(0).integers(0, 255, (9, 7), dtype=np.uint8)
    Image.fromarray(a8).save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), a8)
    a16 = np.random.default_rng(0).integers(0, 65535, (9, 7)).astype(np.uint16)
    Image.fromarray(a16).save(tmp_path / "b.png")
    np.testing.assert_array_equal(read_image(tmp_path / "b.png"), a16)


def test_rgb_is_converted_with_a_warning(tmp_path):
    rgb = np.zeros((6, 5, 3), np.uint8)
    rgb[..., 1] = 200
    Image.fromarray(rgb).save(tmp_path / "c.png")
    with pytest.warns(UserWarning, match="colour image"):
        out = read_image(tmp_path / "c.png")
    np.testing.assert_allclose(out, 0.587 * 200, rtol=1e-5)


def test_truncated_and_corrupt_files_are_refused(tmp_path):
    arr = np.random.default_rng(0).integers(0, 65535, (64, 64)).astype(np.uint16)
    p = tmp_path / "t.tif"
    tifffile.imwrite(p, arr)
    data = p.read_bytes()
    (tmp_path / "trunc.tif").write_bytes(data[: len(data) // 3])
    (tmp_path / "junk.tif").write_bytes(b"this is not a tiff" * 10)
    Image.fromarray((arr >> 8).astype(np.uint8)).save(tmp_path / "p.png")
    png = (tmp_path / "p.png").read_bytes()
    (tmp_path / "trunc.png").write_bytes(png[: len(png) // 2])
    for name in ("trunc.tif", "junk.tif", "trunc.png"):
        with pytest.raises(PlenoptrackError, match="cannot read image") as exc:
            read_image(tmp_path / name)
        assert name in str(exc.value)


def test_nan_missing_and_stack_are_refused(tmp_path):
    f = np.ones((5, 5), np.float32)
    f[2, 2] = np.nan
    tifffile.imwrite(tmp_path / "nan.tif", f)
    with pytest.raises(PlenoptrackError, match="NaN/Inf"):
        read_image(tmp_path / "nan.tif")
    with pytest.raises(PlenoptrackError, match="no such file"):
        read_image(tmp_path / "absent.tif")
    tifffile.imwrite(tmp_path / "stack.tif", np.ones((4, 5, 5), np.uint16),
                     photometric="minisblack")
    with pytest.raises(PlenoptrackError, match="single 2-D"):
        read_image(tmp_path / "stack.tif")


def test_npy_without_pickle(tmp_path):
    np.save(tmp_path / "a.npy", np.arange(12.0).reshape(3, 4))
    assert read_image(tmp_path / "a.npy")[2, 3] == 11
    np.save(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(PlenoptrackError):
        read_image(tmp_path / "o.npy")


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    p = tmp_path / "out.json"
    write_json(p, {"a": 1})
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert read_json(p) == {"a": 1}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.json"]
    with pytest.raises(ValueError):
        write_json(p, {"a": float("nan")})
    assert read_json(p) == {"a": 1}


def test_tables_and_tiffs(tmp_path):
    df = pd.DataFrame({"x_mm": [1.0, 2.0], "n": [3, 4]})
    write_table(tmp_path / "t.csv", df)
    write_table(tmp_path / "t.parquet", df)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "t.csv"), df)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "t.parquet"), df)
    stack = np.random.default_rng(0).random((3, 4, 5)).astype(np.float32)
    write_tiff(tmp_path / "s.tif", stack)
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "s.tif"), stack)
    with pytest.raises(PlenoptrackError, match="output folder does not exist"):
        write_table(tmp_path / "nope" / "t.csv", df)


@pytest.mark.parametrize("kind", ["plain", "compressed", "big-endian", "npy"])
def test_mapped_and_decoded_files_give_the_same_pixels(tmp_path, kind):
    """Plain files are mapped copy-on-write (writing to the image leaves the file as it
    was); compressed and big-endian ones are decoded; all give the stored values in
    native byte order."""
    img = np.random.default_rng(3).random((40, 60)).astype(np.float32) * 1000
    path = tmp_path / ("f.npy" if kind == "npy" else "f.tif")
    if kind == "npy":
        np.save(path, img)
    else:
        tifffile.imwrite(path, img, compression="zlib" if kind == "compressed" else None,
                         byteorder=">" if kind == "big-endian" else "<")
    before = path.read_bytes()
    out = read_image(path)
    assert out.dtype == np.float32 and out.dtype.isnative and out.flags.writeable
    np.testing.assert_array_equal(out, img)
    assert isinstance(out.base, np.memmap) == (kind in ("plain", "npy"))
    out[:] = -1.0  # a mapped image is private to this process
    assert path.read_bytes() == before
    np.testing.assert_array_equal(read_image(path), img)


def test_files_that_cannot_be_mapped_are_decoded(tmp_path, monkeypatch):
    """A file system that refuses memory maps (some network and FUSE mounts): the file is
    decoded into memory instead."""
    img = np.arange(48, dtype=np.float32).reshape(6, 8)
    tifffile.imwrite(tmp_path / "f.tif", img)
    np.save(tmp_path / "f.npy", img)

    def refuse(*args, **kwargs):
        raise OSError(19, "No such device")

    mapped = np.memmap
    monkeypatch.setattr(tifffile, "memmap", refuse)
    monkeypatch.setattr(np, "memmap", refuse)
    for name in ("f.tif", "f.npy"):
        out = read_image(tmp_path / name)
        np.testing.assert_array_equal(out, img)
        assert not isinstance(out.base, mapped)
