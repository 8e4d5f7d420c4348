"""The two face models side by side: SynthFaceDB (procedural) and the ICT-FaceKit head (light-stage
scans), measured the same way through the face-model interface.

    python -m experiments.face_models --out out/experiments/face_models      # ~10 min on 2 cores
    python -m experiments.face_models --identities 6 --combos 10 --neutrals 60 --speed-identities 20

Figures (each a row of ``results.md``, both models):

* **identity diversity**: principal components holding 95% of the variance of ``--neutrals`` sampled
  neutrals over the face region;
* **non-additivity**: for ``--identities`` identities and ``--combos`` random combinations of 2-5
  expressions with weights in [0.3, 1], the best linear fit of the combination from the identity's own
  one-hot shapes (least squares, per identity); the residual at the worst vertex, averaged over
  combinations, and the relative residual where the face moves (displacement above 1 mm); also split
  by whether the combination's shapes overlap (some vertex moved over 1 mm by two or more of them, each
  at its weight) or move separate parts of the face, where no physical interaction is expected;
* **identity specificity**: for every expression, the relative RMS difference of two identities'
  displacement fields over the face region (``|d1 - d2| / |d1|``, averaged over pairs);
* **speed**: ``--speed-identities`` identities x 24 expressions at about 5k vertices (extrapolated to 224
  identities), and one full ICT head once compiled. Like compilation, starting the ICT model's rig worker
  processes (:meth:`facejax.data.ict.model.ICTFaceModel.start_rig_workers`) is timed apart.

Seeds: the experiment draws from ``--seed`` (default 2026); the tests draw from other seeds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from facejax.data.ict.model import ICT
from facejax.data.synthfaces.model import SYNTHFACES
from facejax.synth.training_data import sample_identities, surfaces_of_all

MODELS = {"synthfaces": SYNTHFACES, "ict": ICT}
FIGURES = ("pcs_95", "non_additivity", "specificity", "speed")
MOVING_MM = 1.0


def _mesh(fm):
    return fm.mesh("5k") if fm is SYNTHFACES else fm.mesh("face")


def _one(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def expression_names(fm) -> list[str]:
    """The model's own expressions other than a neutral entry."""
    return [e for e in fm.expressions if e != "neutral"]


def pcs_for_variance(fm, key, n: int, frac: float = 0.95) -> int:
    """Principal components that hold ``frac`` of the variance of ``n`` sampled neutrals over the face."""
    mesh = _mesh(fm)
    face = fm.region("face", mesh.uv)
    idents = sample_identities(fm, key, n)
    surf = jax.jit(lambda i: fm.surface(i, mesh.uv, None))
    x = np.stack([np.asarray(surf(_one(idents, i)))[face].ravel() for i in tqdm(range(n), desc=f"{fm.name} neutrals")])
    s = np.linalg.svd(x - x.mean(0), compute_uv=False) ** 2
    return int(np.searchsorted(np.cumsum(s) / s.sum(), frac) + 1)


def random_combinations(fm, rng, n: int) -> np.ndarray:
    """``n`` blendweight vectors (n, E): 2-5 of the model's expressions, weights uniform in [0.3, 1]."""
    names = expression_names(fm)
    out = np.zeros((n, len(fm.expressions)), np.float32)
    for c in range(n):
        pick = rng.choice(len(names), size=rng.integers(2, 6), replace=False)
        for p in pick:
            out[c] += rng.uniform(0.3, 1.0) * fm.blendweights(names[p])
    return out


def shapes_overlap(basis: np.ndarray, weights: np.ndarray, moving_mm: float = MOVING_MM) -> np.ndarray:
    """(C,) bool: whether some vertex is moved more than ``moving_mm`` by two or more of a combination's
    shapes, each at its weight; ``basis`` (E, V, 3) the one-hot displacements, ``weights`` (C, E)."""
    moved = np.linalg.norm(weights[:, :, None, None] * basis[None], axis=-1) > moving_mm      # (C, E, V)
    return (moved.sum(1) >= 2).any(1)


def non_additivity(fm, key, n_ident: int, n_combo: int, seed: int) -> dict:
    """Best linear fit of random combinations from each identity's own one-hot shapes (face region)."""
    mesh = _mesh(fm)
    face = fm.region("face", mesh.uv)
    names = expression_names(fm)
    onehot = np.stack([fm.blendweights(e) for e in names])
    idents = sample_identities(fm, key, n_ident)
    rng = np.random.default_rng(seed)
    surf = jax.jit(jax.vmap(lambda i, b: fm.surface(i, mesh.uv, b), in_axes=(None, 0)))
    worst, rel, overlap = [], [], []
    for i in tqdm(range(n_ident), desc=f"{fm.name} non-additivity"):
        ident = _one(idents, i)
        base = np.asarray(surf(ident, jnp.zeros((1, len(fm.expressions)))))[0][face]
        basis = np.asarray(surf(ident, jnp.asarray(onehot)))[:, face] - base            # (E, Vf, 3)
        combos = random_combinations(fm, rng, n_combo)
        target = np.asarray(surf(ident, jnp.asarray(combos)))[:, face] - base           # (C, Vf, 3)
        a = basis.reshape(len(names), -1).T
        coef, *_ = np.linalg.lstsq(a, target.reshape(n_combo, -1).T, rcond=None)
        resid = (target.reshape(n_combo, -1).T - a @ coef).T.reshape(target.shape)
        r = np.linalg.norm(resid, axis=-1)
        moving = np.linalg.norm(target, axis=-1) > MOVING_MM
        worst += list(r.max(1))
        overlap += list(shapes_overlap(basis, combos @ onehot.T))
        rel += [np.linalg.norm(resid[c][moving[c]]) / max(np.linalg.norm(target[c][moving[c]]), 1e-12)
                for c in range(n_combo) if moving[c].any()]
    worst, overlap = np.asarray(worst), np.asarray(overlap, bool)
    part = lambda m: float(worst[m].mean()) if m.any() else None
    return {"worst_vertex_mm_mean": float(np.mean(worst)), "worst_vertex_mm_median": float(np.median(worst)),
            "relative_residual_moving": float(np.mean(rel)), "n": len(worst),
            "overlapping": int(overlap.sum()), "worst_vertex_mm_mean_overlapping": part(overlap),
            "worst_vertex_mm_mean_separate": part(~overlap)}


def identity_specificity(fm, key, n_pairs: int) -> dict:
    """Per expression, the relative RMS difference of two identities' displacement fields (face region)."""
    mesh = _mesh(fm)
    face = fm.region("face", mesh.uv)
    names = expression_names(fm)
    onehot = jnp.asarray(np.stack([fm.blendweights(e) for e in names]))
    idents = sample_identities(fm, key, 2 * n_pairs)
    surf = jax.jit(jax.vmap(lambda i, b: fm.surface(i, mesh.uv, b), in_axes=(None, 0)))
    zero = jnp.zeros((1, len(fm.expressions)))

    def disp(i):
        ident = _one(idents, i)
        return (np.asarray(surf(ident, onehot)) - np.asarray(surf(ident, zero)))[:, face]
    rel = np.zeros((n_pairs, len(names)))
    for p in tqdm(range(n_pairs), desc=f"{fm.name} specificity"):
        d1, d2 = disp(2 * p), disp(2 * p + 1)
        rel[p] = np.linalg.norm(d1 - d2, axis=(1, 2)) / np.maximum(np.linalg.norm(d1, axis=(1, 2)), 1e-12)
    per = rel.mean(0)
    return {"per_expression": dict(zip(names, per.round(4).tolist())), "min": float(per.min()),
            "min_expression": names[int(np.argmin(per))], "median": float(np.median(per))}


def speed(fm, key, n_ident: int, full: int = 224) -> dict:
    """Seconds for ``n_ident`` identities x 24 expressions at about 5k vertices through the library's
    builder path (:func:`facejax.synth.training_data.surfaces_of_all`), scaled to ``full``."""
    mesh = fm.mesh("5k") if fm is SYNTHFACES else fm.mesh(5000)
    names = [e for e in fm.expressions if e != "neutral"][:24] if fm is SYNTHFACES else list(SYNTHFACES.expressions)
    bs = np.stack([fm.blendweights(e) for e in names])
    idents = sample_identities(fm, key, n_ident + 1)
    spare = jax.tree.map(lambda a: a[n_ident:], idents)
    surfaces_of_all(fm, spare, mesh.uv, bs)                                  # compile on a spare identity
    started = None
    if hasattr(fm, "start_rig_workers"):      # like compiling, a once-per-process cost: timed apart
        t0 = time.perf_counter()
        fm.start_rig_workers()
        started = time.perf_counter() - t0
    t0 = time.perf_counter()
    surfaces_of_all(fm, jax.tree.map(lambda a: a[:n_ident], idents), mesh.uv, bs)
    dt = time.perf_counter() - t0
    out = {"vertices": len(mesh.uv), "identities": n_ident, "seconds": dt, "seconds_224": dt * full / n_ident,
           "worker_start_seconds": started}
    if fm is ICT:
        head = jax.jit(fm.head)
        ident = _one(idents, 0)
        b = jnp.asarray(fm.blendweights("smile"))
        head(ident, b).block_until_ready()
        t0 = time.perf_counter()
        head(ident, b).block_until_ready()
        out["full_head_seconds_cached_rig"] = time.perf_counter() - t0
        other = _one(idents, 1 if n_ident > 1 else 0)
        fresh = jax.tree.map(lambda a: a + 0.01, other)                         # a rig not yet cached
        t0 = time.perf_counter()
        head(fresh, b).block_until_ready()
        out["full_head_seconds_new_identity"] = time.perf_counter() - t0
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/experiments/face_models")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--neutrals", type=int, default=200)
    ap.add_argument("--identities", type=int, default=20)
    ap.add_argument("--combos", type=int, default=40)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--speed-identities", type=int, default=224)
    ap.add_argument("--models", default="synthfaces,ict")
    ap.add_argument("--figures", default=",".join(FIGURES),
                    help=f"a comma list of {','.join(FIGURES)} (default all; the table shows the rows measured)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    key = jax.random.PRNGKey(args.seed)
    k_div, k_add, k_spec, k_speed = jax.random.split(key, 4)
    figures = [f.strip() for f in args.figures.split(",") if f.strip()]
    if unknown := set(figures) - set(FIGURES):
        ap.error(f"unknown figures {sorted(unknown)}; expected a subset of {FIGURES}")
    results = {"args": vars(args)}
    for name in args.models.split(","):
        fm = MODELS[name]
        run = {"pcs_95": lambda: pcs_for_variance(fm, k_div, args.neutrals),
               "non_additivity": lambda: non_additivity(fm, k_add, args.identities, args.combos, args.seed),
               "specificity": lambda: identity_specificity(fm, k_spec, args.pairs),
               "speed": lambda: speed(fm, k_speed, args.speed_identities)}
        results[name] = {f: run[f]() for f in FIGURES if f in figures}
        (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "results.md").write_text(table(results))
    print(table(results))
    return results


def _fmt_mm(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(results: dict) -> str:
    models = [m for m in MODELS if m in results]
    rows = [("PCs for 95% of neutral variance (face)", "pcs_95", lambda r: f"{r['pcs_95']}"),
            ("non-additivity: worst vertex, mean over combinations (mm)", "non_additivity",
             lambda r: f"{r['non_additivity']['worst_vertex_mm_mean']:.2f}"),
            ("non-additivity: combinations whose shapes overlap", "non_additivity",
             lambda r: f"{r['non_additivity'].get('overlapping', '-')} of {r['non_additivity']['n']}"),
            ("non-additivity: worst vertex, overlapping / separate shapes (mm)", "non_additivity",
             lambda r: " / ".join(_fmt_mm(r['non_additivity'].get(k)) for k in
                                  ("worst_vertex_mm_mean_overlapping", "worst_vertex_mm_mean_separate"))),
            ("non-additivity: relative residual where the face moves", "non_additivity",
             lambda r: f"{100 * r['non_additivity']['relative_residual_moving']:.1f}%"),
            ("identity specificity: smallest per-expression relative difference", "specificity",
             lambda r: f"{100 * r['specificity']['min']:.0f}% ({r['specificity']['min_expression']})"),
            ("identity specificity: median over expressions", "specificity", lambda r: f"{100 * r['specificity']['median']:.0f}%"),
            ("224 identities x 24 expressions at ~5k vertices (s)", "speed", lambda r: f"{r['speed']['seconds_224']:.1f}"),
            ("rig worker processes started, once per process (s)", "speed",
             lambda r: "-" if r["speed"].get("worker_start_seconds") is None else f"{r['speed']['worker_start_seconds']:.1f}"),
            ("one full head, compiled, rig cached / new identity (s)", "speed",
             lambda r: (f"{r['speed']['full_head_seconds_cached_rig']:.3f} / {r['speed']['full_head_seconds_new_identity']:.3f}"
                        if "full_head_seconds_cached_rig" in r["speed"] else "-"))]
    lines = ["| figure | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)]
    lines += ["| " + label + " | " + " | ".join(fn(results[m]) for m in models) + " |" for label, key, fn in rows
              if all(key in results[m] for m in models)]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
