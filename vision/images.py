"""Images in: files and uploads decoded to one grey (or one colour channel) uint8 array,
checked for size before anything is decoded (``image_size`` reads the header alone)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


class ImageError(ValueError):
    """An image file that cannot be measured, with the reason."""


class UnreadableImage(ImageError):
    """Not an image at all (empty, or no format OpenCV reads)."""


CHANNELS = ("grey", "red", "green", "blue")


def to_grey(img: np.ndarray, channel: str = "grey", *, name: str = "image") -> np.ndarray:
    """The one colour conversion: an 8-bit frame of the stripe's channel.

    Args:
        img: (H, W) grey, or (H, W, 3|4) BGR(A) as OpenCV reads it.
        channel: ``grey`` (luminance), or the colour of a line laser seen by a colour camera
            (``red``, ``green``, ``blue``): the stripe measured on its own channel.
        name: Names the image in messages.

    Raises:
        ImageError: an unknown channel, or a colour channel asked of a grey image.
    """
    if channel not in CHANNELS:
        raise ImageError(f"{name}: channel: expected one of {', '.join(CHANNELS)}, got {channel!r}")
    if img.ndim == 2:
        if channel != "grey":
            raise ImageError(f"{name}: the image is grey; channel {channel!r} needs a colour image")
        return img
    if channel == "grey":
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img[:, :, {"blue": 0, "green": 1, "red": 2}[channel]])


def load_image(path: str | Path, *, shape: tuple[int, int] | None = None, channel: str = "grey") -> np.ndarray:
    """Read an image file as an 8-bit frame of ``channel`` (see ``decode_image``).

    Raises:
        ImageError: unreadable, or of another size than ``shape``.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ImageError(f"{path}: cannot read image: {exc.strerror}") from None
    return decode_image(data, str(path), shape=shape, channel=channel)


def image_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from an image file's header, without decoding it: PNG, JPEG,
    BMP, TIFF and PNM; None for another format or a header that cannot be read.

    A file of a few kilobytes can decode to gigabytes; its header says so first.
    """
    try:
        if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
            return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        if data[:2] == b"BM" and len(data) >= 26:
            w = int.from_bytes(data[18:22], "little", signed=True)
            h = int.from_bytes(data[22:26], "little", signed=True)
            return abs(w), abs(h)
        if data[:2] == b"\xff\xd8":  # JPEG: the first start-of-frame marker has the size
            i = 2
            while i + 9 < len(data):
                if data[i] != 0xFF:
                    return None
                marker = data[i + 1]
                if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                    i += 2
                    continue
                length = int.from_bytes(data[i + 2:i + 4], "big")
                if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                    return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
                i += 2 + length
            return None
        if data[:4] in (b"II*\x00", b"MM\x00*"):  # TIFF: tags 256 and 257 of the first directory
            order = "little" if data[:2] == b"II" else "big"
            ifd = int.from_bytes(data[4:8], order)
            count = int.from_bytes(data[ifd:ifd + 2], order)
            size = {}
            for k in range(count):
                e = data[ifd + 2 + 12 * k: ifd + 14 + 12 * k]
                tag, kind = int.from_bytes(e[0:2], order), int.from_bytes(e[2:4], order)
                if tag in (256, 257):
                    size[tag] = int.from_bytes(e[8:10] if kind == 3 else e[8:12], order)
            return (size[256], size[257]) if len(size) == 2 else None
        if data[:1] == b"P" and data[1:2] in b"123456":  # PNM: "P5 <w> <h> ..." with comments
            words, i = [], 2
            while len(words) < 2 and i < min(len(data), 4096):
                while i < len(data) and data[i:i + 1].isspace():
                    i += 1
                if data[i:i + 1] == b"#":
                    while i < len(data) and data[i:i + 1] not in b"\r\n":
                        i += 1
                    continue
                j = i
                while j < len(data) and not data[j:j + 1].isspace():
                    j += 1
                words.append(int(data[i:j]))
                i = j
            return (words[0], words[1]) if len(words) == 2 else None
    except (ValueError, IndexError):
        return None
    return None


def decode_image(data: bytes, name: str, *, shape: tuple[int, int] | None = None,
                 max_pixels: int | None = None, channel: str = "grey") -> np.ndarray:
    """Decode an image file's bytes as an 8-bit grey frame: the one image loader of the
    CLI, the API and the replay camera.

    Colour images give the ``channel`` asked for (``to_grey``); 16-bit images are scaled to
    8 bits.

    Args:
        data: The file's bytes (any format OpenCV reads).
        name: Names the image in messages (its path or upload name).
        shape: Expected ``(height, width)``, e.g. the calibration's.
        max_pixels: When given (images from untrusted clients), the header must say the
            size, and it must be at most this many pixels (and ``shape``), before anything
            is decoded.

    Raises:
        ImageError: not an image OpenCV reads, of another size than ``shape``, or (with
            ``max_pixels``) larger or of a size its header does not say.
    """
    if max_pixels is not None:
        size = image_size(data)
        if size is None:
            raise UnreadableImage(f"{name}: cannot tell the image's size from its header "
                                  "(send PNG, JPEG, BMP, TIFF or PNM)")
        if size[0] * size[1] > max_pixels or (shape is not None and (size[1], size[0]) != tuple(shape)):
            raise ImageError(f"{name}: image is {size[0]}x{size[1]} pixels, "
                             + (f"the calibration's camera is {shape[1]}x{shape[0]}" if shape is not None
                                else f"at most {max_pixels} pixels are taken"))
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise UnreadableImage(f"{name}: cannot read image (empty, or not an image format OpenCV reads)")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"{name}: unsupported pixel type {img.dtype}; expected 8- or 16-bit")
    img = to_grey(img, channel, name=name)
    if shape is not None and img.shape != tuple(shape):
        raise ImageError(
            f"{name}: image is {img.shape[1]}x{img.shape[0]} pixels, the calibration's camera is "
            f"{shape[1]}x{shape[0]}")
    return img
