"""Benchmark peers of fsjax: the same network in PyTorch, and ONNX Runtime on fsjax's export.

:func:`load_peers` returns the :class:`fsjax.bench.Peer` objects whose packages are
installed (``pip install -e '.[bench]'``) and a note for each group that is not.
"""

from __future__ import annotations

import importlib


def load_peers(threads: int) -> tuple[list, list[str]]:
    """(peers, notes): every available peer, using ``threads`` threads; why others are missing."""
    peers, notes = [], []
    for module in ("torch_freespace", "onnx_runtime", "openvino_peer"):
        try:
            peers += importlib.import_module(f"{__name__}.{module}").peers(threads)
        except ImportError as error:
            notes.append(f"{module}: unavailable ({error})")
    return peers, notes
