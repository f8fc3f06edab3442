"""Host-side frame sources: one image file, a folder of images, a video file, a camera index.

Every source yields :class:`Frame` records whose ``image`` is RGB ``(H, W, 3) uint8``, whatever
the file held: greyscale is expanded to 3 channels, an alpha channel is dropped, 16-bit samples
are scaled to 8 bits, and images whose longer side exceeds ``max_side`` are shrunk on read
(JPEG and PNG are decoded at 1/2, 1/4 or 1/8 scale first, so an 8000x6000 photo never sits in
memory at full size as RGB). Images smaller than :data:`MIN_SIDE` pixels on a side are refused.
All frames of one run have the size of the first (later ones of another size are resized to it).

Mistakes a user can make (missing file, not an image, a truncated PNG/JPEG, a video OpenCV
cannot open, a camera index with no camera) raise :class:`~fsjax.errors.FsjaxError` naming the
file. Nothing here prints.
"""

from __future__ import annotations

import dataclasses
import struct
import time
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from fsjax.checks import check_integer
from fsjax.errors import FsjaxError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
MIN_SIDE = 32          # smaller frames hold too little for a 32x32 model input
DEFAULT_MAX_SIDE = 2048
IMAGE_PERIOD_NS = 100_000_000  # stills get stamps 0.1 s apart (a nominal 10 Hz camera)

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8"


@dataclasses.dataclass
class Frame:
    """One decoded frame.

    Attributes:
      name: file stem (images), or ``frame_000123`` (video, camera).
      image: ``(H, W, 3) uint8`` RGB.
      stamp_ns: capture time in nanoseconds: the video position, the camera's wall clock, or
        ``index * IMAGE_PERIOD_NS`` for still images.
    """

    name: str
    image: np.ndarray
    stamp_ns: int


# --------------------------------------------------------------------------- single images

def _header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or baseline/progressive JPEG header, without decoding."""
    if data.startswith(_PNG_MAGIC) and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if not data.startswith(_JPEG_MAGIC):
        return None
    offset = 2
    while offset + 9 <= len(data):
        if data[offset] != 0xFF:
            return None
        marker = data[offset + 1]
        if marker == 0xFF:            # fill byte
            offset += 1
            continue
        length = struct.unpack(">H", data[offset + 2:offset + 4])[0]
        # SOF0..SOF15 carry the size, except DHT (C4), JPG (C8) and DAC (CC).
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height, width = struct.unpack(">HH", data[offset + 5:offset + 9])
            return width, height
        offset += 2 + length
    return None


def _truncated(data: bytes) -> bool:
    """True when a PNG lacks its IEND chunk or a JPEG its end-of-image marker after the scan."""
    if data.startswith(_PNG_MAGIC):
        return b"IEND" not in data[-64:]
    if data.startswith(_JPEG_MAGIC):
        return data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda")
    return False


def _reduce_flag(size: tuple[int, int] | None, max_side: int) -> int:
    """The imdecode flag: the strongest 1/2, 1/4 or 1/8 reduction whose longer side stays at least
    ``max_side`` (and shorter side at least MIN_SIDE); full size otherwise."""
    if size is None:
        return cv2.IMREAD_COLOR
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                         (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if max(size) // factor >= max_side and min(size) // factor >= MIN_SIDE:
            return flag
    return cv2.IMREAD_COLOR


def fit_max_side(image: np.ndarray, max_side: int) -> np.ndarray:
    """Shrink ``(H, W, 3) uint8`` (area filter) so its longer side is at most ``max_side``."""
    height, width = image.shape[:2]
    if max(height, width) <= max_side:
        return image
    scale = max_side / max(height, width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _check_min_size(width: int, height: int, where: str) -> None:
    if min(height, width) < MIN_SIDE:
        raise FsjaxError(f"{where}: image is {width}x{height} pixels; frames must be at least "
                         f"{MIN_SIDE} pixels on each side")


def decode_image(data: bytes, where: str = "image", max_side: int = DEFAULT_MAX_SIDE) -> np.ndarray:
    """Encoded image bytes -> ``(H, W, 3) uint8`` RGB, longer side at most ``max_side``.

    Raises FsjaxError (naming ``where``) for data that is not an image, a truncated PNG/JPEG,
    or an image smaller than :data:`MIN_SIDE` on a side.
    """
    if _truncated(data):
        kind = "PNG" if data.startswith(_PNG_MAGIC) else "JPEG"
        raise FsjaxError(f"{where}: {kind} file is truncated or corrupt (its end is missing)")
    size = _header_size(data)
    if size is not None and min(size) < MIN_SIDE:  # refuse before decoding anything
        _check_min_size(*size, where)
    # IMREAD_COLOR* always gives 8-bit, 3-channel BGR: grey is expanded, alpha dropped and
    # 16-bit samples scaled by 1/256.
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), _reduce_flag(size, max_side)) if data else None
    if bgr is None:
        if data.startswith(_PNG_MAGIC) or data.startswith(_JPEG_MAGIC):
            raise FsjaxError(f"{where}: PNG/JPEG file is corrupt and cannot be decoded")
        raise FsjaxError(f"{where}: not an image OpenCV can decode (use PNG or JPEG)")
    _check_min_size(bgr.shape[1], bgr.shape[0], where)
    return fit_max_side(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), max_side)


def read_image(path: str | Path, max_side: int = DEFAULT_MAX_SIDE) -> np.ndarray:
    """One image file -> ``(H, W, 3) uint8`` RGB (see :func:`decode_image`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FsjaxError(f"{path}: image file not found") from None
    except IsADirectoryError:
        raise FsjaxError(f"{path}: is a folder, not an image file") from None
    except OSError as error:
        raise FsjaxError(f"{path}: cannot read image ({error.strerror})") from None
    return decode_image(data, str(path), max_side)


# --------------------------------------------------------------------------- sources

def source_kind(source: str) -> str:
    """What ``--input`` names: "image", "folder", "video", "camera" (a bare integer that is
    not an existing path) or "synthetic" (a ``synthetic:?...`` dataset spec). Raises FsjaxError for a missing path or an unknown file type."""
    if source == "synthetic" or source.startswith("synthetic:"):
        return "synthetic"
    path = Path(source)
    if path.is_dir():
        return "folder"
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            return "video"
        return "image"  # decoding decides whether it really is one
    if source.strip().isdigit():
        return "camera"
    raise FsjaxError(f"{source}: input not found (give {describe_sources()})")


def image_files(folder: str | Path) -> list[Path]:
    """The image files of a folder (by suffix, see IMAGE_SUFFIXES), sorted by name."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FsjaxError(f"{folder}: no image files in this folder "
                         f"(looked for {', '.join(IMAGE_SUFFIXES)})")
    return files


def _capture_frames(capture: cv2.VideoCapture, where: str, max_side: int, wall_clock: bool
                    ) -> Iterator[Frame]:
    index = 0
    try:
        while True:
            ok, bgr = capture.read()
            if not ok or bgr is None:
                return
            if wall_clock:
                stamp = time.time_ns()
            else:
                stamp = int(round(capture.get(cv2.CAP_PROP_POS_MSEC) * 1e6))
            if bgr.ndim == 2:
                bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
            _check_min_size(bgr.shape[1], bgr.shape[0], where)
            rgb = fit_max_side(cv2.cvtColor(bgr[..., :3], cv2.COLOR_BGR2RGB), max_side)
            yield Frame(f"frame_{index:06d}", rgb, max(stamp, 0))
            index += 1
    finally:
        capture.release()


def video_frames(path: str | Path, max_side: int = DEFAULT_MAX_SIDE) -> Iterator[Frame]:
    """Frames of a video file; FsjaxError (at once) when OpenCV cannot open it or it holds no
    readable frame."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise FsjaxError(f"{path}: cannot open video (not a video file, or a codec OpenCV's "
                         f"FFmpeg lacks)")
    frames = _capture_frames(capture, str(path), max_side, wall_clock=False)
    first = next(frames, None)
    if first is None:
        raise FsjaxError(f"{path}: video holds no readable frame")
    return _chain(first, frames)


def _chain(first: Frame, rest: Iterator[Frame]) -> Iterator[Frame]:
    yield first
    yield from rest


def camera_frames(index: int, max_side: int = DEFAULT_MAX_SIDE) -> Iterator[Frame]:
    """Frames of a live camera (OpenCV index); FsjaxError when no camera answers."""
    capture = cv2.VideoCapture(int(index))
    if not capture.isOpened():
        capture.release()
        raise FsjaxError(f"camera {index}: cannot open camera index {index} (no such camera, "
                         f"or it is in use)")
    return _capture_frames(capture, f"camera {index}", max_side, wall_clock=True)


def _file_frames(files: list[Path], max_side: int) -> Iterator[Frame]:
    for index, path in enumerate(files):
        yield Frame(path.stem, read_image(path, max_side), index * IMAGE_PERIOD_NS)


def synthetic_frames(spec: str) -> Iterator[Frame]:
    """The test split of a ``synthetic:?...`` spec, every scene seen by the default camera
    (``fixed_camera=1`` is implied: ``fsjax infer`` takes one camera for all frames)."""
    from fsjax.data.spec import load_dataset

    if "fixed_camera=" not in spec:
        spec += ("&" if "?" in spec else ":?") + "fixed_camera=1"
    dataset = load_dataset(spec, "test")
    for index, (name, image) in enumerate(zip(dataset.names, dataset.frames)):
        yield Frame(name, np.asarray(image), index * IMAGE_PERIOD_NS)


def same_size(frames: Iterator[Frame]) -> Iterator[Frame]:
    """Pass frames through, resizing any whose size differs from the first's to that size."""
    size = None
    for frame in frames:
        height, width = frame.image.shape[:2]
        if size is None:
            size = (width, height)
        elif (width, height) != size:
            frame = dataclasses.replace(
                frame, image=cv2.resize(frame.image, size, interpolation=cv2.INTER_AREA))
        yield frame


def open_frames(source: str, max_side: int = DEFAULT_MAX_SIDE,
                max_frames: int | None = None) -> tuple[str, Iterator[Frame]]:
    """``--input`` -> (kind, iterator of :class:`Frame`), all frames the size of the first.

    Args:
      source: an image file, a folder of images (sorted by name), a video file, a camera
        index such as "0", or a ``synthetic:?seed=S&n=N`` spec (its test split).
      max_side: longer side of the frames handed out, at most (larger ones are shrunk).
      max_frames: stop after this many frames (None: all; a camera runs until interrupted).

    The source is opened here (so a missing camera or an unopenable video fails at once);
    frames are decoded lazily as the iterator is consumed.
    """
    check_integer(max_side, "frames: field 'max_side'", MIN_SIDE)
    kind = source_kind(source)
    frames = SOURCES[kind].open(source, max_side)
    frames = same_size(frames)
    if max_frames is not None:
        frames = _limit(frames, max_frames)
    return kind, frames


@dataclasses.dataclass(frozen=True)
class Source:
    """A kind of ``--input``: how a user names it, and how its frames are opened."""

    description: str
    open: Callable[[str, int], Iterator[Frame]]  # (source, max_side) -> frames


SOURCES: dict[str, Source] = {
    "image": Source(f"an image file ({', '.join(IMAGE_SUFFIXES)})",
                    lambda source, max_side: _file_frames([Path(source)], max_side)),
    "folder": Source("a folder of images (sorted by name)",
                     lambda source, max_side: _file_frames(image_files(source), max_side)),
    "video": Source(f"a video file ({', '.join(VIDEO_SUFFIXES)})", video_frames),
    "camera": Source("a camera index (0, 1, ...)",
                     lambda source, max_side: camera_frames(int(source), max_side)),
    "synthetic": Source("a synthetic:?seed=S&n=N spec (its test scenes)",
                        lambda source, max_side: synthetic_frames(source)),
}


def describe_sources() -> str:
    """Every kind of ``--input``, as help texts and errors list them."""
    return ", ".join(source.description for source in SOURCES.values())


def _limit(frames: Iterator[Frame], count: int) -> Iterator[Frame]:
    """The first ``count`` frames, without reading (from a camera: waiting for) one more."""
    if count < 1:
        return
    for index, frame in enumerate(frames, 1):
        yield frame
        if index >= count:
            return
