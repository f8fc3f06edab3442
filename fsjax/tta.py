"""Test-time augmentation: the network's output on a frame averaged with that on its mirror.

``tta="none"`` is the plain forward pass (its logits, unchanged). ``tta="flip"`` runs the
network on the frames and on their horizontal mirrors (mirrored before preprocessing, so the
Sobel/Laplacian aux input is that of the mirrored frame), mirrors the second output back and
averages the two softmax probabilities; it returns their log, so anything that takes logits
(the argmax, the bilinear map back to the frame) takes it too. Cost: two forward passes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fsjax import preprocess
from fsjax.errors import FsjaxError

TTA_MODES = ("none", "flip")


def check_tta(tta: str) -> str:
    if tta not in TTA_MODES:
        raise FsjaxError(f"tta must be one of {', '.join(TTA_MODES)}, got {tta!r}")
    return tta


def frame_logits(model, variables, frames: jax.Array, tta: str = "none",
                 network=None) -> jax.Array:
    """``(B, H, W, 3) uint8`` frames -> ``(B, S, S, 2)`` logits (log-probabilities with flip)
    of the bottom ``model.config.keep`` of each frame's rows.

    ``network`` ``(variables, image, aux) -> logits`` replaces ``model.apply`` (another
    runtime, :class:`fsjax.runtime.Predictor`)."""
    config = model.config
    network = network or model.apply

    def logits_of(batch):
        image, aux = preprocess.preprocess(batch, config.size, config.keep)
        return network(variables, image, aux if config.aux else None)

    if check_tta(tta) == "none":
        return logits_of(frames)
    both = logits_of(jnp.concatenate([frames, frames[:, :, ::-1]]))  # one batch, one compile
    plain, mirrored = jnp.split(both, 2)
    probabilities = (jax.nn.softmax(plain, -1) + jax.nn.softmax(mirrored[:, :, ::-1], -1)) / 2
    return jnp.log(jnp.maximum(probabilities, 1e-30))
