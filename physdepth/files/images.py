"""Still images: the formats read (and no other PIL decoder), float RGB for datasets, and camera
photos upright (EXIF orientation applied)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from physdepth.errors import DataError

# Images above this many pixels are refused (read from the header, before decoding): a
# 16 MP float32 RGB copy already takes 190 MB, and the network works at training size anyway.
MAX_PIXELS = 16_000_000


def load_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as float32 RGB (H, W, 3) in [0, 1].

    Grayscale, palette, RGBA (alpha dropped) and 16-bit images are converted (the file's
    content decides the format, not its extension); only the documented formats are opened
    (IMAGE_FORMATS: PNG, JPEG, BMP, TIFF, WebP); unreadable, empty, other
    formats, smaller than 8×8 or larger than MAX_PIXELS files raise DataError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: image file is empty (0 bytes)")
    check_image_format(path)  # only the documented formats (README): no other PIL decoder sees the file
    try:
        with Image.open(path) as img:
            w, h = img.size
            if w * h > MAX_PIXELS:  # from the header, before decoding: refuse instead of swapping
                raise DataError(f"{path}: image is {w}x{h} ({w * h / 1e6:.1f} MP), above the "
                                f"{MAX_PIXELS / 1e6:g} MP limit (physdepth.files.images.MAX_PIXELS); "
                                "downscale it first")
            img.load()
            if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
                # 16-bit / 32-bit grayscale: scale by the range the values use (float TIFFs
                # usually hold [0, 1]; convert("RGB") would truncate them to black).
                arr = np.nan_to_num(np.asarray(img, dtype=np.float32))
                peak = float(arr.max()) if arr.size else 0.0
                arr = arr / (65535.0 if peak > 255 else 255.0 if peak > 1 else 1.0)
                arr = np.repeat(arr[..., None], 3, axis=2)
            else:
                arr = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise DataError(f"{path}: cannot decode image ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    if arr.shape[0] < 8 or arr.shape[1] < 8:
        raise DataError(f"{path}: image is too small ({arr.shape[1]}x{arr.shape[0]}, need at least 8x8)")
    return np.clip(arr, 0.0, 1.0)


# The still-image formats the project reads (README: PNG, JPEG, BMP, TIFF, WebP; MPO is the
# multi-picture JPEG many phone cameras write). PIL is only ever asked for these: its other
# ~40 decoders (EPS runs Ghostscript, for one) are attack surface nobody here needs.
IMAGE_FORMATS = ("PNG", "JPEG", "MPO", "BMP", "TIFF", "WEBP")
IMAGE_FORMAT_NAMES = "PNG, JPEG, BMP, TIFF or WebP"
# EXIF orientation tag values → the numpy operation on an (H, W, C) array that shows the image
# upright (the same as PIL.ImageOps.exif_transpose).
_ORIENT = {
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),
    8: lambda a: np.rot90(a, 1),
}


def exif_orientation(path: str | Path) -> int:
    """The EXIF orientation tag of an image file (1 = upright or none)."""
    from PIL import Image
    try:
        with Image.open(path, formats=_registered_formats()) as img:
            return int(img.getexif().get(0x0112, 1) or 1)
    except Exception:  # noqa: BLE001 (no / broken EXIF: upright)
        return 1


def check_image_format(path: str | Path) -> None:
    """Refuse (DataError naming the file) a file that none of IMAGE_FORMATS recognises, before
    any other PIL decoder sees it. A missing or empty file is left to `load_rgb`'s messages."""
    from PIL import Image, UnidentifiedImageError
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return
    try:
        with Image.open(path, formats=_registered_formats()):
            pass
    except UnidentifiedImageError:
        raise DataError(f"{path}: cannot decode image (not a {IMAGE_FORMAT_NAMES} file; other "
                        "formats are not read)") from None
    except Image.DecompressionBombError:
        pass  # load_rgb refuses it with its size message
    except (OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: cannot decode image ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None


def _registered_formats() -> list[str]:
    """IMAGE_FORMATS that this PIL build can open. Image.open(formats=...) raises KeyError for a
    name whose plugin is not registered yet (MPO, WEBP before Image.init()), or not built in."""
    from PIL import Image
    Image.init()  # registers every plugin; only the ones named below are ever asked to open
    return [f for f in IMAGE_FORMATS if f in Image.OPEN]


def read_photo(path: str | Path) -> np.ndarray:
    """A photo file as uint8 RGB (H, W, 3), upright (EXIF orientation applied), the way a
    camera means it to be seen.

    Only IMAGE_FORMATS are read (checked from the content, not the name); decoding, size limits
    and conversions (grayscale, palette, RGBA, 16-bit) are those of :func:`load_rgb`; an
    unreadable file raises DataError naming it."""
    check_image_format(path)
    rgb = load_rgb(path)
    op = _ORIENT.get(exif_orientation(path))
    if op is not None:
        rgb = op(rgb)
    return np.ascontiguousarray((rgb * 255 + 0.5).astype(np.uint8))
