"""The rows of a global batch that one process holds, and the global batch built from them.

In a multi-process run every process draws the same global batch indices and transfers only
the rows its own devices hold, so results do not depend on the process count. Data loading
(:mod:`fsjax.data.batches`) and scale-out training (:mod:`fsjax.distributed`) both use this;
it imports neither.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding


def local_rows(sharding: NamedSharding, batch_size: int) -> slice:
    """The rows of a global batch that this process's devices hold (contiguous on a 1-D mesh)."""
    indices = sharding.addressable_devices_indices_map((batch_size,)).values()
    starts = [index[0].start or 0 for index in indices]
    stops = [batch_size if index[0].stop is None else index[0].stop for index in indices]
    rows = slice(min(starts), max(stops))
    if sum(b - a for a, b in zip(starts, stops)) != rows.stop - rows.start:
        raise ValueError(f"this process's batch rows are not contiguous: {list(zip(starts, stops))}")
    return rows


def process_local_batch(sharding: NamedSharding, images: np.ndarray, labels: np.ndarray,
                        indices: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """The global batch ``(images[indices], labels[indices])``, gathering only this process's rows.

    Args:
      sharding: the batch sharding (leading axis over ``data``).
      images: ``(N, S, S, 3) uint8`` host frames; labels ``(N, S, S) uint8``.
      indices: ``(B,) int64`` global batch indices, computed identically in every process.

    Returns:
      Global ``(B, S, S, 3)`` and ``(B, S, S)`` arrays sharded by ``sharding``.
    """
    rows = local_rows(sharding, len(indices))
    mine = indices[rows]
    return tuple(jax.make_array_from_process_local_data(sharding, part[mine],
                                                        (len(indices),) + part.shape[1:])
                 for part in (images, labels))
