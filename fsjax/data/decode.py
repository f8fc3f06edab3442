"""Decoding frame/mask pairs once: in parallel, cached in memory and on disk.

Decoded arrays are cached twice, both keyed by the list of files with their sizes and
modification times (so editing, adding or removing a file invalidates the entry):

* in memory, for the life of the process (the last ``MEMORY_ENTRIES`` datasets);
* on disk, under ``$FSJAX_CACHE`` (default ``~/.cache/fsjax``), as raw ``.npy`` files that
  load in a fraction of a second. ``FSJAX_CACHE=off`` disables the disk cache. Entries are
  never pruned; delete the folder to reclaim the space.

Only a fully valid decode is cached, so every load of a broken dataset reports its problems.
"""

from __future__ import annotations

import collections
import concurrent.futures
import hashlib
import json
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Callable, Optional, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from fsjax.data.files import Pair

CACHE_ENV = "FSJAX_CACHE"
CACHE_VERSION = 1
MEMORY_ENTRIES = 4
MAX_THREADS = 8

# Turns a raw decoded mask (cv2.IMREAD_UNCHANGED: any shape and dtype) into
# ``((H, W) uint8, None)``, or into ``(None, "what is wrong")``.
MaskReader = Callable[[np.ndarray], tuple[Optional[np.ndarray], Optional[str]]]

Decoded = tuple[np.ndarray, np.ndarray]  # frames (N, H, W, 3) uint8, masks (N, H, W) uint8

_memory: collections.OrderedDict[str, Decoded] = collections.OrderedDict()
_memory_lock = threading.Lock()


def cache_dir() -> Optional[Path]:
    """The on-disk cache folder, or None when ``$FSJAX_CACHE`` is ``off`` (or 0/none/false)."""
    value = os.environ.get(CACHE_ENV, "")
    if value.lower() in ("off", "0", "none", "false"):
        return None
    return Path(value).expanduser() if value else Path.home() / ".cache" / "fsjax"


def decode_pairs(pairs: Sequence[Pair], read_mask: MaskReader, show: Callable[[Path], str],
                 problems: list[str], description: str = "frames") -> Optional[Decoded]:
    """Decode every pair (or fetch it from the cache) and check it.

    Args:
      pairs: frames and masks to decode, in output order.
      read_mask: checks and converts one raw mask (see ``MaskReader``); part of the cache key.
      show: formats a path for problem messages.
      problems: every problem found (unreadable file, bad mask, frames of another size, mask
        of another size than its frame) is appended here.
      description: label of the progress bar.

    Returns:
      ``(frames (N, H, W, 3) uint8 RGB, masks (N, H, W) uint8)``, read-only, or None when a
      problem was found.
    """
    if not pairs:
        return None
    key = _cache_key(pairs, read_mask)
    with _memory_lock:
        if key in _memory:
            _memory.move_to_end(key)
            return _memory[key]
    decoded = _load_from_disk(key, len(pairs))
    if decoded is None:
        decoded = _decode_all(pairs, read_mask, show, problems, description)
        if decoded is None:
            return None
        _save_to_disk(key, decoded)
    for array in decoded:
        array.setflags(write=False)
    with _memory_lock:
        _memory[key] = decoded
        while len(_memory) > MEMORY_ENTRIES:
            _memory.popitem(last=False)
    return decoded


def clear_memory_cache() -> None:
    """Forget the decoded datasets held in memory (the disk cache stays)."""
    with _memory_lock:
        _memory.clear()


def _cache_key(pairs: Sequence[Pair], read_mask: MaskReader) -> str:
    files = []
    for pair in pairs:
        for path in (pair.frame, pair.mask):
            stat = path.stat()
            files.append((str(path.resolve()), stat.st_size, stat.st_mtime_ns))
    reader = f"{read_mask.__module__}.{read_mask.__qualname__}"
    text = json.dumps([CACHE_VERSION, reader, [p.name for p in pairs], files])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _read_image(path: Path, flags: int) -> tuple[Optional[np.ndarray], Optional[str]]:
    # imdecode of the bytes: a clear OSError for missing/unreadable files, and no OpenCV
    # warning on stderr for files that are not images.
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as error:
        return None, f"cannot read file ({error.strerror or error})"
    if not data.size:
        return None, "empty file"
    truncated = _truncation(data)
    # A PNG without its end chunk is not decoded at all: libpng would print to stderr.
    image = None if truncated and truncated.startswith("PNG") else cv2.imdecode(data, flags)
    if image is None:
        if truncated:
            return None, f"truncated {truncated} ({data.size} bytes); re-export or remove it"
        return None, "not a readable image"
    return image, None


def _truncation(data: np.ndarray) -> Optional[str]:
    """``"PNG file ..."`` / ``"JPEG file ..."`` when a file of that kind lacks its end marker."""
    head, tail = data[:8].tobytes(), data[-64:].tobytes()
    if head == b"\x89PNG\r\n\x1a\n" and b"IEND" not in tail:
        return "PNG file (no IEND chunk at its end)"
    if head[:2] == b"\xff\xd8" and b"\xff\xd9" not in tail:
        return "JPEG file (no end-of-image marker)"
    return None


def _decode_one(pair: Pair, read_mask: MaskReader, show: Callable[[Path], str]):
    problems = []
    frame, problem = _read_image(pair.frame, cv2.IMREAD_COLOR)
    if problem:
        problems.append(f"{show(pair.frame)}: {problem}")
    else:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    raw, problem = _read_image(pair.mask, cv2.IMREAD_UNCHANGED)
    mask = None
    if problem:
        problems.append(f"{show(pair.mask)}: {problem}")
    else:
        mask, problem = read_mask(raw)
        if problem:
            problems.append(f"{show(pair.mask)}: {problem}")
    if frame is not None and mask is not None and mask.shape != frame.shape[:2]:
        problems.append(f"{show(pair.mask)}: mask is {_hw(mask.shape)} but its frame "
                        f"{show(pair.frame)} is {_hw(frame.shape)}")
        mask = None
    return frame, mask, problems


def decode_pairs_by_size(pairs: Sequence[Pair], read_mask: MaskReader,
                         show: Callable[[Path], str], problems: list[str],
                         description: str = "frames") -> list[tuple[list[int], Decoded]]:
    """Like :func:`decode_pairs`, but the frames may differ in size (users' own photos): one
    ``(indices into pairs, (frames, masks))`` group per frame size, in order of first
    appearance; ``[]`` when a problem was found. Not cached."""
    results = _decode_each(pairs, read_mask, show, description)
    found = [problem for _, _, pair_problems in results for problem in pair_problems]
    problems.extend(found)
    if found or not pairs:
        return []
    groups: dict[tuple, list[int]] = {}
    for i, (frame, _, _) in enumerate(results):
        groups.setdefault(frame.shape[:2], []).append(i)
    return [(indices, (np.stack([results[i][0] for i in indices]),
                       np.stack([results[i][1] for i in indices])))
            for indices in groups.values()]


def _decode_each(pairs, read_mask, show, description) -> list:
    threads = max(1, min(MAX_THREADS, os.cpu_count() or 1, len(pairs)))
    with concurrent.futures.ThreadPoolExecutor(threads) as pool:
        return list(tqdm(pool.map(lambda pair: _decode_one(pair, read_mask, show), pairs),
                         total=len(pairs), desc=f"decoding {description}", unit="frame",
                         disable=None, leave=False))


def _decode_all(pairs, read_mask, show, problems, description) -> Optional[Decoded]:
    results = _decode_each(pairs, read_mask, show, description)
    found = [problem for _, _, pair_problems in results for problem in pair_problems]
    sizes = collections.Counter(frame.shape[:2] for frame, _, _ in results if frame is not None)
    if sizes:
        # The most common size is the dataset's; every frame of another size is reported.
        (size, count), = sizes.most_common(1)
        for pair, (frame, _, _) in zip(pairs, results):
            if frame is not None and frame.shape[:2] != size:
                found.append(f"{show(pair.frame)}: frame is {_hw(frame.shape)}, expected "
                             f"{_hw(size)} like {count} other frame{'s' if count > 1 else ''}")
    problems.extend(found)
    if found:
        return None
    frames = np.stack([frame for frame, _, _ in results])
    masks = np.stack([mask for _, mask, _ in results])
    return frames, masks


def _hw(shape) -> str:
    return f"{shape[0]}x{shape[1]}"


def _load_from_disk(key: str, count: int) -> Optional[Decoded]:
    root = cache_dir()
    if root is None or not (root / key).is_dir():
        return None
    try:
        # mmap + copy reads far faster than np.load's buffered read.
        frames = np.array(np.load(root / key / "frames.npy", mmap_mode="r"))
        masks = np.array(np.load(root / key / "masks.npy", mmap_mode="r"))
    except (OSError, ValueError):
        return None  # a damaged entry is decoded afresh and rewritten
    if (frames.dtype != np.uint8 or masks.dtype != np.uint8 or frames.ndim != 4
            or frames.shape[0] != count or masks.shape != frames.shape[:3]):
        return None
    return frames, masks


def _save_to_disk(key: str, decoded: Decoded) -> None:
    root = cache_dir()
    if root is None:
        return
    staging = None
    try:
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=root))
        np.save(staging / "frames.npy", decoded[0])
        np.save(staging / "masks.npy", decoded[1])
        if (root / key).exists():
            shutil.rmtree(root / key, ignore_errors=True)  # a damaged entry
        staging.rename(root / key)  # atomic; fails harmlessly if another process won the race
        staging = None
    except OSError:
        pass  # an unwritable cache only costs the next load its decoding time
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
