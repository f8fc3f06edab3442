"""Orbax checkpoints of a training run, each carrying the configs that made it.

A run directory holds ``checkpoints/`` (the last K, saved every N steps and at the end) and
``best/`` (the one with the best validation mIoU). Orbax writes each checkpoint to a
temporary folder and renames it when complete, so a process killed mid-write leaves the
previous checkpoints intact. Every checkpoint stores, beside the arrays, a JSON ``meta``
item with the model and training configs, the step and the best mIoU so far: later commands
need only ``--checkpoint DIR``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from fsjax.config import ModelConfig, from_dict
from fsjax.errors import FsjaxError

LAST = "checkpoints"
BEST = "best"


def manager(directory: Path, keep: int, read_only: bool = False) -> ocp.CheckpointManager:
    """A checkpoint manager over ``directory`` keeping the newest ``keep`` steps."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=not read_only, read_only=read_only,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(directory).resolve(), options=options, item_names=("state", "meta"))


def save(mngr: ocp.CheckpointManager, step: int, state: Any, meta: dict) -> None:
    """Save a pytree ``state`` and a JSON-serialisable ``meta`` dict as checkpoint ``step``."""
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                            meta=ocp.args.JsonSave(meta)), force=True)
    mngr.wait_until_finished()


def restore(mngr: ocp.CheckpointManager, step: int, target: Any) -> tuple[Any, dict]:
    """Restore checkpoint ``step`` into the structure (and shapes) of ``target``."""
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
    restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                          meta=ocp.args.JsonRestore()))
    return restored["state"], dict(restored["meta"])


def read_meta(mngr: ocp.CheckpointManager, step: int) -> dict:
    """Only the ``meta`` item of checkpoint ``step``."""
    restored = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(restored["meta"])


def _find(directory: Path) -> tuple[Path, str]:
    """The manager folder to load from for ``--checkpoint DIR``: best, else the latest."""
    directory = Path(directory)
    for candidate in (directory / BEST, directory / LAST, directory):
        if candidate.is_dir() and any(p.name.isdigit() for p in candidate.iterdir()):
            return candidate, candidate.name
    raise FsjaxError(f"{directory}: no checkpoint found (expected {BEST}/ or {LAST}/ with numbered "
                     f"steps from `fsjax train --out {directory}`)")


def load_for_inference(directory: Path) -> tuple[ModelConfig, dict, dict]:
    """``--checkpoint DIR`` -> (model config, ``{'params','batch_stats'}`` variables, meta).

    DIR is a training output folder (its ``best/`` is preferred, then ``checkpoints/``) or
    one of those folders itself.
    """
    folder, _ = _find(directory)
    mngr = manager(folder, keep=1_000_000, read_only=True)
    step = mngr.latest_step()
    try:
        meta = read_meta(mngr, step)
        model_config = from_dict(ModelConfig, meta["model_config"], where=f"{folder}/{step}/meta")
        restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    except FsjaxError:
        raise
    except Exception as error:  # orbax raises many types for damaged folders
        raise FsjaxError(f"{folder}/{step}: cannot read checkpoint ({type(error).__name__}: "
                         f"{str(error).splitlines()[0] if str(error) else 'damaged'})") from error
    state = restored["state"]
    variables = {"params": state["params"], "batch_stats": state["batch_stats"]}
    variables = jax.tree_util.tree_map(np.asarray, variables)
    return model_config, variables, meta


def write_json(path: Path, value: Any) -> None:
    """Write JSON atomically (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(value, indent=2, sort_keys=True))
    tmp.replace(path)
