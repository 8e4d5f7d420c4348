"""Two-layer skin render of a SynthFaceDB head with Mitsuba (issue 5's speed figure).

A ``--vertices`` (default 50k) head, ``--size`` (512) square image, ``--spp`` (64) camera samples,
the procedural studio environment map: :func:`facejax.render.skin.render` with every pass (ray-traced
irradiance with shadows, surface diffusion, path-traced camera pass, coverage mask and AOVs). The
first call includes Mitsuba's LLVM kernel compilation; ``median_s`` is over ``--repeats`` later calls.
Target: under 10 s on 2 CPU cores with the ``llvm_ad_rgb`` variant. ``--quick``: 5k vertices, 128^2.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from benchmarks import _harness
from facejax.data import synthfaces as sf
from facejax.render import _mitsuba, camera, lighting, skin

NAME = "skin_render"
TARGET_SECONDS = 10.0


def main(argv: list[str] | None = None):
    p = _harness.parser(NAME, __doc__)
    p.add_argument("--vertices", type=int, default=None)
    p.add_argument("--size", type=int, default=None)
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--image", default=None, help="also save the sRGB render as this PNG")
    args = p.parse_args(argv)
    V = args.vertices or (5000 if args.quick else 50000)
    size = args.size or (128 if args.quick else 512)
    top = sf.topology.grid_for(V)
    ident = sf.sample_identity(jax.random.PRNGKey(0))
    verts = np.asarray(sf.face(ident, top.uv), np.float64)
    albedo = np.asarray(sf.albedo(ident, top.uv), np.float64)
    cam = camera.camera(size, size, eye=(0.0, 0.0, 700.0), target=(0.0, -20.0, 0.0))
    env = lighting.envmap_emitter(lighting.studio())
    go = lambda: skin.render(verts, top.faces, cam, albedo=albedo, uv=top.uv, envmap=env, spp=args.spp)
    t0 = time.perf_counter()
    first = go()
    cold = time.perf_counter() - t0
    timing = _harness.time_fn(go, warmup=0, repeats=1 if args.quick else args.repeats)
    passes = go().seconds
    if args.image:
        from PIL import Image

        Image.fromarray(np.round(first.srgb * 255).astype(np.uint8)).save(args.image)
    sizes = {"vertices": len(verts), "width": size, "height": size, "spp": args.spp}
    r = _harness.row("skin_render", sizes, timing, cold_first_s=cold, passes_s=passes,
                     variant=_mitsuba.variant(), meets_target=timing["median_s"] < TARGET_SECONDS,
                     skin_pixels=int((first.mask > 0.5).sum()))
    print(f"{sizes}: cold {cold:.2f} s, median {timing['median_s']:.2f} s ({_mitsuba.variant()}); passes "
          + ", ".join(f"{k} {v:.2f}" for k, v in passes.items()), flush=True)
    return _harness.write_record(NAME, {"settings": {"target_seconds": TARGET_SECONDS, "envmap": "lighting.studio()"},
                                        "rows": [r]}, args.out)


if __name__ == "__main__":
    main()
