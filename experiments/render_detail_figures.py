"""Figures for skin detail and hair (issue 5): shell vs strand hair, and pores as a normal map.

    python -m experiments.render_detail_figures --out docs/images

Writes ``synthfaces_hair_strands.png`` (three SynthFaceDB subjects, front and three-quarter view, hair shell
then strands) and ``skin_pores.png`` (a cheek close-up, top row the full render, bottom row the
specular layer alone: plain, with a procedural pore normal map, and with coarse pits displacing the
mesh) into ``--out``, and prints each render's time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np
from PIL import Image

from facejax.data import synthfaces as sf
from facejax.geometry import mesh
from facejax.render import camera, detail, lighting, skin
from facejax.synth import head


def _png(rows, path: Path) -> None:
    img = np.concatenate([np.concatenate(r, 1) for r in rows], 0)
    Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).save(path)


def hair_sheet(out: Path, size: int, spp: int) -> None:
    ids = sf.sample_identities(jax.random.PRNGKey(5), 3)
    top = head.open_topology(sf.topology.grid_for("5k"))
    env = lighting.envmap_emitter(lighting.studio())
    rows = []
    for i in range(3):
        ident = jax.tree.map(lambda x: x[i], ids)
        v, alb = np.asarray(sf.face(ident, top.uv)), np.asarray(sf.albedo(ident, top.uv))
        row = []
        for mode in ("shell", "strands"):
            for az in (0.0, 55.0):
                ex = head.scene(ident, hair=mode)
                eye = (700 * np.sin(np.deg2rad(az)), 0.0, 700 * np.cos(np.deg2rad(az)))
                cam = camera.camera(size, size, eye=eye, target=(0.0, 10.0, 0.0), fov_deg=28)
                t0 = time.perf_counter()
                r = skin.render(v, top.faces, cam, albedo=alb, uv=top.uv, spp=spp, irradiance_samples=64,
                                envmap=env, extras=ex, extra_labels=head.extra_labels(ex))
                print(f"subject {i} hair={mode} azimuth {az:.0f}: {time.perf_counter() - t0:.1f} s")
                row.append(r.srgb)
        rows.append(row)
    _png(rows, out / "synthfaces_hair_strands.png")


def pores_sheet(out: Path, size: int, spp: int) -> None:
    ident = sf.sample_identity(jax.random.PRNGKey(1))
    top = sf.topology.grid_for("95k")
    v, alb = np.asarray(sf.face(ident, top.uv)), np.asarray(sf.albedo(ident, top.uv))
    res = 4096                                   # 0.07 x 0.06 mm texels over SynthFaceDB's UV domain
    height = detail.pore_height_map(res, domain_mm=sf.layout.DOMAIN_MM, seed=0, pore_depth_mm=0.06)
    texel = (sf.layout.DOMAIN_MM[0] / res, sf.layout.DOMAIN_MM[1] / res)
    nmap = detail.normal_map_from_height(height, texel)
    wrinkles = detail.pore_height_map(512, domain_mm=sf.layout.DOMAIN_MM, seed=1, pores_per_cm2=2.0,
                                      pore_radius_mm=1.5, pore_depth_mm=0.6, roughness_mm=0.0)
    cheek = np.asarray(sf.face(ident, sf.layout.face_to_uv(np.array([40.0]), np.array([5.0]))))[0]
    eye = cheek + np.array([120.0, 20.0, 300.0])
    cam = camera.camera(size, size, eye=eye, target=cheek, fov_deg=12)
    # light from the mirror direction of the view about the cheek's normal: pores show in highlights
    n = np.asarray(mesh.vertex_normals(v, top.faces))[np.argmin(np.linalg.norm(v - cheek, axis=1))]
    view = (eye - cheek) / np.linalg.norm(eye - cheek)
    lights = [lighting.directional(-(2 * np.dot(n, view) * n - view), 2.5)]
    env = lighting.envmap_emitter(lighting.uniform(0.15))
    kw = dict(albedo=alb, uv=top.uv, spp=spp, irradiance_samples=32, envmap=env, lights=lights, specular=0.8,
              roughness=0.25, check_visible=False)
    rows = [[], []]
    for name, extra in (("plain", {}), ("pore normal map", {"normal_map": nmap}),
                        ("displacement (coarse pits)", {"displacement": wrinkles})):
        t0 = time.perf_counter()
        rows[0].append(skin.render(v, top.faces, cam, **kw, **extra).srgb)
        # the specular layer alone (black albedo, brighter exposure): where pores show
        rows[1].append(skin.render(v, top.faces, cam, **{**kw, "albedo": 0.0}, exposure=6.0, **extra).srgb)
        print(f"cheek, {name}: {time.perf_counter() - t0:.1f} s (full and specular-only)")
    _png(rows, out / "skin_pores.png")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/images")
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--spp", type=int, default=32)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    hair_sheet(out, args.size, args.spp)
    pores_sheet(out, 2 * args.size, args.spp)


if __name__ == "__main__":
    main()
