"""Scan registration accuracy on SynthFaceDB (issue 4, item 9): facejax's four stages vs trimesh's non-rigid ICP.

    python -m experiments.registration --preset default --out results/registration

Each subject's neutral on a UV grid is the template; it is registered to simulated stereo scans of
the subject's one-hot expressions (irregular topology, normal noise, holes, outliers, confidence,
random rigid pose) with :func:`facejax.geometry.registration.register` and, from the same 3-D
landmarks, with ``trimesh.registration.nricp_sumner`` and ``nricp_amberg`` (their default steps and
thresholds), which start from the template rigidly aligned to the landmarks (Kabsch). Every scan
vertex keeps its true UV, so the template vertex ``j`` has an exact ground-truth position
``face(ident, uv_j, b)`` mapped by the scan's pose: the correspondence error of a registered mesh is
``|X_j - gt_j|`` over the template's face region (mm).

What each method is given: all get the scan mesh, its landmarks and the template. facejax also gets
the scan's confidence (``> 0.3`` marks valid vertices), the template's ICP region and a generic
expression basis (the mean one-hot deltas of other identities, for stage 1); trimesh's functions take
no masks, so they get the whole scan (outliers and low-confidence parts included).

Writes ``results.json``, ``results.md`` (the table) and ``heatmap.png`` (per-vertex error of every
method on one example) into ``--out``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from tqdm.auto import tqdm

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import scan as scan_mod
from facejax.data.face_model import check_face_model
from facejax.data.synthfaces.model import SYNTHFACES
from facejax.geometry import registration as reg
from facejax.geometry import rigid
from facejax.synth import training_data

# The subjects' face model. The scans are SynthFaceDB's simulated scanner (data.synthfaces.scan), so the
# cases need it; templates, shapes, landmarks and regions come through the face-model interface.
FACE_MODEL = SYNTHFACES

PRESETS = {
    "tiny": dict(identities=1, expressions=("jaw_open", "smile"), template_vertices=1500, scan_vertices=3000,
                 basis_identities=3),
    "default": dict(identities=4, expressions=("jaw_open", "smile", "kiss", "mouth_left", "brows_up", "cheek_puff"),
                    template_vertices=5000, scan_vertices=10000, basis_identities=4),
    "paper": dict(identities=20, expressions=sf.EXPRESSIONS, template_vertices=10000, scan_vertices=20000,
                  basis_identities=4),
}
FIGURE_EXPRESSION = "jaw_open"          # the heat-map example: subject 0 under this expression
SCAN_CONFIDENCE = 0.3                  # scan vertices at or below this confidence are not matched (facejax)
STAGES = ("stage1", "stage2", "stage3", "stage4")
BASELINES = ("nricp_sumner", "nricp_amberg")
LABELS = {"rigid": "rigid on landmarks (the baselines' start)", "stage1": "facejax stage 1: linear model + rigid",
          "stage2": "facejax stage 2: landmarks + strong Laplacian", "stage3": "facejax stage 3: point-to-point ICP",
          "stage4": "facejax stage 4: point-to-plane ICP (final)", "nricp_sumner": "trimesh nricp_sumner",
          "nricp_amberg": "trimesh nricp_amberg"}


class Setup(NamedTuple):
    """Shared data: template ``faces`` (F, 3); ``uv`` (V, 2); ``region`` (V,) bool, where errors are
    measured; ``template_valid`` (V,) bool, the ICP region given to facejax; ``landmark_index`` (68,);
    ``shapes`` (I, 24, V, 3) float64 mm, every subject under every one-hot expression (index 0 the
    neutral) in the face frame; ``basis`` (23, V, 3), the mean deltas of ``basis_identities`` others;
    ``idents`` the subjects' identity batch (leading axis I)."""
    faces: np.ndarray
    uv: np.ndarray
    region: np.ndarray
    template_valid: np.ndarray
    landmark_index: np.ndarray
    shapes: np.ndarray
    basis: np.ndarray
    idents: dict


class Case(NamedTuple):
    """One registration problem: ``template`` (V, 3) (the subject's neutral), ``scan`` (a
    :class:`~facejax.data.synthfaces.scan.Scan`), ``landmarks`` (68, 3) and ``gt`` (V, 3), both in the
    scan frame (mm)."""
    template: np.ndarray
    scan: scan_mod.Scan
    landmarks: np.ndarray
    gt: np.ndarray


def make_setup(template_vertices: int, identities: int, basis_identities: int, seed: int = 0) -> Setup:
    """Template grid of about ``template_vertices`` vertices, ``identities`` subjects and a generic basis
    from ``basis_identities`` further identities, all sampled from ``seed``."""
    fm = check_face_model(FACE_MODEL)
    top = fm.mesh(int(template_vertices))
    uv = np.asarray(top.uv)
    ids = training_data.sample_identities(fm, jax.random.PRNGKey(seed), identities + basis_identities)
    # neutral (one-hot index 0) and all expressions of every identity, one compilation for all
    eye = np.eye(len(fm.expressions), dtype=np.float32)
    shapes = training_data.surfaces_of_all(fm, ids, uv, eye).astype(np.float64)
    basis = (shapes[identities:, 1:] - shapes[identities:, :1]).mean(0)
    fx, fy = sf.layout.uv_to_face(uv)
    template_valid = (np.abs(fx) < 75) & (fy > -95) & (fy < 85)     # the area SynthFaceDB's scanner covers
    landmark_index = np.argmin(((uv[None] - np.asarray(fm.landmark_uv("ibug68"))[:, None]) ** 2).sum(-1), axis=1)
    return Setup(np.asarray(top.faces), uv, fm.region("face", uv), template_valid, landmark_index,
                 shapes[:identities], basis, jax.tree.map(lambda x: x[:identities], ids))


def make_case(setup: Setup, subject: int, expression: str, scan_vertices: int, seed: int = 0) -> Case:
    """Scan subject ``subject`` under one-hot ``expression``; the scan's key is derived from
    ``(seed, subject, expression)``."""
    e = FACE_MODEL.expressions.index(expression)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed + 1), subject), e)
    ident = jax.tree.map(lambda x: x[subject], setup.idents)
    sc = scan_mod.scan(key, ident, FACE_MODEL.blendweights(expression), n_vertices=int(scan_vertices))
    gt = setup.shapes[subject, e] @ np.asarray(sc.R, np.float64).T + np.asarray(sc.t, np.float64)
    return Case(setup.shapes[subject, 0], sc, gt[setup.landmark_index], gt)


def run_facejax(setup: Setup, case: Case, schedule: reg.Schedule = reg.DEFAULT_SCHEDULE
                ) -> tuple[list[np.ndarray], float]:
    """The four-stage registration: (the mesh after each stage, 4 x (V, 3), wall seconds)."""
    t0 = time.perf_counter()
    r = reg.register(case.template, setup.faces, case.scan.verts, case.scan.faces, case.landmarks,
                     setup.landmark_index, setup.basis, template_valid=setup.template_valid,
                     scan_valid=case.scan.confidence > SCAN_CONFIDENCE, schedule=schedule)
    return [np.asarray(x, np.float64) for x in r.stage_verts], time.perf_counter() - t0


def rigid_start(setup: Setup, case: Case) -> np.ndarray:
    """The template moved by the least-squares rigid fit of its landmark vertices to the landmarks (V, 3)."""
    R, t = (np.asarray(a, np.float64) for a in rigid.kabsch(case.template[setup.landmark_index], case.landmarks))
    return case.template @ R.T + t


def baselines_available() -> str | None:
    """None when trimesh's non-rigid ICP can run, else why not (its closest-point query needs rtree)."""
    for mod in ("trimesh", "rtree"):
        if importlib.util.find_spec(mod) is None:
            return f"the {mod} package is not installed (trimesh's closest-point query needs trimesh and rtree)"
    return None


def run_baseline(name: str, setup: Setup, case: Case) -> tuple[np.ndarray, float]:
    """trimesh ``name`` (``nricp_sumner`` or ``nricp_amberg``) with its default steps, from the rigid
    landmark alignment, to the whole scan mesh: ((V, 3), wall seconds including the alignment)."""
    import trimesh

    fn = getattr(trimesh.registration, name)
    t0 = time.perf_counter()
    # fresh meshes every call: trimesh caches edges, adjacency and the target's triangle tree on them
    src = trimesh.Trimesh(rigid_start(setup, case), setup.faces, process=False)
    tgt = trimesh.Trimesh(np.asarray(case.scan.verts, np.float64), case.scan.faces, process=False)
    X = fn(src, tgt, source_landmarks=setup.landmark_index, target_positions=case.landmarks)
    return np.asarray(X, np.float64), time.perf_counter() - t0


def flipped_triangles(X: np.ndarray, gt: np.ndarray, faces: np.ndarray, region: np.ndarray) -> int:
    """Triangles inside ``region`` whose normal points against the ground truth's."""
    f = faces[region[faces].all(1)]
    n = lambda P: np.cross(P[f[:, 1]] - P[f[:, 0]], P[f[:, 2]] - P[f[:, 0]])
    return int((np.sum(n(X) * n(gt), 1) < 0).sum())


def error_stats(X: np.ndarray, case: Case, setup: Setup) -> dict:
    """Correspondence error over the face region: mean, median and 95th percentile (mm), and flips."""
    d = np.linalg.norm(X - case.gt, axis=1)[setup.region]
    return {"mean_mm": float(d.mean()), "median_mm": float(np.median(d)), "p95_mm": float(np.percentile(d, 95)),
            "flipped_triangles": flipped_triangles(X, case.gt, setup.faces, setup.region)}


def register_all(setup: Setup, case: Case, baselines: bool) -> tuple[dict, dict]:
    """Every method on one case: ({method: (V, 3) mesh}, {method: wall seconds or None})."""
    stages, seconds = run_facejax(setup, case)
    meshes = {"rigid": rigid_start(setup, case), **dict(zip(STAGES, stages))}
    times = {"rigid": None, "stage1": None, "stage2": None, "stage3": None, "stage4": seconds}
    if baselines:
        for name in BASELINES:
            meshes[name], times[name] = run_baseline(name, setup, case)
    return meshes, times


def summarise(rows: list[dict], methods) -> dict:
    """Per method: each statistic averaged over registrations; wall seconds median and mean."""
    out = {}
    for m in methods:
        errs = [r["methods"][m] for r in rows]
        s = {k: float(np.mean([e[k] for e in errs])) for k in ("mean_mm", "median_mm", "p95_mm", "flipped_triangles")}
        secs = [e["seconds"] for e in errs if e["seconds"] is not None]
        s["seconds_median"] = float(np.median(secs)) if secs else None
        s["seconds_mean"] = float(np.mean(secs)) if secs else None
        out[m] = s
    return out


def _srgb_to_linear(c):
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def heatmap(path: Path, setup: Setup, face_frame: np.ndarray, errors: dict, *, cmap: str = "viridis",
            size: int = 320, vmin: float = 0.05) -> tuple[float, float]:
    """Render the ground-truth expression ``face_frame`` (V, 3) once per method in ``errors``
    ({method: (V,) mm}), coloured by that method's error (grey outside the face region) on one shared
    logarithmic colour bar from ``vmin`` mm to a round number above every method's 95th percentile;
    writes a PNG and returns the colour bar's range (mm)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FuncFormatter

    from facejax.render import preview

    top = max(float(np.percentile(e[setup.region], 95)) for e in errors.values())
    steps = np.array([1.0, 2.0, 5.0, 10.0]) * 10.0 ** np.floor(np.log10(top))
    vmax = float(steps[np.argmax(steps >= top)])             # the next 1-2-5 step, shared by all panels
    # errors span decades (0.1 mm after ICP, several mm for a poor fit): a log scale keeps both readable
    norm, cm = LogNorm(vmin, vmax, clip=True), matplotlib.colormaps[cmap]
    cols = 3
    rows = int(np.ceil(len(errors) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.9 * cols + 1.2, 3.3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (name, e) in zip(axes.ravel(), errors.items()):
        # matplotlib's colours are sRGB; the renderer shades linear albedo and we encode back to sRGB
        albedo = np.where(setup.region[:, None], _srgb_to_linear(cm(norm(np.maximum(e, vmin)))[:, :3]), 0.35)
        img = preview.render(face_frame, setup.faces, albedo, size=size, fov_deg=19.0, center=(0.0, -5.0, 0.0),
                             light=(0.2, 0.3, 1.0))
        ax.imshow(preview.to_srgb(img))
        label = LABELS[name].replace(": ", ":\n", 1)
        ax.set_title(f"{label}\nmean {e[setup.region].mean():.2f} mm", fontsize=9)
    bar = fig.colorbar(ScalarMappable(norm, cm), ax=axes.ravel().tolist(), shrink=0.8, extend="both",
                       label="correspondence error (mm, log scale)")
    ticks = [t for t in (0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50) if vmin <= t <= vmax]
    bar.set_ticks(ticks)
    bar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    bar.ax.minorticks_off()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return vmin, vmax


def _fmt(x, spec):
    return "–" if x is None else format(x, spec)


def table(summary: dict, n: int, cold_s: float) -> str:
    """The Markdown table of the summary (one row per method)."""
    lines = [f"Correspondence error over the template's face region, averaged over {n} registrations "
             "(the thesis reports no quantitative registration numbers, only Figs. 2.6-2.9).", "",
             "| method | mean (mm) | median (mm) | p95 (mm) | flipped triangles | s / registration (median) |",
             "|---|---|---|---|---|---|"]
    for m, s in summary.items():
        lines.append(f"| {LABELS[m]} | {s['mean_mm']:.3f} | {s['median_mm']:.3f} | {s['p95_mm']:.3f} | "
                     f"{s['flipped_triangles']:.1f} | {_fmt(s['seconds_median'], '.2f')} |")
    lines += ["", f"facejax's time covers all four stages (stages 1-3 are its intermediate meshes); its first, "
              f"untimed warm-up registration (jit compilation) took {cold_s:.1f} s."]
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="default")
    ap.add_argument("--out", default="results/registration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                    help="also run trimesh's nricp_sumner and nricp_amberg")
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    skipped = None if args.baselines else "--no-baselines"
    if args.baselines and (why := baselines_available()):
        skipped = why
    baselines = skipped is None
    methods = ("rigid", *STAGES) + (BASELINES if baselines else ())

    setup = make_setup(p["template_vertices"], p["identities"], p["basis_identities"], args.seed)
    jobs = [(i, e) for i in range(p["identities"]) for e in p["expressions"]]
    rows, cold_s, figure = [], None, None
    for i, e in tqdm(jobs, desc="registrations"):
        case = make_case(setup, i, e, p["scan_vertices"], args.seed)
        if cold_s is None:          # warm up the jitted parts once, so per-registration times exclude compilation
            cold_s = run_facejax(setup, case)[1]
        meshes, times = register_all(setup, case, baselines)
        stats = {m: {**error_stats(meshes[m], case, setup), "seconds": times[m]} for m in methods}
        rows.append({"identity": i, "expression": e, "scan_vertices": len(case.scan.verts), "methods": stats})
        tqdm.write(f"id {i} {e:>18}: " + ", ".join(f"{m} {stats[m]['mean_mm']:.3f}" for m in methods[1:]))
        if i == 0 and e == (FIGURE_EXPRESSION if FIGURE_EXPRESSION in p["expressions"] else p["expressions"][0]):
            figure = (setup.shapes[i, FACE_MODEL.expressions.index(e)],
                      {m: np.linalg.norm(meshes[m] - case.gt, axis=1) for m in methods if m != "rigid"}, e)

    summary = summarise(rows, methods)
    vrange = heatmap(out / "heatmap.png", setup, figure[0], figure[1])
    res = {"preset": args.preset, "seed": args.seed, "config": {**p, "expressions": list(p["expressions"]),
                                                                "template_vertices_actual": len(setup.uv),
                                                                "scan_confidence_threshold": SCAN_CONFIDENCE},
           "baselines": {"run": baselines, **({"skipped": skipped} if skipped else {})},
           "facejax_cold_first_s": cold_s, "summary": summary, "labels": {m: LABELS[m] for m in methods},
           "per_registration": rows,
           "heatmap": {"file": "heatmap.png", "identity": 0, "expression": figure[2],
                       "colour_range_mm": list(vrange)}}
    (out / "results.json").write_text(json.dumps(res, indent=1))
    md = table(summary, len(rows), cold_s)
    if skipped:
        md += f"\n\nBaselines not run: {skipped}."
    (out / "results.md").write_text(md + "\n")
    print(md)
    return res


if __name__ == "__main__":
    main()
