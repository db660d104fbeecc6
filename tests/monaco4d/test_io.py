from __future__ import annotations

import cv2
import numpy as np
import pytest

from monaco4d import io
from monaco4d.errors import FormatError


def test_png16_roundtrip_not_truncated(tmp_path):
    img = np.array([[0, 1, 255, 256], [1000, 40000, 65534, 65535]], dtype=np.uint16)
    io.write_png(tmp_path / "m.png", img)
    back = io.read_png(tmp_path / "m.png")
    assert back.dtype == np.uint16 and np.array_equal(back, img)
    assert io.png_header(tmp_path / "m.png")["bit_depth"] == 16


def test_png8_rgb_order_and_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    img[0, 0] = (255, 0, 0)
    io.write_png(tmp_path / "c.png", img)
    back = io.read_rgb8(tmp_path / "c.png", size=(9, 7))
    assert np.array_equal(back, img)
    raw = cv2.imread(str(tmp_path / "c.png"), cv2.IMREAD_UNCHANGED)  # OpenCV gives BGR
    assert tuple(raw[0, 0]) == (0, 0, 255)


@pytest.mark.parametrize("kind,dtype", [("FLOAT", np.float32), ("HALF", np.float16)])
def test_exr_roundtrip(tmp_path, kind, dtype):
    rng = np.random.default_rng(2)
    data = rng.normal(size=(5, 6, 3)).astype(np.float32)
    data[0, 0] = np.nan
    data[1, 1, 0] = np.inf
    io.write_exr(tmp_path / "n.exr", data, ["X", "Y", "Z"], kind)
    assert io.exr_channels(tmp_path / "n.exr") == {"X": kind, "Y": kind, "Z": kind}
    back = io.read_exr(tmp_path / "n.exr", ["X", "Y", "Z"])
    assert back.dtype == np.float32 and back.shape == (5, 6, 3)
    np.testing.assert_array_equal(back, data.astype(dtype).astype(np.float32))
    single = io.read_exr(tmp_path / "n.exr", ["Y"])
    assert single.shape == (5, 6)


def test_exr_missing_channel_names_present(tmp_path):
    io.write_exr(tmp_path / "d.exr", np.ones((2, 2), np.float32), ["Y"])
    with pytest.raises(FormatError, match=r"d\.exr: missing channel\(s\) Z; present: Y"):
        io.read_exr(tmp_path / "d.exr", ["Z"])


def test_truncated_files_give_one_line_errors(tmp_path):
    io.write_png(tmp_path / "a.png", np.zeros((32, 32, 3), np.uint8) + 7)
    data = (tmp_path / "a.png").read_bytes()
    (tmp_path / "t.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match=r"t\.png: corrupt or truncated PNG"):
        io.read_png(tmp_path / "t.png")
    io.write_exr(tmp_path / "a.exr", np.random.default_rng(0).random((64, 64)).astype(np.float32), ["Z"])
    data = (tmp_path / "a.exr").read_bytes()
    (tmp_path / "t.exr").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match=r"t\.exr: corrupt or truncated EXR"):
        io.read_exr(tmp_path / "t.exr", ["Z"])
    (tmp_path / "x.png").write_text("hello")
    with pytest.raises(FormatError, match="not a PNG"):
        io.read_png(tmp_path / "x.png")
    with pytest.raises(FormatError, match="file not found"):
        io.read_exr(tmp_path / "none.exr", ["Z"])


def test_read_rgb8_rejects_other_kinds(tmp_path):
    io.write_png(tmp_path / "rgba.png", np.zeros((4, 4, 4), np.uint8))
    io.write_png(tmp_path / "g16.png", np.zeros((4, 4), np.uint16))
    with pytest.raises(FormatError, match="RGBA"):
        io.read_rgb8(tmp_path / "rgba.png")
    with pytest.raises(FormatError, match="16-bit"):
        io.read_rgb8(tmp_path / "g16.png")
    io.write_png(tmp_path / "ok.png", np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(FormatError, match="size 5x4 differs"):
        io.read_rgb8(tmp_path / "ok.png", size=(4, 4))


def test_palette_png_detected(tmp_path):
    from PIL import Image

    Image.new("P", (4, 4)).save(tmp_path / "p.png")
    assert io.png_header(tmp_path / "p.png")["palette"]
    with pytest.raises(FormatError, match="palette"):
        io.read_rgb8(tmp_path / "p.png")


def test_other_formats_through_openimageio(tmp_path):
    img = np.random.default_rng(3).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.tif"), img[..., ::-1])
    back = io.read_image(tmp_path / "a.tif")
    assert np.array_equal(back, img)
    with pytest.raises(FormatError):
        io.read_image(tmp_path / "missing.tif")


def test_writes_are_atomic_no_temp_left(tmp_path):
    io.write_png(tmp_path / "a.png", np.zeros((2, 2, 3), np.uint8))
    io.write_exr(tmp_path / "a.exr", np.zeros((2, 2), np.float32), ["Z"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.png"]


def test_srgb_transfer_roundtrip():
    x = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(io.linear_to_srgb(io.srgb_to_linear(x)), x, atol=1e-6)


def test_atomic_writes_get_ordinary_file_modes(tmp_path):
    """Atomic writes go through a temporary file (mkstemp: 0600); the result must be readable like a
    file made by open() — a dataset root is shared between users."""
    import os

    from monaco4d.schema import write_json

    old = os.umask(0o022)
    try:
        import importlib

        import monaco4d.atomic as atomic

        importlib.reload(atomic)  # re-read the umask set above
        assert atomic.file_mode() == 0o644 and atomic.dir_mode() == 0o755
        io.write_png(tmp_path / "a.png", np.zeros((4, 5, 3), np.uint8))
        io.write_exr(tmp_path / "d.exr", np.ones((4, 5), np.float32), ["Z"])
        write_json(tmp_path / "m.json", {"a": 1})
        (tmp_path / "plain").write_text("x")
        for name in ("a.png", "d.exr", "m.json", "plain"):
            assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "d.exr", "m.json", "plain"]  # no temp left
    finally:
        os.umask(old)
        importlib.reload(atomic)
