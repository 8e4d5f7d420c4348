"""Figure of a retargeting patch layout (thesis Sec. 4.2.3, Fig. 4.3): cores coloured so neighbours differ, and the
overlap coverage |P(v)|, on a SynthFaceDB neutral.

    python -m experiments.patch_layout --resolution 95k --patches 400 --rings 6 --out docs/images

Writes ``patch_layout.png`` (front and three-quarter views of the cores, then of the coverage) and
prints the layout's statistics (patches, core and patch sizes, coverage), which it also writes to
``patch_layout.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from facejax.data import synthfaces as sf
from facejax.render import preview
from facejax.retarget import patches


def layout_stats(lay: patches.PatchLayout) -> dict:
    sizes = lay.sizes
    cores = np.bincount(np.asarray(lay.core), minlength=lay.n_patches)
    cover = patches.coverage(lay)
    return {"patches": int(lay.n_patches), "vertices": int(lay.n_verts), "overlap_rings": lay.overlap_rings,
            "core_size_mean": float(cores.mean()), "core_size_min": int(cores.min()), "core_size_max": int(cores.max()),
            "patch_size_mean": float(sizes.mean()), "patch_size_min": int(sizes.min()),
            "patch_size_max": int(sizes.max()), "coverage_mean": float(cover.mean()), "coverage_max": int(cover.max()),
            "neighbour_pairs": int(len(np.asarray(lay.pairs)))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--resolution", default="95k")
    p.add_argument("--patches", type=int, default=400)
    p.add_argument("--rings", type=int, default=6)
    p.add_argument("--size", type=int, default=420)
    p.add_argument("--out", default="out/experiments/patch_layout")
    args = p.parse_args(argv)
    top = sf.topology.grid_for(args.resolution)
    verts = np.asarray(sf.face(sf.mean_identity(), top.uv))
    lay = patches.build_patch_layout(verts, top.faces, args.patches, args.rings)
    stats = layout_stats(lay)
    faces = np.asarray(top.faces)
    views = []
    for mode in ("core", "coverage"):
        colours = patches.layout_colors(lay, mode)
        for yaw in (0.0, 35.0):
            views.append(preview.render(verts, faces, colours, size=args.size, yaw_deg=yaw))
    img = preview.to_srgb(preview.grid_image(views, 2, 2))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    Image.fromarray(np.round(img * 255).astype(np.uint8)).save(out / "patch_layout.png")
    (out / "patch_layout.json").write_text(json.dumps(stats, indent=2) + "\n")
    print(json.dumps(stats))
    return out / "patch_layout.png"


if __name__ == "__main__":
    main()
