"""Finding frame/mask file pairs, and reporting every problem with them in one error."""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

from fsjax.errors import FsjaxError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
MAX_PROBLEM_LINES = 20


class Pair(NamedTuple):
    """One frame and its mask, matched by file stem."""

    name: str
    frame: Path
    mask: Path


def raise_if_problems(where: str, problems: Sequence[str]) -> None:
    """Raise one :class:`FsjaxError` listing every problem (capped), if there are any.

    The message is a summary line (``where: N problems``) and one indented line per problem,
    at most ``MAX_PROBLEM_LINES`` of them followed by ``... and K more``.
    """
    if not problems:
        return
    count = len(problems)
    lines = [f"{where}: {count} problem{'s' if count > 1 else ''} found"]
    lines += [f"  {problem}" for problem in problems[:MAX_PROBLEM_LINES]]
    if count > MAX_PROBLEM_LINES:
        lines.append(f"  ... and {count - MAX_PROBLEM_LINES} more")
    raise FsjaxError("\n".join(lines))


def list_images(folder: Path, show: Callable[[Path], str],
                problems: list[str]) -> dict[str, Path]:
    """Image files in ``folder`` (not recursive) by stem; hidden and non-image files skipped.

    Appends to ``problems`` when the folder is missing, empty, or has two images of one stem.
    """
    if not folder.is_dir():
        problems.append(f"{show(folder)}: missing folder" if not folder.exists()
                        else f"{show(folder)}: not a folder")
        return {}
    by_stem: dict[str, list[Path]] = collections.defaultdict(list)
    for path in sorted(folder.iterdir()):
        if (path.name.startswith(".") or path.suffix.lower() not in IMAGE_EXTENSIONS
                or not path.is_file()):
            continue
        by_stem[path.stem].append(path)
    if not by_stem:
        problems.append(f"{show(folder)}: no images (looked for "
                        f"{', '.join(IMAGE_EXTENSIONS)} files)")
    for stem, paths in by_stem.items():
        if len(paths) > 1:
            problems.append(f"{show(folder)}: several files named '{stem}' "
                            f"({', '.join(p.name for p in paths)}); keep one")
    return {stem: paths[0] for stem, paths in by_stem.items()}


def pair_by_stem(frame_dir: Path, mask_dir: Path, show: Callable[[Path], str],
                 problems: list[str]) -> list[Pair]:
    """Frames of ``frame_dir`` matched with the masks of ``mask_dir`` of the same stem.

    Every frame without a mask and every mask without a frame is appended to ``problems``.

    Returns:
      The matched pairs, sorted by name.
    """
    frames = list_images(frame_dir, show, problems)
    masks = list_images(mask_dir, show, problems)
    if frames and masks:
        for stem in sorted(frames.keys() - masks.keys()):
            problems.append(f"{show(frames[stem])}: no mask '{stem}.*' in {show(mask_dir)}")
        for stem in sorted(masks.keys() - frames.keys()):
            problems.append(f"{show(masks[stem])}: no frame '{stem}.*' in {show(frame_dir)}")
    return [Pair(stem, frames[stem], masks[stem]) for stem in sorted(frames.keys() & masks.keys())]


def relative_to(root: Path) -> Callable[[Path], str]:
    """A path formatter for messages: paths under ``root`` shown relative to it."""
    def show(path: Path) -> str:
        try:
            return str(path.relative_to(root)) or "."
        except ValueError:
            return str(path)
    return show
