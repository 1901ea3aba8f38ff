"""Image and text-file decoding that refuses corrupt input with an error naming the file.

cv2.imdecode silently returns a partly grey image for a truncated JPEG, so completeness is checked on the
bytes first: a JPEG must end with its EOI marker, a PNG with its IEND chunk.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


class FrameError(Exception):
    """A frame that cannot be read: the message names the file and what was expected."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FrameError(path, "file is missing") from None
    except OSError as exc:
        raise FrameError(path, f"cannot read file: {exc}") from None
    if not data:
        raise FrameError(path, "file is empty")
    return data


def _check_complete(path: Path, data: bytes) -> None:
    if data.startswith(b"\xff\xd8"):
        if b"\xff\xd9" not in data[-64:]:
            raise FrameError(path, "truncated JPEG (no end-of-image marker)")
    elif data.startswith(_PNG_SIGNATURE):
        if _PNG_IEND not in data[-32:]:
            raise FrameError(path, "truncated PNG (no IEND chunk)")
    else:
        raise FrameError(path, "not a JPEG or PNG file")


def read_color(path: Path) -> np.ndarray:
    """[H, W, 3] uint8 RGB from an 8-bit JPEG/PNG."""
    data = _read_bytes(path)
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise FrameError(path, "corrupt colour image (decoder failed)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_uint16_png(path: Path, what: str = "depth") -> np.ndarray:
    """[h, w] uint16 from a single-channel 16-bit PNG (depth in sensor units)."""
    data = _read_bytes(path)
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameError(path, f"corrupt {what} image (decoder failed)")
    if image.ndim != 2 or image.dtype != np.uint16:
        raise FrameError(
            path, f"{what} image is {image.dtype} with shape {image.shape}, expected single-channel uint16"
        )
    return image


def read_label_png(path: Path, what: str) -> np.ndarray:
    """[h, w] int32 from a single-channel 8- or 16-bit PNG (instance or label ids)."""
    data = _read_bytes(path)
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameError(path, f"corrupt {what} image (decoder failed)")
    if image.ndim != 2:
        raise FrameError(path, f"{what} image has shape {image.shape}, expected single-channel")
    return image.astype(np.int32)


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated matrix of `shape` from a text file, float64."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FrameError(path, "file is missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FrameError(path, f"cannot read text file: {exc}") from None
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise FrameError(path, f"expected {shape[0]}x{shape[1]} numbers, found non-numeric text") from None
    if values.size != shape[0] * shape[1]:
        raise FrameError(
            path, f"expected {shape[0]}x{shape[1]} = {shape[0] * shape[1]} numbers, found {values.size}"
        )
    return values.reshape(shape)
