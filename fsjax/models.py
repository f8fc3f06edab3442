"""Trained models that ship with fsjax, run by name: ``--checkpoint indoor`` in every command,
``fsjax.load_predictor("indoor")`` in Python.

A shipped model is one ``.npz`` file in ``fsjax/weights/``: its weights in bfloat16 (half the
bytes of float32; the freespace maps it gives are measured against the float32 run's in
experiments/RESULTS.md), its BatchNorm statistics in float32, and a JSON ``meta`` entry with
its model config and provenance (data, teacher, licences, command, commit). A folder of that
name in the working directory wins over the shipped model, so a user's own run is never
shadowed.

``python -m fsjax.models RUN NAME`` writes one from a training run (``--describe`` adds the
provenance text).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from pathlib import Path
from typing import Optional

import ml_dtypes
import numpy as np

from fsjax.config import ModelConfig, from_dict, to_dict
from fsjax.errors import FsjaxError

FOLDER = Path(__file__).resolve().parent / "weights"
SUFFIX = ".npz"
META = "__meta__"
SEPARATOR = "/"


def _file(name: str | Path) -> Path:
    """Where shipped model ``name`` is stored."""
    return FOLDER / f"{name}{SUFFIX}"


def names() -> tuple[str, ...]:
    """The shipped models' names."""
    return tuple(sorted(p.stem for p in FOLDER.glob(f"*{SUFFIX}")))


def shipped(name: str | Path) -> Optional[Path]:
    """The file of shipped model ``name``, or None when ``name`` is a path that exists (a
    user's run) or no shipped model has that name."""
    if Path(name).exists() or str(name) not in names():
        return None
    return _file(name)


def export_folder(name: str | Path) -> Path:
    """Where the ONNX exports of shipped model ``name`` are cached (the installed package may
    be read-only): ``$FSJAX_CACHE/shipped/NAME-HASH``, a temporary folder with the cache off;
    HASH is the file's, so a newer model never reuses an older one's exports."""
    from fsjax.data.decode import cache_dir

    digest = hashlib.sha256(_file(name).read_bytes()).hexdigest()[:12]
    root = cache_dir() or Path(tempfile.gettempdir()) / "fsjax"
    return root / "shipped" / f"{name}-{digest}"


def _flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    flat = {}
    for key, value in tree.items():
        path = f"{prefix}{SEPARATOR}{key}" if prefix else key
        flat.update(_flatten(value, path) if isinstance(value, dict) else {path: value})
    return flat


def _unflatten(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for path, value in flat.items():
        *parents, leaf = path.split(SEPARATOR)
        node = tree
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    return tree


def pack(model_config: ModelConfig, variables: dict, provenance: dict) -> dict[str, np.ndarray]:
    """The ``.npz`` entries of a shipped model: ``params`` in bfloat16 (stored as its uint16
    bits, which numpy can save), ``batch_stats`` in float32, the meta as JSON bytes."""
    entries = {}
    for path, value in _flatten({"params": variables["params"]}).items():
        entries[path] = np.asarray(value, np.float32).astype(ml_dtypes.bfloat16).view(np.uint16)
    for path, value in _flatten({"batch_stats": variables["batch_stats"]}).items():
        entries[path] = np.asarray(value, np.float32)
    meta = {"model_config": to_dict(model_config), "provenance": provenance}
    entries[META] = np.frombuffer(json.dumps(meta, indent=1).encode(), np.uint8)
    return entries


def _meta(entries: dict[str, np.ndarray], where: str) -> tuple[ModelConfig, dict]:
    """The meta entry of :func:`pack`'s entries -> (model config, meta)."""
    meta = json.loads(bytes(entries[META]).decode())
    return from_dict(ModelConfig, meta["model_config"], where=f"{where}: meta"), meta


def unpack(entries: dict[str, np.ndarray], where: str) -> tuple[ModelConfig, dict, dict]:
    """:func:`pack`'s entries -> (model config, float32 variables, meta)."""
    model_config, meta = _meta(entries, where)
    flat = {}
    for path, value in entries.items():
        if path == META:
            continue
        if path.startswith("params"):
            value = value.view(ml_dtypes.bfloat16)
        flat[path] = value.astype(np.float32)
    variables = _unflatten(flat)
    meta["weights"] = "shipped (bfloat16)"
    return model_config, {"params": variables["params"],
                          "batch_stats": variables["batch_stats"]}, meta


def _read(name: str | Path, keys: Optional[list[str]] = None) -> dict[str, np.ndarray]:
    """Entries ``keys`` (all by default) of shipped model ``name``'s file."""
    path = _file(name)
    try:
        with np.load(path) as data:
            return {key: data[key] for key in (data.files if keys is None else keys)}
    except (OSError, ValueError, KeyError) as error:
        raise FsjaxError(f"{path}: cannot read the shipped model ({error})") from error


def load(name: str | Path) -> tuple[ModelConfig, dict, dict]:
    """Shipped model ``name`` -> (model config, ``{'params','batch_stats'}``, meta)."""
    return unpack(_read(name), str(_file(name)))


def model_config(name: str | Path) -> ModelConfig:
    """Shipped model ``name``'s config, read without its weights."""
    return _meta(_read(name, [META]), str(_file(name)))[0]


def write(run: str | Path, name: str, provenance: dict) -> Path:
    """Pack training run ``run`` (its ``best/`` or latest checkpoint, EMA weights where it has
    them) as shipped model ``name``; returns the file."""
    from fsjax.checkpoint import load_for_inference

    model_config, variables, meta = load_for_inference(Path(run))
    provenance = {**provenance, "trained_steps": meta.get("step"), "weights": meta["weights"]}
    path = _file(name)
    FOLDER.mkdir(exist_ok=True)
    np.savez_compressed(path, **pack(model_config, variables, provenance))
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Pack a training run as a shipped model.")
    parser.add_argument("run", help="training output folder")
    parser.add_argument("name", help="the model's name, e.g. indoor")
    parser.add_argument("--describe", default="{}",
                        help="provenance as a JSON object (data, teacher, licences, command, commit)")
    args = parser.parse_args(argv)
    try:
        provenance = json.loads(args.describe)
        if not isinstance(provenance, dict):
            raise FsjaxError(f"--describe: a JSON object is expected, not {type(provenance).__name__}")
        path = write(args.run, args.name, provenance)
    except json.JSONDecodeError as error:
        parser.exit(2, f"fsjax.models: error: --describe: not JSON ({error})\n")
    except FsjaxError as error:
        parser.exit(2, f"fsjax.models: error: {error}\n")
    print(f"{path}: {path.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
