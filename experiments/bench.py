"""Benchmark suite: fsjax vs PyTorch (eager, torch.compile, bf16 autocast) and ONNX Runtime.

Same as ``fsjax bench``; all flags pass through (``python experiments/bench.py --json``).
Needs the bench extra for the peers: ``pip install -e '.[bench]'``.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fsjax.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
