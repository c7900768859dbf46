"""Reading and writing images: linear radiance inside, files in EXR, HDR, TIFF or PNG.

Conventions:

* In memory an image is `(H, W, 3)` float32 **linear** Rec.709 radiance, row 0 at the top, plus
  an optional `(H, W)` float32 alpha (a coverage mask) kept apart from the colour.
* Float files (EXR, Radiance HDR, 32-bit TIFF) store linear values. 8/16-bit integer files (PNG,
  integer TIFF) store sRGB-encoded values, through the analytic IEC 61966-2-1 curves of
  `difflight._color` (not OpenImageIO's `colorconvert`, so the encoding is exact and the same on
  every machine). `encoding="linear"` or `"srgb"` overrides either default.
* Integer files quantize as `round(v * (2**bits - 1))` after clamping to [0, 1]; alpha is never
  sRGB-encoded, and colour is stored *unassociated* (not multiplied by alpha) in every format.
* Custom metadata is a `dict[str, str]`, stored as `"difflight:<key>"` header attributes.
* Every problem with a file raises `InputError` with one line that starts with the path; problems
  with the arguments themselves (shapes, option values) raise `ValueError` naming the argument.

OpenImageIO reports failure by returning `None`/`False`, never by raising (and `geterror()`
clears the error it reports, so it is read once), so every call below is checked by hand.
"""

import contextlib
import dataclasses
import json
import os
import secrets
import sys

import numpy as np
import OpenImageIO as oiio

from ._color import srgb_decode, srgb_encode
from ._errors import InputError
from ._limits import Budget


SUPPORTED_EXTENSIONS = (".exr", ".hdr", ".tif", ".tiff", ".png")
# Read too (a photo): 8-bit sRGB; not written (lossy).
READ_EXTENSIONS = (*SUPPORTED_EXTENSIONS, ".jpg", ".jpeg")

_PREFIX = "difflight:"
_ENCODINGS = ("linear", "srgb")
_ALPHA_NAMES = ("a", "alpha", "mask")
# Names a file's "oiio:ColorSpace" may carry for the two encodings we know. We compare names, not
# `ColorConfig.resolve`, because "scene_linear" resolves to ACEScg in OCIO's default config.
_LINEAR_NAMES = ("lin_rec709_scene", "lin_rec709", "linear", "lin_srgb", "linear rec.709 (srgb)")
_SRGB_NAMES = ("srgb_rec709_scene", "srgb", "srgb_tx", "srgb encoded rec.709 (srgb)")


@dataclasses.dataclass(frozen=True, eq=False)
class Image:
    """An image read from a file by `read_image`.

    **Fields:**

    - `pixels`: `(H, W, 3)` float32 linear radiance. A gray file is replicated to RGB.
    - `alpha`: `(H, W)` float32 in [0, 1] when the file has an alpha (`A`) or `mask` channel,
        else `None`.
    - `metadata`: the file's `"difflight:*"` header attributes, keys without the prefix. Values
        are strings; a non-string attribute written by another tool is given as JSON text.
    - `path`: the path the image was read from.
    - `bits`: bits per channel as stored: 8 or 16 for integer files, 16 for half and 32 for
        float EXR, 32 for HDR and float TIFF.
    - `is_float`: whether the stored channels are floating point.
    - `encoding`: `"linear"` or `"srgb"`, how the *stored* values were encoded (and so decoded).
    """

    pixels: np.ndarray = dataclasses.field(repr=False)
    alpha: np.ndarray | None = dataclasses.field(repr=False)
    metadata: dict[str, str]
    path: str
    bits: int
    is_float: bool
    encoding: str


@contextlib.contextmanager
def _c_stderr_silenced():
    """Silence file descriptor 2 for C code: libpng prints its own line for a truncated file
    besides the error OpenImageIO returns (which `read_image` reports, on one line)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def read_image(
    path: str | os.PathLike,
    *,
    size: tuple[int, int] | None = None,
    encoding: str | None = None,
    allow_nonfinite: bool = False,
    max_memory=None,
) -> Image:
    """Read an image file into linear float32 RGB plus optional alpha.

    **Arguments:**

    - `path`: an `.exr`, `.hdr`, `.tif`/`.tiff`, `.png` or `.jpg`/`.jpeg` file.
    - `size`: the expected `(width, height)`, or `None` to accept any. Keyword only argument.
    - `encoding`: how the stored values are encoded: `"linear"`, `"srgb"`, or `None` to follow the
        file. `None` takes the file's own colour-space tag when it names linear Rec.709 or sRGB
        (OpenImageIO reports one for PNG, HDR and EXR written by `write_image`, but TIFF keeps
        only an sRGB tag: read an integer TIFF written with `encoding="linear"` the same way);
        otherwise float files are linear and integer files sRGB. Keyword only argument.
    - `allow_nonfinite`: keep NaN/inf pixels instead of failing. Keyword only argument.
    - `max_memory`: the memory limit the image's size (from its header) is checked against
        before its pixels are read (see `load_scene`). Keyword only argument.

    **Returns:**

    An `Image` whose `pixels` are `(H, W, 3)` float32 linear radiance.

    **Raises:**

    `InputError`, one line naming `path`, when the file is missing, a directory, empty, not an
    image, truncated or corrupt, has an unknown extension, is not `size`, has a channel layout
    other than gray, RGB (each optionally with alpha), or holds NaN/inf pixels (unless
    `allow_nonfinite`). `ValueError` for a bad `size` or `encoding` argument.
    """
    path = os.fspath(path)
    if encoding not in (None, *_ENCODINGS):
        raise ValueError(
            f"`read_image(encoding=...)` must be None, 'linear' or 'srgb', got {encoding!r}."
        )
    if size is not None:
        size = _check_size(size)
    _check_extension(path, READ_EXTENSIONS)
    _check_readable_file(path)

    # Ask for the stored colour as is: by default OpenImageIO multiplies PNG/TIFF colour by an
    # unassociated alpha on read, which would zero every pixel the mask leaves out.
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(path, config)
    if inp is None:
        # A corrupt header fails here; truncated pixel data only fails in read_image below.
        raise InputError(f"{path}: not a readable image ({_one_line(oiio.geterror())})")
    try:
        spec = inp.spec()
        width, height = spec.width, spec.height
        if size is not None and size != (width, height):
            raise InputError(
                f"{path}: image is {width}x{height} but {size[0]}x{size[1]} was expected"
            )
        color_idx, alpha_idx = _channel_layout(path, tuple(spec.channelnames), spec.alpha_channel)
        # float32 as read, its RGB and alpha copies, and the linear conversion's.
        try:
            Budget(max_memory).add(f"a {width}x{height} image of {spec.nchannels} channels",
                                   width * height * (spec.nchannels + 8) * 4)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
        with _c_stderr_silenced():
            raw = inp.read_image(oiio.FLOAT)
        if raw is None:
            # The open above succeeded on a file cut short: only this read notices. geterror()
            # clears the message, so it is read exactly once.
            raise InputError(f"{path}: file is truncated or corrupt ({_one_line(inp.geterror())})")
    finally:
        inp.close()

    raw = np.asarray(raw, np.float32).reshape(height, width, spec.nchannels)
    rgb = raw[..., list(color_idx)]
    if len(color_idx) == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    alpha = None if alpha_idx is None else raw[..., alpha_idx]

    if not allow_nonfinite:
        bad = ~np.isfinite(rgb).all(axis=-1)
        if alpha is not None:
            bad |= ~np.isfinite(alpha)
        count = int(bad.sum())
        if count:
            are = "pixel is" if count == 1 else "pixels are"
            raise InputError(f"{path}: {count} {are} NaN or inf")

    is_float = spec.format.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE)
    bits = spec.get_int_attribute("oiio:BitsPerSample", 0) or spec.format.size() * 8
    if encoding is None:
        encoding = _tagged_encoding(spec) or ("linear" if is_float else "srgb")
    if encoding == "srgb":
        rgb = np.asarray(srgb_decode(rgb), np.float32)
    if alpha is not None:
        alpha = np.clip(alpha, 0.0, 1.0)

    return Image(
        pixels=np.ascontiguousarray(rgb, np.float32),
        alpha=None if alpha is None else np.ascontiguousarray(alpha, np.float32),
        metadata=_read_metadata(spec),
        path=path,
        bits=int(bits),
        is_float=bool(is_float),
        encoding=encoding,
    )


def write_image(
    path: str | os.PathLike,
    pixels,
    *,
    alpha=None,
    bits: int | None = None,
    half: bool = False,
    encoding: str | None = None,
    metadata: dict[str, str] | None = None,
) -> None:
    """Write linear RGB (and optional alpha) to an image file, atomically.

    The format follows the extension:

    | extension | stored as | `bits` |
    | --- | --- | --- |
    | `.exr` | float32, or half with `half=True` | `None`, 32, or 16 (= `half=True`) |
    | `.hdr` | Radiance RGBE float (about 1% relative precision) | `None` or 32 |
    | `.tif`, `.tiff` | 8/16-bit integer or 32-bit float | 8, 16 (default) or 32 |
    | `.png` | 8/16-bit integer | 8 (default) or 16 |

    Half EXR turns values above 65504 into inf. HDR cannot store alpha, metadata, negative values
    or NaN/inf (OpenImageIO silently writes 0 for the last three). Integer files clamp to [0, 1]
    and write NaN as 0.

    The file is first written to a hidden temporary file in the same folder (same extension,
    since OpenImageIO picks the format by extension) and then renamed over `path`, so a failed
    write leaves neither a partial file nor a damaged old one.

    **Arguments:**

    - `path`: the file to write; its folder must exist.
    - `pixels`: `(H, W, 3)` linear RGB, numpy or JAX.
    - `alpha`: `(H, W)` alpha in [0, 1], or `None`. Keyword only argument.
    - `bits`: bits per channel, see the table. Keyword only argument.
    - `half`: store a half-float EXR. Keyword only argument.
    - `encoding`: `"linear"` or `"srgb"`, how to encode the stored values, or `None` for linear
        float files and sRGB integer files. Keyword only argument.
    - `metadata`: string attributes stored as `"difflight:<key>"` (EXR and PNG headers; TIFF drops
        custom attributes, so there they go as JSON in `ImageDescription`; HDR drops them).
        Keyword only argument.

    **Returns:**

    Nothing.

    **Raises:**

    `ValueError` for bad arguments (shapes, `bits`, `encoding`, `metadata`); `InputError` naming
    `path` for an unknown extension, a missing folder, or alpha/metadata the format cannot hold;
    `OSError` naming `path` when OpenImageIO or the file system fails to write.
    """
    path = os.fspath(path)
    ext = _check_extension(path)
    # ImageBuf/ImageOutput given a JAX or non-contiguous array silently write garbage or nothing
    # (`ImageBuf(jax_array)` is uninitialised, with no error), so everything becomes contiguous
    # float32 numpy first.
    rgb = np.ascontiguousarray(np.asarray(pixels, np.float32))
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"`write_image(pixels=...)` must have shape (H, W, 3), got {rgb.shape}.")
    if alpha is not None:
        alpha = np.ascontiguousarray(np.asarray(alpha, np.float32))
        if alpha.shape != rgb.shape[:2]:
            raise ValueError(
                f"`write_image(alpha=...)` must have shape (H, W) = {rgb.shape[:2]}, "
                f"got {alpha.shape}."
            )
    if encoding not in (None, *_ENCODINGS):
        raise ValueError(
            f"`write_image(encoding=...)` must be None, 'linear' or 'srgb', got {encoding!r}."
        )
    metadata = _check_metadata(metadata)
    fmt, bits = _output_format(ext, bits, half)
    is_float = fmt.basetype in (oiio.FLOAT, oiio.HALF)
    if encoding is None:
        encoding = "linear" if is_float else "srgb"

    if ext == ".hdr" and alpha is not None:
        raise InputError(f"{path}: the Radiance HDR format cannot store alpha")
    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise InputError(f"{path}: output folder {folder} does not exist")
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory")

    stored = np.asarray(srgb_encode(rgb), np.float32) if encoding == "srgb" else rgb
    data = stored if alpha is None else np.concatenate([stored, alpha[..., None]], axis=-1)
    if not is_float:
        data = _quantize(data, bits)
    data = np.ascontiguousarray(data)

    height, width, nchannels = data.shape
    spec = oiio.ImageSpec(width, height, nchannels, fmt)
    spec.channelnames = ("R", "G", "B", "A")[:nchannels]
    spec.alpha_channel = 3 if alpha is not None else -1
    # Tag the encoding with canonical names; never "scene_linear", which means ACEScg.
    space = "lin_rec709_scene" if encoding == "linear" else "srgb_rec709_scene"
    spec.attribute("oiio:ColorSpace", space)
    # OpenImageIO stamps the write time otherwise: the same pixels would give different bytes.
    spec.attribute("DateTime", "")
    if alpha is not None:
        # Without this the PNG writer divides colour by alpha (and stores 0 where alpha is 0).
        spec.attribute("oiio:UnassociatedAlpha", 1)
    if ext in (".tif", ".tiff"):
        if metadata:
            # TIFF drops custom attributes but keeps ImageDescription; PNG keeps only strings.
            spec.attribute("ImageDescription", json.dumps({"difflight": metadata}, sort_keys=True))
    elif ext != ".hdr":
        for key, value in metadata.items():
            spec.attribute(_PREFIX + key, value)

    base = os.path.basename(path)
    tmp = os.path.join(folder, f".{base}.tmp-{secrets.token_hex(4)}{os.path.splitext(path)[1]}")
    try:
        _write_file(tmp, spec, data, path)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except FileNotFoundError:
            pass
        raise


# OpenImageIO types stay out of the annotations below: with the pytest jaxtyping/beartype hook
# holding them, nanobind printed "leaked instances" warnings at every interpreter exit.
def _write_file(tmp: str, spec, data: np.ndarray, path: str) -> None:
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise OSError(f"{path}: cannot create an image writer ({_one_line(oiio.geterror())})")
    try:
        ok = out.open(tmp, spec) and out.write_image(data)
        if not ok:
            raise OSError(f"{path}: could not write the image ({_one_line(out.geterror())})")
    finally:
        closed = out.close()
    # An EXR writes its chunk offset table on close, so close can fail too.
    if not closed:
        raise OSError(f"{path}: could not finish writing the image ({_one_line(out.geterror())})")
    # Flush to disk before the rename, so a crash cannot leave an empty file under the old name.
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _quantize(encoded: np.ndarray, bits: int) -> np.ndarray:
    """Values in [0, 1] (clamped, NaN -> 0) to unsigned integers `round(v * (2**bits - 1))`."""
    top = 2**bits - 1
    v = np.nan_to_num(np.clip(encoded, 0.0, 1.0), nan=0.0)
    return np.rint(v * top).astype(np.uint8 if bits == 8 else np.uint16)


def _output_format(ext: str, bits: int | None, half: bool) -> tuple[object, int]:
    allowed = {
        ".exr": (32, 16),
        ".hdr": (32,),
        ".tif": (16, 8, 32),
        ".tiff": (16, 8, 32),
        ".png": (8, 16),
    }[ext]
    if half:
        if ext != ".exr":
            raise ValueError(f"`write_image(half=True)` needs an .exr file, not {ext}.")
        if bits not in (None, 16):
            raise ValueError(f"`write_image(half=True)` stores 16 bits, but bits={bits} was asked.")
        bits = 16
    if bits is None:
        bits = allowed[0]
    if bits not in allowed:
        raise ValueError(
            f"`write_image(bits=...)` must be one of {allowed} for {ext}, got {bits!r}."
        )
    if ext == ".exr":
        base = oiio.HALF if bits == 16 else oiio.FLOAT
    elif bits == 32:
        base = oiio.FLOAT
    else:
        base = oiio.UINT8 if bits == 8 else oiio.UINT16
    return oiio.TypeDesc(base), bits


def _check_extension(path: str, allowed=SUPPORTED_EXTENSIONS) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in allowed:
        shown = repr(ext) if ext else "none"
        raise InputError(
            f"{path}: unsupported image extension {shown}; expected one of "
            + ", ".join(allowed)
        )
    return ext


def _check_readable_file(path: str) -> None:
    # OpenImageIO's own messages for these are misleading (an empty or a directory .exr both say
    # "Unable to read magic and version flags"), so tell them apart first.
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory, not an image file")
    try:
        with open(path, "rb"):
            pass
    except OSError as e:
        raise InputError(f"{path}: cannot open ({e.strerror})") from None
    if os.path.getsize(path) == 0:
        raise InputError(f"{path}: file is empty (0 bytes)")


def _check_size(size) -> tuple[int, int]:
    try:
        width, height = size
    except (TypeError, ValueError):
        raise ValueError(f"`read_image(size=...)` must be (width, height), got {size!r}.") from None
    if not all(isinstance(n, int | np.integer) and n > 0 for n in (width, height)):
        raise ValueError(
            f"`read_image(size=...)` must be two positive integers (width, height), got {size!r}."
        )
    return int(width), int(height)


def _check_metadata(metadata) -> dict[str, str]:
    if metadata is None:
        return {}
    if not isinstance(metadata, dict):
        raise ValueError(
            f"`write_image(metadata=...)` must be a dict, got {type(metadata).__name__}."
        )
    for key, value in metadata.items():
        if not isinstance(key, str) or not key:
            raise ValueError(
                f"`write_image(metadata=...)` keys must be non-empty strings, got {key!r}."
            )
        if not isinstance(value, str):
            raise ValueError(
                f"`write_image(metadata=...)` values must be strings (JSON is fine), got "
                f"{type(value).__name__} for key {key!r}."
            )
    return dict(metadata)


def _channel_layout(
    path: str, names: tuple[str, ...], alpha_channel: int
) -> tuple[tuple[int, ...], int | None]:
    """Indices of the colour channels (1 gray or 3 RGB) and of alpha (or None)."""
    lower = [n.lower() for n in names]
    alpha_idx = alpha_channel if 0 <= alpha_channel < len(names) else None
    if alpha_idx is None:
        alpha_idx = next((i for i, n in enumerate(lower) if n in _ALPHA_NAMES), None)
    color = [i for i in range(len(names)) if i != alpha_idx]
    if len(color) == 3 and sorted(lower[i] for i in color) == ["b", "g", "r"]:
        # Order by name: EXR may list channels in any order (its files store them sorted).
        color = [lower.index(c) for c in ("r", "g", "b")]
    if len(color) not in (1, 3):
        listed = ", ".join(names)
        raise InputError(
            f"{path}: {len(names)} channels ({listed}); expected 1 (gray), 3 (RGB) or 4 (RGBA)"
        )
    return tuple(color), alpha_idx


def _tagged_encoding(spec) -> str | None:
    # A PNG always reports sRGB and HDR linear; EXR and TIFF report only what their writer tagged
    # (an untagged EXR reports None). Other spaces are not converted.
    name = spec.getattribute("oiio:ColorSpace")
    if not isinstance(name, str):
        return None
    name = name.lower()
    if name in _LINEAR_NAMES:
        return "linear"
    if name in _SRGB_NAMES:
        return "srgb"
    return None


def _read_metadata(spec) -> dict[str, str]:
    metadata: dict[str, str] = {}
    description = spec.getattribute("ImageDescription")
    if isinstance(description, str) and description.startswith("{"):
        try:
            stored = json.loads(description).get("difflight")
        except (ValueError, AttributeError):
            stored = None
        if isinstance(stored, dict):
            metadata.update(
                {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in stored.items()}
            )
    for attr in spec.extra_attribs:
        if attr.name.startswith(_PREFIX):
            value = attr.value
            if not isinstance(value, str):
                value = json.dumps(value.tolist() if isinstance(value, np.ndarray) else value)
            metadata[attr.name[len(_PREFIX) :]] = value
    return metadata


def _one_line(message: str) -> str:
    lines = [line.strip() for line in (message or "").splitlines() if line.strip()]
    return "; ".join(lines) if lines else "no details from OpenImageIO"
