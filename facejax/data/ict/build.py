"""Rebuild the compact ICT model that ships with the package from an ICT-FaceKit ``FaceXModel/`` folder
(upstream, or the reduced form whose shape files keep only their ``v`` lines)::

    python -m facejax.data.ict.build path/to/ICT-FaceKit/FaceXModel [--out facejax/data/ict/ict_facekit.npz]

It prints the file's size and the largest deviation of the stored positions from the folder's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from facejax.data.ict import facekit


def deviation_mm(a: facekit.FaceKit, b: facekit.FaceKit) -> float:
    """Largest |difference| in mm between the vertex positions of every shape of two loaded models."""
    if a.identity.shape != b.identity.shape or a.expression.shape != b.expression.shape:
        raise ValueError("the two models have different numbers of shapes")
    dev = np.abs(a.neutral - b.neutral).max()
    for x, y in ((a.identity, b.identity), (a.expression, b.expression), (a.extra, b.extra)):
        for i in range(len(x)):       # one shape at a time: float64 copies of all 155 would be 100 MB
            dev = max(dev, np.abs((a.neutral + x[i]) - (b.neutral + y[i])).max())
    return float(dev)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="an ICT-FaceKit FaceXModel folder")
    ap.add_argument("--out", default=str(facekit.COMPACT_PATH), help="where to write the .npz")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    kit = facekit.load_folder(args.folder)
    t1 = time.perf_counter()
    from facejax.data.ict import anatomy
    path = facekit.save_compact(kit, args.out, turns=anatomy.local_rotations(kit))
    back = facekit.load_compact(path)
    print(f"read {args.folder} in {t1 - t0:.2f} s: {len(kit.identity)} identities, {len(kit.expression)} expressions")
    print(f"wrote {path}: {path.stat().st_size / 1e6:.2f} MB; max deviation from the folder "
          f"{deviation_mm(kit, back):.4f} mm")


if __name__ == "__main__":
    main()
