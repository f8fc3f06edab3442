"""A picture of photo-dressed scenes (``synthetic:?photos=DIR``): the first training scenes of
a seed, each rendered with and without the photo patches, true freespace outlined (figures.outline).

    python experiments/photo_scenes.py --photos ../shared/data/camvid/train --out docs/synthetic_photos.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import figures  # noqa: E402  (its outline and grid: the README's other scene pictures)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", required=True, help="folder of photographs")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--width", type=int, default=240)
    parser.add_argument("--height", type=int, default=180)
    args = parser.parse_args(argv)

    import numpy as np

    from fsjax import visualize
    from fsjax.data.synthetic import render_batch, split_seed
    from fsjax.data.synthetic.photos import load_bank
    from fsjax.errors import FsjaxError

    try:
        load_bank(str(Path(args.photos).resolve()))
    except FsjaxError as error:
        print(f"photo_scenes: {error}", file=sys.stderr)
        return 2
    seeds = [split_seed(args.seed, "train", k) for k in range(args.frames)]
    tiles = []
    for photos in (None, str(Path(args.photos).resolve())):
        frames, _, _ = render_batch(seeds, args.width, args.height, boundary=False, photos=photos)
        tiles += [figures.outline(rgb, free) for rgb, free in
                  zip(np.asarray(frames.rgb), np.asarray(frames.free))]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    visualize.write_png(args.out, figures.grid(tiles, args.frames, args.width))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
