"""Image I/O: round trips per format, the sRGB encoding, alpha, metadata, and every failure."""

import os

import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio
import pytest

from difflight._errors import InputError
from difflight._io import SUPPORTED_EXTENSIONS, Image, read_image, write_image


H, W = 12, 16


def _srgb_encode(x):
    # Written out here independently of difflight._color: IEC 61966-2-1.
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _srgb_decode(v):
    v = np.clip(np.asarray(v, np.float64), 0.0, 1.0)
    return np.where(v <= 0.04045, v / 12.92, np.power((v + 0.055) / 1.055, 2.4))


def _pixels(seed=0, high=1.0, low=0.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(low, high, (H, W, 3)).astype(np.float32)


def _raw(path):
    """The stored values, untouched by any colour handling."""
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    px = inp.read_image(oiio.UNKNOWN)
    inp.close()
    return px


def _oiio_write(path, arr, fmt, names=None):
    spec = oiio.ImageSpec(arr.shape[1], arr.shape[0], arr.shape[2], fmt)
    if names is not None:
        spec.channelnames = names
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(arr)), out.geterror()
    out.close()


def _no_temp_files(folder):
    return [name for name in os.listdir(folder) if ".tmp-" in name] == []


# ---------------------------------------------------------------- round trips


def test_exr_float32_exact(tmp_path):
    x = _pixels(high=50.0)  # HDR values survive a float file.
    path = tmp_path / "f.exr"
    write_image(path, x)
    img = read_image(path)
    assert isinstance(img, Image)
    np.testing.assert_array_equal(img.pixels, x)
    assert img.pixels.dtype == np.float32 and img.pixels.shape == (H, W, 3)
    assert (img.bits, img.is_float, img.encoding, img.alpha) == (32, True, "linear", None)
    assert img.path == str(path)


def test_exr_half(tmp_path):
    x = _pixels(low=0.01, high=100.0)
    write_image(tmp_path / "h.exr", x, half=True)
    img = read_image(tmp_path / "h.exr")
    np.testing.assert_allclose(img.pixels, x, rtol=2.0**-11)
    assert (img.bits, img.is_float) == (16, True)
    assert _raw(tmp_path / "h.exr").dtype == np.float16


def test_hdr_within_one_percent(tmp_path):
    x = _pixels(low=0.01, high=10.0)
    write_image(tmp_path / "r.hdr", x)
    img = read_image(tmp_path / "r.hdr")
    # RGBE shares one exponent per pixel, so precision is relative to the pixel's largest channel.
    err = np.abs(img.pixels - x)
    assert (err <= 1e-2 * x.max(axis=-1, keepdims=True)).all()
    assert (img.is_float, img.encoding) == (True, "linear")


@pytest.mark.parametrize("name", ["p.png", "t.tif", "t.tiff"])
def test_16bit_integer(tmp_path, name):
    x = _pixels(seed=1)
    write_image(tmp_path / name, x, bits=16)
    img = read_image(tmp_path / name)
    assert (img.bits, img.is_float, img.encoding) == (16, False, "srgb")
    assert _raw(tmp_path / name).dtype == np.uint16
    # Within one code in encoded space (half a code, plus float32 rounding at ties) ...
    np.testing.assert_allclose(_srgb_encode(img.pixels), _srgb_encode(x), atol=1 / 65535)
    # ... which in linear is at most the decode curve's steepest slope (2.28, at 1) times that.
    np.testing.assert_allclose(img.pixels, x, atol=2.3 / 65535)


def test_8bit_png(tmp_path):
    x = _pixels(seed=2)
    write_image(tmp_path / "p.png", x)
    img = read_image(tmp_path / "p.png")
    assert (img.bits, img.is_float, img.encoding) == (8, False, "srgb")
    np.testing.assert_allclose(_srgb_encode(img.pixels), _srgb_encode(x), atol=0.5 / 255 + 1e-6)


def test_tiff_defaults_to_16_bits_and_float_tiff_is_exact(tmp_path):
    write_image(tmp_path / "d.tif", _pixels())
    assert _raw(tmp_path / "d.tif").dtype == np.uint16
    x = _pixels(high=5.0)
    write_image(tmp_path / "f.tif", x, bits=32)
    img = read_image(tmp_path / "f.tif")
    np.testing.assert_array_equal(img.pixels, x)
    assert (img.bits, img.is_float, img.encoding) == (32, True, "linear")


def test_png_stores_analytic_srgb_codes(tmp_path):
    x = np.full((2, 3, 3), 0.5, np.float32)
    x[0, 0] = [0.0, 0.002, 1.0]  # both branches of the curve and the ends
    x[0, 1] = [2.0, -1.0, 0.2]  # out of range: clamped
    write_image(tmp_path / "c.png", x)
    raw = _raw(tmp_path / "c.png")
    assert raw.dtype == np.uint8
    np.testing.assert_array_equal(raw, np.round(_srgb_encode(x) * 255).astype(np.uint8))
    assert raw[1, 1, 0] == 188 == round(255 * 0.7354)
    # Read without decoding: the stored code over 255.
    linear_read = read_image(tmp_path / "c.png", encoding="linear")
    np.testing.assert_array_equal(linear_read.pixels[1, 1], np.float32(188 / 255))


def test_linear_encoding_in_integer_file(tmp_path):
    x = np.full((2, 2, 3), 0.5, np.float32)
    write_image(tmp_path / "l.png", x, encoding="linear")
    assert _raw(tmp_path / "l.png")[0, 0, 0] == 128
    # The writer tags the file linear, and reading follows the tag.
    img = read_image(tmp_path / "l.png")
    assert img.encoding == "linear"
    np.testing.assert_allclose(img.pixels, 128 / 255)
    forced = read_image(tmp_path / "l.png", encoding="srgb")
    np.testing.assert_allclose(forced.pixels, _srgb_decode(128 / 255), atol=1e-6)


def test_jax_input(tmp_path):
    x = _pixels(seed=3)
    write_image(tmp_path / "j.exr", jnp.asarray(x), alpha=jnp.ones((H, W)))
    img = read_image(tmp_path / "j.exr")
    np.testing.assert_array_equal(img.pixels, x)
    np.testing.assert_array_equal(img.alpha, 1.0)


def test_gray_replicated_to_rgb(tmp_path):
    g = np.linspace(0, 1, H * W, dtype=np.float32).reshape(H, W, 1)
    _oiio_write(tmp_path / "g.exr", g, oiio.FLOAT)
    img = read_image(tmp_path / "g.exr")
    assert img.pixels.shape == (H, W, 3) and img.alpha is None
    np.testing.assert_array_equal(img.pixels, np.repeat(g, 3, axis=-1))


# ---------------------------------------------------------------- alpha and metadata


@pytest.mark.parametrize("name", ["a.exr", "a.png", "a.tif"])
def test_alpha_round_trip_keeps_color_under_zero_alpha(tmp_path, name):
    x = _pixels(seed=4)
    alpha = np.zeros((H, W), np.float32)
    alpha[:, W // 2 :] = 1.0
    alpha[0, 0] = 0.5
    write_image(tmp_path / name, x, alpha=alpha)
    img = read_image(tmp_path / name)
    bits = {".exr": None, ".png": 8, ".tif": 16}[os.path.splitext(name)[1]]
    # Alpha is quantized linearly (never sRGB-encoded).
    expected = alpha if bits is None else np.round(alpha * (2**bits - 1)) / (2**bits - 1)
    np.testing.assert_allclose(img.alpha, expected, atol=1e-7)
    # OpenImageIO would premultiply (or un-premultiply) PNG/TIFF colour by default; it must not.
    tol = 0.0 if name.endswith(".exr") else 1 / 255
    np.testing.assert_allclose(_srgb_encode(img.pixels), _srgb_encode(x), atol=tol + 1e-6)


def test_mask_channel_counts_as_alpha(tmp_path):
    arr = np.zeros((H, W, 4), np.float32)
    arr[..., 3] = 1.0
    _oiio_write(tmp_path / "m.exr", arr, oiio.FLOAT, names=("R", "G", "B", "mask"))
    img = read_image(tmp_path / "m.exr")
    np.testing.assert_array_equal(img.alpha, 1.0)


@pytest.mark.parametrize("name", ["m.exr", "m.png", "m.tif"])
def test_metadata_round_trip(tmp_path, name):
    meta = {"ground_truth": '{"k_d": [0.7, 0.4, 0.2], "shininess": 200.0}', "seed": "42"}
    write_image(tmp_path / name, _pixels(), metadata=meta)
    assert read_image(tmp_path / name).metadata == meta


def test_hdr_drops_metadata(tmp_path):
    write_image(tmp_path / "m.hdr", _pixels(), metadata={"a": "b"})
    assert read_image(tmp_path / "m.hdr").metadata == {}


# ---------------------------------------------------------------- read failures


def _raises_naming(path, **kwargs):
    with pytest.raises(InputError) as info:
        read_image(path, **kwargs)
    message = str(info.value)
    assert os.path.basename(str(path)) in message and "\n" not in message
    return message


def test_missing_file(tmp_path):
    assert "no such file" in _raises_naming(tmp_path / "missing.exr")


def test_directory(tmp_path):
    (tmp_path / "dir.exr").mkdir()
    assert "directory" in _raises_naming(tmp_path / "dir.exr")


def test_zero_byte_file(tmp_path):
    (tmp_path / "empty.exr").write_bytes(b"")
    assert "empty (0 bytes)" in _raises_naming(tmp_path / "empty.exr")


@pytest.mark.parametrize("name", ["garbage.exr", "garbage.png"])
def test_garbage_bytes(tmp_path, name):
    (tmp_path / name).write_bytes(b"this is not an image at all" * 20)
    assert "not a readable image" in _raises_naming(tmp_path / name)


@pytest.mark.parametrize("name", ["cut.exr", "cut.png"])
def test_truncated(tmp_path, name):
    path = tmp_path / name
    write_image(path, np.random.default_rng(5).uniform(0, 1, (64, 64, 3)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert "truncated or corrupt" in _raises_naming(path)


def test_unknown_extension_on_read(tmp_path):
    (tmp_path / "x.bmp").write_bytes(b"\xff\xd8")
    assert "extension '.bmp'" in _raises_naming(tmp_path / "x.bmp")


def test_wrong_size(tmp_path):
    write_image(tmp_path / "view0.png", _pixels())
    message = _raises_naming(tmp_path / "view0.png", size=(256, 256))
    assert f"image is {W}x{H} but 256x256 was expected" in message
    assert read_image(tmp_path / "view0.png", size=(W, H)).pixels.shape == (H, W, 3)


def test_two_channel_image(tmp_path):
    _oiio_write(tmp_path / "rg.exr", np.zeros((H, W, 2), np.float32), oiio.FLOAT, names=("R", "G"))
    message = _raises_naming(tmp_path / "rg.exr")
    assert "2 channels (R, G); expected 1 (gray), 3 (RGB) or 4 (RGBA)" in message


def test_nan_pixels(tmp_path):
    x = _pixels()
    x[0, 0, 0] = np.nan
    x[1, 1] = np.inf
    x[2, 2, 2] = -np.inf
    write_image(tmp_path / "t.exr", x)
    assert "3 pixels are NaN or inf" in _raises_naming(tmp_path / "t.exr")
    img = read_image(tmp_path / "t.exr", allow_nonfinite=True)
    assert int((~np.isfinite(img.pixels)).any(axis=-1).sum()) == 3


def test_bad_read_arguments(tmp_path):
    write_image(tmp_path / "a.exr", _pixels())
    with pytest.raises(ValueError, match="encoding"):
        read_image(tmp_path / "a.exr", encoding="sRGB-ish")
    with pytest.raises(ValueError, match="size"):
        read_image(tmp_path / "a.exr", size=(W, 0))


# ---------------------------------------------------------------- write failures


def test_unknown_extension_on_write(tmp_path):
    with pytest.raises(InputError, match="out.jpg"):
        write_image(tmp_path / "out.jpg", _pixels())
    assert os.listdir(tmp_path) == []


def test_missing_output_folder(tmp_path):
    with pytest.raises(InputError, match="out.exr"):
        write_image(tmp_path / "nope" / "out.exr", _pixels())


def test_bad_write_arguments(tmp_path):
    path = tmp_path / "a.exr"
    with pytest.raises(ValueError, match="pixels"):
        write_image(path, np.zeros((H, W)))
    with pytest.raises(ValueError, match="pixels"):
        write_image(path, np.zeros((H, W, 4)))
    with pytest.raises(ValueError, match="alpha"):
        write_image(path, _pixels(), alpha=np.zeros((H, W, 1)))
    with pytest.raises(ValueError, match="bits"):
        write_image(tmp_path / "a.png", _pixels(), bits=32)
    with pytest.raises(ValueError, match="half"):
        write_image(tmp_path / "a.tif", _pixels(), half=True)
    # Under pytest the jaxtyping hook may reject the annotation first, with a TypeError.
    with pytest.raises((ValueError, TypeError), match="metadata"):
        write_image(path, _pixels(), metadata={"seed": 42})
    with pytest.raises(InputError, match="a.hdr"):
        write_image(tmp_path / "a.hdr", _pixels(), alpha=np.ones((H, W)))
    assert os.listdir(tmp_path) == []


def test_failed_rename_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "keep.exr"
    write_image(path, _pixels(seed=6))
    before = path.read_bytes()

    def failing_replace(src, dst):
        raise OSError(f"{dst}: simulated rename failure")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="keep.exr"):
        write_image(path, _pixels(seed=7))
    assert path.read_bytes() == before
    assert _no_temp_files(tmp_path)


def test_failed_oiio_write_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "keep.png"
    write_image(path, _pixels(seed=6))
    before = path.read_bytes()

    class HalfWrittenOutput:
        """Writes some bytes, then fails the way OpenImageIO does: returns False."""

        def open(self, name, spec):
            self.name = name
            return True

        def write_image(self, data):
            with open(self.name, "wb") as f:
                f.write(b"\x89PNG partial")
            return False

        def geterror(self):
            return "No space left on device"

        def close(self):
            return True

    monkeypatch.setattr(oiio.ImageOutput, "create", staticmethod(lambda name: HalfWrittenOutput()))
    with pytest.raises(OSError, match="keep.png.*No space left"):
        write_image(path, _pixels(seed=7))
    assert path.read_bytes() == before
    assert _no_temp_files(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["keep.png"]


def test_overwrite_replaces_atomically(tmp_path):
    path = tmp_path / "o.exr"
    write_image(path, _pixels(seed=8))
    x = _pixels(seed=9)
    write_image(path, x)
    np.testing.assert_array_equal(read_image(path).pixels, x)
    assert os.listdir(tmp_path) == ["o.exr"]


def test_supported_extensions():
    assert SUPPORTED_EXTENSIONS == (".exr", ".hdr", ".tif", ".tiff", ".png")
