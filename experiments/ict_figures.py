"""A render sheet of the ICT-FaceKit head with all its parts (:mod:`facejax.synth.ict_head`).

    python -m experiments.ict_figures --out docs/images

Writes ``ict_render_sheet.png``: rows are identities (``ICT.sample_identity(PRNGKey(i))``), columns
expressions (default neutral, smile, jawOpen), each a Mitsuba render (``ict_head.render``: the
two-layer skin, eyes, eyelashes, teeth, gums and tongue, hair, shoulders, backdrop, under the
procedural studio map) from a camera turned by a per-identity yaw. Prints each render's time and
the total. Defaults (4 x 3 at 256 px, 16 spp, hair "auto") take 4-6 minutes on 2 CPU cores;
``--size``, ``--spp``, ``--identities``, ``--expressions`` and ``--hair shell`` make it cheaper.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np
from PIL import Image

from facejax.data.ict.model import ICT
from facejax.synth import ict_head

EXPRESSIONS = ("neutral", "smile", "jawOpen")
YAWS = (-20.0, 12.0, -8.0, 22.0)              # degrees, per identity (cycled)


def sheet(path: Path, *, identities=range(4), expressions=EXPRESSIONS, size: int = 256, spp: int = 16,
          irradiance_samples: int = 128, hair="auto", yaws=YAWS, seed: int = 0) -> dict:
    """Render the sheet into ``path``; returns the seconds per render and in total."""
    rows, times = [], []
    t_all = time.perf_counter()
    for k, i in enumerate(identities):
        ident = ICT.sample_identity(jax.random.PRNGKey(int(i)))
        cam = ict_head.portrait_camera(size, yaw_deg=float(yaws[k % len(yaws)]))
        row = []
        for e in expressions:
            b = None if e == "neutral" else ICT.blendweights(e)
            t0 = time.perf_counter()
            r = ict_head.render(ident, b, cam, hair=hair, spp=spp, irradiance_samples=irradiance_samples, seed=seed)
            times.append(time.perf_counter() - t0)
            print(f"identity {i} {e}: {times[-1]:.1f} s", flush=True)
            row.append(r.srgb)
        rows.append(np.concatenate(row, 1))
    img = np.concatenate(rows, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)).save(path)
    total = time.perf_counter() - t_all
    print(f"{path}: {len(times)} renders, median {np.median(times):.1f} s, total {total:.0f} s")
    return {"seconds": times, "total_s": total, "path": str(path)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/images")
    ap.add_argument("--identities", type=int, default=4, help="rows: identities 0..n-1")
    ap.add_argument("--expressions", default=",".join(EXPRESSIONS),
                    help="columns: comma-separated ICT shape or SynthFaceDB expression names")
    ap.add_argument("--size", type=int, default=256, help="pixels per render (square)")
    ap.add_argument("--spp", type=int, default=16, help="camera samples per pixel")
    ap.add_argument("--irradiance-samples", type=int, default=128)
    ap.add_argument("--hair", choices=("auto", "shell", "strands", "none"), default="auto",
                    help="auto: strands for hair longer than 60 mm, else the shell")
    args = ap.parse_args(argv)
    return sheet(Path(args.out) / "ict_render_sheet.png", identities=range(args.identities),
                 expressions=tuple(e for e in args.expressions.split(",") if e), size=args.size, spp=args.spp,
                 irradiance_samples=args.irradiance_samples, hair=False if args.hair == "none" else args.hair)


if __name__ == "__main__":
    main()
