"""Figures of the ICT-FaceKit head (:mod:`facejax.synth.ict_head`): a render sheet with all its parts,
the skin alone, and hair as a shell and as strands.

    python -m experiments.ict_figures --out docs/images [--figures render_sheet,skin,hair]

``skin`` writes ``skin_render.png``: the README's skin-only example (``ict_head.skin`` through
``skin.render``, identity 0 smiling, 15 degrees of yaw; the eye and mouth sockets are holes, which
Rendering with Style fills) beside the complete head (``ict_head.render``, same camera and lighting),
at ``--size`` and 64 spp. ``hair`` writes
``hair_strands.png``: three identities (keys 5, 6, 7), each as a hair shell then as strands, from the
front and from 55 degrees, at 192 px and 32 spp; both hair kinds get the identity's colour and length.

``render_sheet`` writes ``ict_render_sheet.png``: rows are identities (``ICT.sample_identity(PRNGKey(i))``), columns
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


def skin_figure(path: Path, *, size: int = 256, spp: int = 64) -> dict:
    """The README's skin-only render of identity 0 smiling, beside the complete head."""
    from facejax.render import lighting, skin
    ident, b = ICT.sample_identity(jax.random.PRNGKey(0)), ICT.blendweights("smile")
    s = ict_head.skin(ident, b)
    cam, env = ict_head.portrait_camera(size, yaw_deg=15), lighting.envmap_emitter(lighting.studio())
    t0 = time.perf_counter()
    alone = skin.render(s.verts, s.faces, cam, albedo=s.albedo, uv=s.uv, spp=spp, envmap=env).srgb
    t1 = time.perf_counter()
    full = ict_head.render(ident, b, cam, spp=spp, envmap=env).srgb
    t2 = time.perf_counter()
    img = np.concatenate([alone, full], 1)
    Image.fromarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)).save(path)
    return {"seconds_skin": t1 - t0, "seconds_complete": t2 - t1, "path": str(path)}


def hair_figure(path: Path, *, size: int = 192, spp: int = 32) -> dict:
    """Shell then strands, front and 55 degrees, for identities of keys 5, 6 and 7."""
    rows, times = [], {"shell": [], "strands": []}
    for key in (5, 6, 7):
        ident = ICT.sample_identity(jax.random.PRNGKey(key))
        row = []
        for mode in ("shell", "strands"):
            for yaw in (0.0, 55.0):
                cam = ict_head.portrait_camera(size, yaw_deg=yaw, fov_deg=28.0)
                t0 = time.perf_counter()
                row.append(ict_head.render(ident, None, cam, hair=mode, spp=spp, irradiance_samples=64).srgb)
                times[mode].append(time.perf_counter() - t0)
                print(f"identity key {key} hair={mode} yaw {yaw:.0f}: {times[mode][-1]:.1f} s", flush=True)
        rows.append(np.concatenate(row, 1))
    Image.fromarray(np.round(np.clip(np.concatenate(rows, 0), 0, 1) * 255).astype(np.uint8)).save(path)
    return {"seconds": times, "path": str(path)}


FIGURES = ("render_sheet", "skin", "hair")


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
    ap.add_argument("--figures", default=",".join(FIGURES), help=f"comma-separated, of {FIGURES}")
    args = ap.parse_args(argv)
    figures = [f for f in args.figures.split(",") if f]
    bad = [f for f in figures if f not in FIGURES]
    if bad:
        ap.error(f"argument --figures: unknown {bad}; expected some of {FIGURES}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    done = {}
    if "render_sheet" in figures:
        done["render_sheet"] = sheet(out / "ict_render_sheet.png", identities=range(args.identities),
                                     expressions=tuple(e for e in args.expressions.split(",") if e), size=args.size,
                                     spp=args.spp, irradiance_samples=args.irradiance_samples,
                                     hair=False if args.hair == "none" else args.hair)
    if "skin" in figures:
        done["skin"] = skin_figure(out / "skin_render.png", size=args.size)
    if "hair" in figures:
        done["hair"] = hair_figure(out / "hair_strands.png")
    return done


if __name__ == "__main__":
    main()
