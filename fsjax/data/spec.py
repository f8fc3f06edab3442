"""Datasets named by one spec string, as the CLI and configs name them.

* ``folder:PATH`` - ``PATH/images`` + ``PATH/masks`` (see :mod:`fsjax.data.folder`).
* ``camvid:PATH`` - SegNet-layout CamVid, free space = Road; ``camvid:PATH?free=3,4`` lists
  the free classes (here Road and Pavement).
* ``?holdout=PREFIX[,PREFIX]`` (``camvid:`` and ``folder:``) - leave whole groups of frames
  out (:mod:`fsjax.data.holdout`): train = the train frames whose names start with none of the
  prefixes, val = every train or val frame whose name starts with one (CamVid:
  ``camvid:PATH?holdout=0016E5`` validates on a sequence the model never saw). No test split.
* ``nyu:PATH`` - NYU Depth V2's labelled frames, official split, free space = floor
  (:mod:`fsjax.data.nyu`); ``nyu:PATH?floor_mat=1&min_floor=0.05`` also frees floor mats and
  keeps only frames with at least 5 % floor; ``n=50`` keeps 50 of them, evenly spaced (a
  small "own data" training set); ``unlabelled=ignore`` (test split) leaves NYU's
  unlabelled pixels out of the metrics.
* ``synthetic`` - procedural scenes rendered on the fly (:mod:`fsjax.data.synthetic`);
  ``synthetic:?seed=1&n=200&width=480&height=360&blur=1``: ``n`` frames per split (default
  64 train, 16 val/test), each split drawn from its own seeds; ``blur=1`` adds motion blur,
  ``fixed_camera=1`` uses the default camera for every frame; ``photos=DIR`` dresses floors,
  walls and furniture in patches of the photographs in DIR (:mod:`fsjax.data.synthetic.photos`),
  the floor in half the scenes, or in a share ``photo_floor=P`` of them (0: walls and furniture
  only).
* ``teacher:FRAMES?model=PATH.tflite&free=floor,rug&ignore=NAMES&min_confidence=0.6&unsure=ignore&decide=class&tta=none&val=0.1``
  - frames without masks (a folder of images, a video file, or another spec's frames:
  ``teacher:camvid:PATH?model=...``) labelled by a scene-parsing network
  (:mod:`fsjax.data.teacher`). Its options follow the last ``?``, after the wrapped spec's own:
  ``teacher:nyu:PATH?n=50?model=...``.

Options follow a ``?`` as ``key=value`` pairs joined by ``&``. A new scheme is one entry in
``SCHEMES``: a function ``(location, options, split) -> Dataset`` and how its spec is written.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Mapping

from fsjax.data import holdout
from fsjax.data.camvid import load_camvid
from fsjax.data.dataset import SPLITS, Dataset
from fsjax.data.folder import load_folder, load_folder_by_size
from fsjax.checks import parse_fraction, parse_integer
from fsjax.errors import FsjaxError


def _folder(location: str, options: Mapping[str, str], split: str) -> Dataset:
    _check_options("folder", options, ("holdout",))
    root = _required_path("folder", location)
    if "holdout" not in options:
        return load_folder(root, split)
    prefixes = holdout.parse_prefixes("folder", options["holdout"])
    if split == "test":
        return holdout.leave_out("folder", prefixes, split, None)
    train = load_folder(root, "train")
    has_val = (Path(root).expanduser() / "val").is_dir()
    return holdout.leave_out("folder", prefixes, split, train,
                             load_folder(root, "val") if has_val else None)


def _camvid(location: str, options: Mapping[str, str], split: str) -> Dataset:
    _check_options("camvid", options, ("free", "holdout"))
    free = (3,)
    if "free" in options:
        try:
            free = tuple(int(part) for part in options["free"].split(","))
        except ValueError:
            raise FsjaxError(f"camvid: option 'free={options['free']}' must be comma-separated "
                             f"class indices, e.g. free=3,4") from None
    root = _required_path("camvid", location)
    if "holdout" not in options:
        return load_camvid(root, split, free)
    prefixes = holdout.parse_prefixes("camvid", options["holdout"])
    if split == "test":  # refused before anything is read: CamVid's test split stays unseen
        return holdout.leave_out("camvid", prefixes, split, None)
    train = load_camvid(root, "train", free)
    return holdout.leave_out("camvid", prefixes, split, train,
                             load_camvid(root, "val", free))


def _nyu(location: str, options: Mapping[str, str], split: str) -> Dataset:
    from fsjax.data.nyu import load_nyu

    _check_options("nyu", options, ("floor_mat", "min_floor", "n", "unlabelled"))
    floor_mat = options.get("floor_mat", "0")
    if floor_mat not in ("0", "1"):
        raise FsjaxError(f"nyu: option 'floor_mat={floor_mat}' must be 0 or 1")
    try:
        min_floor = float(options.get("min_floor", "0"))
    except ValueError:
        raise FsjaxError(f"nyu: option 'min_floor={options['min_floor']}' must be a number "
                         f"in [0, 1), e.g. min_floor=0.05") from None
    n = parse_integer(options["n"], "nyu: option 'n'") if "n" in options else None
    return load_nyu(_required_path("nyu", location), split, floor_mat == "1", min_floor,
                    n, options.get("unlabelled", "obstacle"))


def _synthetic(location: str, options: Mapping[str, str], split: str) -> Dataset:
    # Imported here: the renderer pulls in fsjax.geometry, which the file readers do not need.
    from fsjax.data.synthetic import load_synthetic

    known = ("seed", "n", "width", "height", "blur", "fixed_camera", "photos", "photo_floor")
    _check_options("synthetic", options, known)
    if location:
        raise FsjaxError(f"synthetic: takes no path, only options, e.g. "
                         f"synthetic:?seed=1&n=200&width=480&height=360; got {location!r}")
    values = {}
    for key, minimum in (("seed", 0), ("n", 1), ("width", 8), ("height", 8), ("blur", 0),
                         ("fixed_camera", 0)):
        if key in options:
            values[key] = parse_integer(options[key], f"synthetic: option '{key}'", minimum)
    return load_synthetic(split, seed=values.get("seed", 0), n=values.get("n"),
                          width=values.get("width", 480), height=values.get("height", 360),
                          motion_blur=bool(values.get("blur", 0)),
                          fixed_camera=bool(values.get("fixed_camera", 0)),
                          photos=_photo_folder(options.get("photos")),
                          **_photo_floor(options))


def _photo_floor(options: Mapping[str, str]) -> dict[str, float]:
    """``photo_floor=P``: the share of photo-dressed scenes whose floor wears a patch."""
    if "photo_floor" not in options:
        return {}
    if "photos" not in options:
        raise FsjaxError("synthetic: option 'photo_floor' needs 'photos=DIR'")
    try:
        share = float(options["photo_floor"])
    except ValueError:
        share = -1.0
    if not 0.0 <= share <= 1.0:
        raise FsjaxError(f"synthetic: option 'photo_floor={options['photo_floor']}' must be a "
                         f"number from 0 to 1")
    return {"photo_floor": share}


def _photo_folder(folder: str | None) -> str | None:
    """``photos=DIR``'s folder, resolved (so the render cache keys on the folder itself)."""
    if folder is None:
        return None
    from fsjax.data.synthetic.photos import load_bank

    resolved = str(Path(folder).expanduser().resolve())
    load_bank(resolved)  # a missing or empty folder fails here, naming it
    return resolved


def _teacher(location: str, options: Mapping[str, str], split: str) -> Dataset:
    # Imported here: the teacher's modules are needed only by this scheme.
    from fsjax.data.teacher import load_teacher
    from fsjax.data.teacher.classes import DEFAULT_FREE, DEFAULT_IGNORE

    known = ("model", "free", "ignore", "min_confidence", "unsure", "decide", "tta", "val",
             "labels")
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise FsjaxError(f"teacher: unknown option(s) {', '.join(unknown)}; known: "
                         f"{', '.join(known)} (a wrapped spec's own options go before a second "
                         f"'?': teacher:nyu:PATH?n=50?model=M.tflite)")
    if not options.get("model"):
        raise FsjaxError("teacher: needs option 'model=PATH.tflite' (a scene-parsing model, "
                         "e.g. deeplabv3_mnv2_ade20k_int8.tflite)")
    fractions = {key: parse_fraction(options[key], f"teacher: option '{key}'")
                 for key in ("min_confidence", "val") if key in options}
    if fractions.get("val") == 1.0:
        raise FsjaxError("teacher: option 'val' must be below 1 (it leaves no train frames)")

    def names(key: str, default: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(filter(None, options[key].split(","))) if key in options else default

    return load_teacher(_required_path("teacher", location), split, options["model"],
                        names("free", DEFAULT_FREE), names("ignore", DEFAULT_IGNORE),
                        fractions.get("min_confidence"), fractions.get("val"),
                        options.get("labels"), options.get("unsure", "ignore"),
                        options.get("decide", "class"), options.get("tta", "none"))


def _mix(location: str, split: str) -> Dataset:
    from fsjax.data.mix import load_mix
    return load_mix(location, split, load_dataset)


@dataclasses.dataclass(frozen=True)
class Scheme:
    """A kind of dataset spec: how to load it, and how it is written (for help and errors).

    ``wraps``: its location may be another spec with options of its own, so this scheme's
    options are the ones after the last ``?`` (every other scheme's: after the first).
    ``whole``: its location is the whole rest of the spec (specs with options of their own),
    and it has no options.
    """

    load: Callable[[str, Mapping[str, str], str], Dataset]
    usage: str
    wraps: bool = False
    whole: bool = False


SCHEMES: dict[str, Scheme] = {
    "folder": Scheme(_folder, "folder:PATH[?holdout=P]"),
    "camvid": Scheme(_camvid, "camvid:PATH[?free=3,4&holdout=P]"),
    "nyu": Scheme(_nyu, "nyu:PATH[?floor_mat=1&min_floor=0.05&n=50&unlabelled=ignore]"),
    "synthetic": Scheme(_synthetic, "synthetic[:?seed=S&n=N&width=W&height=H&blur=1&photos=DIR]"),
    "teacher": Scheme(_teacher, "teacher:FRAMES?model=M.tflite[&free=floor,rug&ignore=C"
                                "&min_confidence=0.6&unsure=ignore&decide=class&tta=none"
                                "&val=0.1]",
                      wraps=True),
    "mix": Scheme(lambda location, options, split: _mix(location, split), "mix:SPEC|SPEC[|...]",
                  whole=True),
}


def usage() -> str:
    """Every scheme's spec, as help texts and errors list them."""
    return ", ".join(scheme.usage for scheme in SCHEMES.values())


def load_dataset(spec: str, split: str = "train") -> Dataset:
    """The dataset a spec string names (module docstring), one split of it.

    Args:
      spec: e.g. ``"camvid:/data/camvid?free=3,4"`` or ``"folder:~/robot_frames"``.
      split: "train", "val" or "test". A ``folder:`` dataset without split subfolders
        returns the same frames for every split.

    Raises:
      FsjaxError: unknown scheme or option, bad split, or any problem with the files.
    """
    if split not in SPLITS:
        raise FsjaxError(f"dataset split {split!r} is not one of {', '.join(SPLITS)}")
    scheme, _, rest = spec.partition(":")
    if scheme not in SCHEMES:
        raise FsjaxError(f"dataset {spec!r}: unknown kind {scheme!r}; known: {usage()}")
    location, query = _location_and_query(rest, SCHEMES[scheme])
    return SCHEMES[scheme].load(location, _parse_options(spec, query), split)


def _location_and_query(rest: str, scheme: Scheme) -> tuple[str, str]:
    """A spec's part after ``scheme:`` split at its first ``?`` (at its last when the scheme
    ``wraps`` another spec; not at all for a ``whole`` one)."""
    if scheme.whole:
        return rest, ""
    at = rest.rfind("?") if scheme.wraps else rest.find("?")
    return (rest, "") if at < 0 else (rest[:at], rest[at + 1:])


def load_dataset_by_size(spec: str, split: str = "test") -> list[Dataset]:
    """:func:`load_dataset`, but a ``folder:`` dataset may hold frames of several sizes: one
    :class:`Dataset` per size (other kinds, and ``?holdout=``, whose folder frames are resized
    to one size by :func:`~fsjax.data.folder.load_folder`: a list of one)."""
    scheme, _, rest = spec.partition(":")
    location, _, query = rest.partition("?")
    options = _parse_options(spec, query) if scheme == "folder" else {}
    if scheme != "folder" or split not in SPLITS or "holdout" in options:
        return [load_dataset(spec, split)]
    _check_options("folder", options, ())
    return load_folder_by_size(_required_path("folder", location), split)


def _parse_options(spec: str, query: str) -> dict[str, str]:
    options: dict[str, str] = {}
    for item in filter(None, query.split("&")):
        key, equals, value = item.partition("=")
        if not equals or not key:
            raise FsjaxError(f"dataset {spec!r}: option {item!r} is not key=value")
        if key in options:
            raise FsjaxError(f"dataset {spec!r}: option {key!r} given twice")
        options[key] = value
    return options


def _check_options(scheme: str, options: Mapping[str, str], known: tuple[str, ...]) -> None:
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise FsjaxError(f"{scheme}: unknown option(s) {', '.join(unknown)}; "
                         f"known: {', '.join(known) or 'none'}")


def _required_path(scheme: str, location: str) -> str:
    if not location:
        raise FsjaxError(f"{scheme}: needs a path, as {scheme}:PATH")
    return location
