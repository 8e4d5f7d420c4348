"""SynthFaceDB's figures (issue 3): generation speed, nonlinearity, identity specificity, topology independence.

    python -m experiments.synthfaces_figures --preset default --out results/synthfaces

Writes ``results.json`` and ``results.md`` (the table) into ``--out``.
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

from facejax.data import synthfaces as sf

PRESETS = {
    "tiny": dict(n_speed=16, n_nonlin=3, n_combos=30, n_specific=6),
    "default": dict(n_speed=224, n_nonlin=20, n_combos=100, n_specific=20),
    "paper": dict(n_speed=224, n_nonlin=20, n_combos=100, n_specific=40),
}


def random_combinations(n: int, seed: int = 0, active=(2, 5), low=0.3, dense: bool = False) -> np.ndarray:
    """(n, 24) blendweights with 2-5 random expressions active at weights in [low, 1], or with
    ``dense=True`` every expression at a weight drawn from U(0, 1)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, sf.N_EXPRESSIONS), np.float32)
    if dense:
        out[:, 1:] = rng.uniform(0.0, 1.0, (n, sf.N_EXPRESSIONS - 1))
        return out
    for row in out:
        k = rng.integers(active[0], active[1] + 1)
        idx = rng.choice(np.arange(1, sf.N_EXPRESSIONS), k, replace=False)
        row[idx] = rng.uniform(low, 1.0, k)
    return out


def generation_speed(n_identities: int, resolution: str = "5k") -> dict:
    """Seconds to generate n identities x 24 expressions (first call includes compilation), and one
    95k-vertex mesh once compiled."""
    top = sf.topology.grid_for(resolution)
    ids = sf.sample_identities(jax.random.PRNGKey(0), n_identities)
    t0 = time.perf_counter()
    sf.faces_for(ids, top.uv, jnp.eye(sf.N_EXPRESSIONS)).block_until_ready()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sf.faces_for(ids, top.uv, jnp.eye(sf.N_EXPRESSIONS)).block_until_ready()
    warm = time.perf_counter() - t0
    big = sf.topology.grid_for("95k")
    one = jax.jit(sf.face)
    ident = jax.tree.map(lambda x: x[0], ids)
    b = sf.one_hot("smile")
    one(ident, big.uv, b).block_until_ready()
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        one(ident, big.uv, b).block_until_ready()
        times.append(time.perf_counter() - t0)
    return {"identities": n_identities, "vertices": len(top.uv), "seconds_first_call": first,
            "seconds_warm": warm, "mesh_95k_vertices": len(big.uv), "mesh_95k_seconds_median": float(np.median(times))}


def nonlinearity(n_identities: int, n_combos: int, dense: bool = False) -> dict:
    """Per identity: fit a linear blendshape model (its own 23 one-hot deltas) by least squares to
    random combinations and report the residual (mean over all vertices, over the face region, and
    the worst vertex); also re-evaluate the generator on an irregular topology at the same UVs."""
    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(1), n_identities)
    combos = random_combinations(n_combos, dense=dense)
    basis = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(sf.N_EXPRESSIONS)))
    targets = np.asarray(sf.faces_for(ids, top.uv, jnp.asarray(combos)))
    face = sf.layout.face_region(top.uv)
    rows = []
    for i in tqdm(range(n_identities), desc="nonlinearity", leave=False):
        deltas = (basis[i, 1:] - basis[i, 0]).reshape(sf.N_EXPRESSIONS - 1, -1).T
        goal = (targets[i] - basis[i, 0]).reshape(n_combos, -1).T
        w, *_ = np.linalg.lstsq(deltas, goal, rcond=None)
        err = np.linalg.norm((deltas @ w - goal).T.reshape(n_combos, -1, 3), axis=-1)     # (C, V)
        disp = np.linalg.norm(goal.T.reshape(n_combos, -1, 3), axis=-1)
        rows.append({"mean_mm": float(err.mean()), "face_mean_mm": float(err[:, face].mean()),
                     "max_mm": float(err.max()), "mean_displacement_mm": float(disp.mean()),
                     "face_mean_displacement_mm": float(disp[:, face].mean())})
    irregular = sf.topology.irregular(3000, seed=3, include_uv=top.uv[::7])
    again = np.asarray(sf.faces_for(ids, irregular.uv[: len(top.uv[::7])], jnp.asarray(combos[:5])))
    reproduce = float(np.abs(again - targets[:, :5, ::7]).max())
    agg = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    return {"per_identity": rows, **{f"avg_{k}": v for k, v in agg.items()},
            "min_identity_mean_mm": min(r["mean_mm"] for r in rows), "self_reproduction_max_mm": reproduce}


def identity_specificity(n_identities: int) -> dict:
    """For each one-hot expression: relative RMS difference of displacement fields between identity
    pairs, ||D_i - D_j|| / ||D_i|| over (i, j) = (0, 1), (2, 3), ..."""
    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(2), n_identities)
    shapes = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(sf.N_EXPRESSIONS)))
    disp = shapes[:, 1:] - shapes[:, :1]                       # (I, 23, V, 3)
    per_expr = {}
    for e in range(sf.N_EXPRESSIONS - 1):
        rel = [np.sqrt(((disp[i, e] - disp[i + 1, e]) ** 2).sum(-1).mean() / (disp[i, e] ** 2).sum(-1).mean())
               for i in range(0, n_identities - 1, 2)]
        per_expr[sf.EXPRESSIONS[e + 1]] = float(np.mean(rel))
    return {"per_expression": per_expr, "mean": float(np.mean(list(per_expr.values()))),
            "min": float(min(per_expr.values())), "min_expression": min(per_expr, key=per_expr.get)}


def expression_magnitudes(n_identities: int) -> dict:
    """How far each one-hot expression moves the face (mm): per expression, the mean displacement over
    the face region and the largest over all vertices, averaged over identities; the scale against
    which the nonlinearity residual should be read."""
    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(1), n_identities)
    shapes = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(sf.N_EXPRESSIONS)))
    d = np.linalg.norm(shapes[:, 1:] - shapes[:, :1], axis=-1)                # (I, 23, V)
    face = sf.layout.face_region(top.uv)
    return {name: {"face_mean_mm": float(d[:, e][:, face].mean()), "max_mm": float(d[:, e].max(-1).mean())}
            for e, name in enumerate(sf.EXPRESSIONS[1:])}


def topology_independence() -> dict:
    """Max distance (mm) between the same faces on the 5k grid and on an irregular topology that
    shares every 5th grid UV point."""
    grid = sf.topology.grid_for("5k")
    shared = grid.uv[::5]
    irr = sf.topology.irregular(8000, seed=1, include_uv=shared)
    ids = sf.sample_identities(jax.random.PRNGKey(3), 4)
    bs = jnp.asarray(random_combinations(6, seed=4))
    a = np.asarray(sf.faces_for(ids, grid.uv, bs))[:, :, ::5]
    b = np.asarray(sf.faces_for(ids, irr.uv, bs))[:, :, : len(shared)]
    return {"shared_points": len(shared), "irregular_vertices": len(irr.uv), "max_mm": float(np.abs(a - b).max())}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="default")
    ap.add_argument("--out", default="results/synthfaces")
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    res = {"preset": args.preset, "speed": generation_speed(p["n_speed"]),
           "nonlinearity": nonlinearity(p["n_nonlin"], p["n_combos"]),
           "nonlinearity_dense": nonlinearity(p["n_nonlin"], p["n_combos"], dense=True),
           "identity_specificity": identity_specificity(p["n_specific"]),
           "topology_independence": topology_independence(),
           "expression_magnitudes": expression_magnitudes(p["n_nonlin"])}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=1))
    s, n, i, t = res["speed"], res["nonlinearity"], res["identity_specificity"], res["topology_independence"]
    nd = res["nonlinearity_dense"]
    table = "\n".join([
        "| figure | target (issue 3) | measured |", "|---|---|---|",
        f"| {s['identities']} ids x 24 expr at {s['vertices']} verts | < 30 s | {s['seconds_first_call']:.1f} s "
        f"(warm {s['seconds_warm']:.1f} s) |",
        f"| one 95k-vertex mesh, compiled | < 0.5 s | {s['mesh_95k_seconds_median']:.3f} s |",
        f"| linear blendshape residual, mean over all vertices | >= 1 mm | {n['avg_mean_mm']:.3f} mm "
        f"(face region {n['avg_face_mean_mm']:.3f} mm, worst vertex {n['avg_max_mm']:.1f} mm; "
        f"mean displacement {n['avg_mean_displacement_mm']:.2f} mm) |",
        f"| same, dense combinations (all 23 weights ~ U(0, 1)) | >= 1 mm | {nd['avg_mean_mm']:.3f} mm "
        f"(face region {nd['avg_face_mean_mm']:.3f} mm, worst vertex {nd['avg_max_mm']:.1f} mm; "
        f"mean displacement {nd['avg_mean_displacement_mm']:.2f} mm) |",
        f"| generator re-evaluated on another topology | exact | {n['self_reproduction_max_mm']:.2e} mm |",
        f"| identity specificity (relative RMS), mean over expressions | >= 20% | {100 * i['mean']:.1f}% "
        f"(lowest: {i['min_expression']} {100 * i['min']:.1f}%) |",
        f"| grid vs irregular at shared UV | <= 1e-4 mm | {t['max_mm']:.2e} mm |", "",
        "How far each one-hot expression moves the face (mean over identities):", "",
        "| expression | mean over the face region (mm) | largest vertex (mm) |", "|---|---|---|"]
        + [f"| {k} | {v['face_mean_mm']:.2f} | {v['max_mm']:.1f} |" for k, v in res["expression_magnitudes"].items()])
    (out / "results.md").write_text(table + "\n")
    print(table)
    return res


if __name__ == "__main__":
    main()
