"""Scan registration accuracy on any face model (issue 4, item 9; issue 21, item 2): facejax's four
stages, with and without a stage-1 expression basis, vs trimesh's non-rigid ICP.

    python -m experiments.registration --preset default --out results/registration                 # ICT
    python -m experiments.registration --face-model synthfaces --preset default --out results/registration_sf

Each subject's neutral is the template; it is registered to simulated stereo scans of the subject under
SynthFaceDB's 24 named expressions (``facejax.data.synthfaces.EXPRESSIONS``, through each model's
``blendweights``: ICT maps them onto its shapes, so both models' rows are the same expressions) with
:func:`facejax.geometry.registration.register` and, from the same 3-D landmarks, with
``trimesh.registration.nricp_sumner`` and ``nricp_amberg`` (their default steps and thresholds), which
start from the template rigidly aligned to the landmarks (Kabsch). Every scan vertex keeps its true UV,
so the template vertex ``j`` has an exact ground-truth position ``surface(ident, uv_j, b)`` mapped by
the scan's pose: the correspondence error of a registered mesh is ``|X_j - gt_j|`` over the error
region (mm): ``"narrow_face"`` where the model names one (ICT), else ``"face"``.

Per face model, everything comes through the face-model interface except where noted:

- **template**: ``mesh(n)`` on the subject's neutral (blendweights zero). ICT's mesh is its whole skin,
  mouth and eye sockets included; the template keeps the ``"skin"`` region (face, head and neck), and
  asks for proportionally more vertices so that about ``n`` remain. SynthFaceDB: its UV grid.
- **scans**: :func:`facejax.synth.scan.scan` (the simulated scanner for any model: the model's own
  resampled surface with noise, holes in the eyes and mouth and random disks, outliers, confidence,
  random pose). SynthFaceDB keeps its own scanner, :func:`facejax.data.synthfaces.scan.scan` (irregular
  Poisson-disk topology, holes drawn in its face plane, other random streams), so that its numbers are
  those of issue 4; the two scanners do not give the same scan for the same key.
- **ICP region** (``template_valid``, given to facejax only): the ``"face"`` region minus the scanner's
  holes (ICT: the eye region, lids included, and the mouth socket); SynthFaceDB: the box its scanner
  covers in its face plane.
- **landmarks**: the template vertex nearest each iBUG-68 landmark in 3-D, on the basis identities'
  mean neutral (SynthFaceDB: nearest in UV, as in issue 4); the landmarks the methods get are those
  vertices' ground-truth positions.
- **basis** (``generic``, stage 1): the model's own expression shapes, one-hot, on ``basis_identities``
  other identities, their deltas from each one's neutral averaged: the generic basis a user hands in
  (ICT: its 53 shapes; SynthFaceDB: its 23 non-neutral expressions). ``none``: stage 1 is the rigid
  fit to the landmarks alone (the rigid start the peers get), and stages 2-4 follow from it.

What each method is given: all get the scan mesh, its landmarks and the template. facejax also gets
the scan's confidence (``> 0.3`` marks valid vertices), the ICP region and (``generic``) the basis;
trimesh's functions take no masks, so they get the whole scan (outliers and low-confidence parts
included). The peers take tens of seconds per registration at 10k vertices: ``--baseline-cases N`` runs
them on N of the cases only (the heat map's case and N - 1 others drawn with the seed), and the
comparisons with them (error and speed ratios) are over those cases.

Besides the correspondence error, each registered mesh's largest distance to the scan surface over the
error region is recorded (``max_gap_mm``: a part of the face the registration left away from the
scan), over the vertices whose closest scan point is inside the scan, not on its border or a hole's
border, where there is nothing to match.

Writes ``results.json``, ``results.md`` (the table) and ``heatmap.png`` (per-vertex error of every
method on one example) into ``--out``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from tqdm.auto import tqdm

from facejax.data import synthfaces as sf
from facejax.data.face_model import Mesh
from facejax.data.face_models import DEFAULT_FACE_MODEL, FACE_MODELS, get_face_model
from facejax.data.synthfaces import scan as sf_scan
from facejax.geometry import icp
from facejax.geometry import registration as reg
from facejax.geometry import rigid
from facejax.synth import scan as synth_scan
from facejax.synth import training_data

PRESETS = {
    "tiny": dict(identities=1, expressions=("jaw_open", "smile"), template_vertices=1500, scan_vertices=3000,
                 basis_identities=3, baseline_cases=None),
    "default": dict(identities=4, expressions=("jaw_open", "smile", "kiss", "mouth_left", "brows_up", "cheek_puff"),
                    template_vertices=5000, scan_vertices=10000, basis_identities=4, baseline_cases=None),
    "paper": dict(identities=20, expressions=sf.EXPRESSIONS, template_vertices=10000, scan_vertices=20000,
                  basis_identities=4, baseline_cases=24),
    # the paper's sizes on fewer subjects: about 45 minutes on 2 busy cores
    "cpu": dict(identities=8, expressions=sf.EXPRESSIONS, template_vertices=10000, scan_vertices=20000,
                basis_identities=4, baseline_cases=12),
}
EXPRESSIONS = tuple(sf.EXPRESSIONS)    # the cases' expressions, by SynthFaceDB's names (index 0 the neutral)
FIGURE_EXPRESSION = "jaw_open"          # the heat-map example: subject 0 under this expression
SCAN_CONFIDENCE = 0.3                  # --scan-confidence threshold: scan vertices at or below it are not matched
CONFIDENCE_MODES = ("weights", "threshold")   # facejax gets the scan's confidence as match weights, or a cut-off
GAP_MM = 2.0                           # issue 21: no part of the face farther than this from the scan (mm)
STAGES = ("stage1", "stage2", "stage3", "stage4")
NOBASIS = ("nobasis_stage2", "nobasis_stage4")   # no-basis stage 1 is the rigid start ("rigid")
BASELINES = ("nricp_sumner", "nricp_amberg")
BASES = {"both": ("generic", "none"), "generic": ("generic",), "none": ("none",)}
LABELS = {"rigid": "rigid on landmarks (the baselines' start)", "stage1": "facejax stage 1: linear model + rigid",
          "stage2": "facejax stage 2: landmarks + strong Laplacian", "stage3": "facejax stage 3: point-to-point ICP",
          "stage4": "facejax stage 4: point-to-plane ICP (final)",
          "nobasis_stage2": "facejax without basis, stage 2: landmarks + strong Laplacian",
          "nobasis_stage4": "facejax without basis, stage 4: point-to-plane ICP (final)",
          "nricp_sumner": "trimesh nricp_sumner", "nricp_amberg": "trimesh nricp_amberg"}
HEATMAP_SKIP = ("rigid", "stage3", "nobasis_stage2")   # six panels: the basis run's stages 1, 2, 4, the rest final
# Issue 21's figures for the ICT model at 10k vertices, on the cases where nricp_sumner ran
TARGETS = {"stage4_error_ratio_max": 0.5, "nobasis_stage4_error_ratio_max": 0.8, "speed_ratio_min": 10.0,
           "max_gap_mm": GAP_MM}
# The template keeps this region of the model's mesh: ICT's mesh is its whole skin, the mouth and eye
# sockets included; its "skin" region is the face, head and neck without them. Other models: all of it.
TEMPLATE_REGION = {"ict": "skin"}


class Setup(NamedTuple):
    """Shared data: template ``faces`` (F, 3); ``uv`` (V, 2); ``region`` (V,) bool, where errors are
    measured; ``template_valid`` (V,) bool, the ICP region given to facejax; ``landmark_index`` (68,);
    ``shapes`` (I, 24, V, 3) float64 mm, every subject under each of :data:`EXPRESSIONS` (index 0 the
    neutral) in the model frame; ``basis`` (B, V, 3), the mean one-hot deltas of the model's own
    expressions over ``basis_identities`` others; ``idents`` the subjects' identity batch (leading axis
    I); ``face_model`` the model object; ``region_name`` the model's region ``region`` is."""
    faces: np.ndarray
    uv: np.ndarray
    region: np.ndarray
    template_valid: np.ndarray
    landmark_index: np.ndarray
    shapes: np.ndarray
    basis: np.ndarray
    idents: dict
    face_model: Any = None
    region_name: str = "face"


class Case(NamedTuple):
    """One registration problem: ``template`` (V, 3) (the subject's neutral), ``scan`` (a
    :class:`~facejax.data.synthfaces.scan.Scan`), ``landmarks`` (68, 3) and ``gt`` (V, 3), both in the
    scan frame (mm)."""
    template: np.ndarray
    scan: sf_scan.Scan
    landmarks: np.ndarray
    gt: np.ndarray


def submesh(mesh: Mesh, keep: np.ndarray) -> Mesh:
    """The triangles of ``mesh`` whose three vertices are in ``keep`` (V,) bool, unused vertices dropped."""
    faces = np.asarray(mesh.faces)[np.asarray(keep, bool)[mesh.faces].all(1)]
    used = np.unique(faces)
    remap = np.full(len(mesh.uv), -1, np.int32)
    remap[used] = np.arange(len(used))
    return Mesh(np.asarray(mesh.uv)[used], remap[faces])


def template_mesh(fm, n: int) -> Mesh:
    """The template's topology: ``fm.mesh`` cut to :data:`TEMPLATE_REGION` (when the model has an entry),
    asking for as many more vertices as the cut removes, so that about ``n`` remain."""
    keep = TEMPLATE_REGION.get(fm.name)
    if keep is None:
        return fm.mesh(int(n))
    native = fm.mesh()
    ask = n * len(native.uv) / len(submesh(native, fm.region(keep, native.uv)).uv)
    for _ in range(2):      # the share the cut keeps varies with the resolution: one correction
        m = fm.mesh(int(round(ask)))
        cut = submesh(m, fm.region(keep, m.uv))
        ask *= n / len(cut.uv)
    return cut


def icp_region(fm, uv: np.ndarray) -> np.ndarray:
    """The template vertices facejax may match to the scan (V,) bool: where the model's scanner sees the
    face (SynthFaceDB: the box its scanner covers; else the "face" region without the scanner's holes)."""
    if fm.name == "synthfaces":
        fx, fy = sf.layout.uv_to_face(uv)
        return (np.abs(fx) < 75) & (fy > -95) & (fy < 85)
    out = np.asarray(fm.region("face", uv), bool).copy()
    for hole in synth_scan.DEFAULT_HOLES:
        out &= ~np.asarray(fm.region(hole, uv), bool)
    return out


def scanner_name(fm) -> str:
    return "facejax.data.synthfaces.scan.scan" if fm.name == "synthfaces" else "facejax.synth.scan.scan"


def scan_of(fm, key, ident, b, n_vertices: int) -> sf_scan.Scan:
    """A simulated scan of ``ident`` under blendweights ``b``: SynthFaceDB's own scanner for SynthFaceDB
    (issue 4's numbers), the general one for any other model (module docstring)."""
    if fm.name == "synthfaces":
        return sf_scan.scan(key, ident, b, n_vertices=int(n_vertices))
    return synth_scan.scan(fm, key, ident, b, n_vertices=int(n_vertices))


def basis_expressions(fm) -> list[str]:
    """The model's own expressions the generic basis is made of: all but a neutral."""
    return [e for e in fm.expressions if e != EXPRESSIONS[0]]


def make_setup(template_vertices: int, identities: int, basis_identities: int, seed: int = 0,
               face_model=DEFAULT_FACE_MODEL) -> Setup:
    """Template of about ``template_vertices`` vertices, ``identities`` subjects and a generic basis from
    ``basis_identities`` further identities of ``face_model`` (a name or a model), all sampled from ``seed``."""
    fm = get_face_model(face_model)
    top = template_mesh(fm, template_vertices)
    uv = np.asarray(top.uv)
    ids = training_data.sample_identities(fm, jax.random.PRNGKey(seed), identities + basis_identities)
    subjects = jax.tree.map(lambda x: x[:identities], ids)
    others = jax.tree.map(lambda x: x[identities:], ids)
    cases_b = np.stack([fm.blendweights(e) for e in EXPRESSIONS])         # SynthFaceDB: its one-hot rows
    shapes = training_data.surfaces_of_all(fm, subjects, uv, cases_b).astype(np.float64)
    # the neutral then every one-hot expression of the basis identities
    basis_b = np.concatenate([cases_b[:1], np.stack([fm.blendweights(e) for e in basis_expressions(fm)])])
    generic = training_data.surfaces_of_all(fm, others, uv, basis_b).astype(np.float64)
    basis = (generic[:, 1:] - generic[:, :1]).mean(0)
    region_name = "narrow_face" if "narrow_face" in fm.regions else "face"
    return Setup(np.asarray(top.faces), uv, np.asarray(fm.region(region_name, uv), bool), icp_region(fm, uv),
                 landmark_vertices(fm, uv, generic[:, 0], others), shapes, basis, subjects, fm, region_name)


def landmark_vertices(fm, uv: np.ndarray, neutrals: np.ndarray, idents) -> np.ndarray:
    """The template vertex (68,) of each iBUG-68 landmark. SynthFaceDB: the nearest in UV (its UV chart is
    the face plane; issue 4's choice). Other models: the nearest in 3-D on the mean neutral of ``idents``
    (the generic identities; ``neutrals`` (I, V, 3) theirs on the template): ICT's chart is stretched
    around the eyes, where the vertex nearest in UV can lie on the other lid, 8 mm away at 5k vertices."""
    lm_uv = np.asarray(fm.landmark_uv("ibug68"))
    if fm.name == "synthfaces":
        return np.argmin(((uv[None] - lm_uv[:, None]) ** 2).sum(-1), axis=1)
    neutral_b = np.asarray(fm.blendweights(EXPRESSIONS[0]))[None]
    lm = training_data.surfaces_of_all(fm, idents, lm_uv, neutral_b)[:, 0].mean(0)
    return np.argmin(((neutrals.mean(0)[None] - lm[:, None]) ** 2).sum(-1), axis=1)


def make_case(setup: Setup, subject: int, expression: str, scan_vertices: int, seed: int = 0) -> Case:
    """Scan subject ``subject`` under ``expression`` (one of :data:`EXPRESSIONS`); the scan's key is
    derived from ``(seed, subject, expression)``."""
    fm = setup.face_model
    e = EXPRESSIONS.index(expression)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed + 1), subject), e)
    ident = jax.tree.map(lambda x: x[subject], setup.idents)
    sc = scan_of(fm, key, ident, fm.blendweights(expression), scan_vertices)
    gt = setup.shapes[subject, e] @ np.asarray(sc.R, np.float64).T + np.asarray(sc.t, np.float64)
    return Case(setup.shapes[subject, 0], sc, gt[setup.landmark_index], gt)


def run_facejax(setup: Setup, case: Case, schedule: reg.Schedule = reg.DEFAULT_SCHEDULE, *, basis: bool = True,
                stage2_no_farther: bool = False, confidence: str = "weights") -> tuple[list[np.ndarray], float]:
    """The four-stage registration, with the generic basis or (``basis=False``) a rigid stage 1, stage 2
    guarded or not (``register``'s ``stage2_no_farther``), the scan's confidence as match weights
    (``"weights"``: ``register``'s ``scan_confidence``) or as a cut-off at :data:`SCAN_CONFIDENCE`
    (``"threshold"``: ``scan_valid``): (the mesh after each stage, 4 x (V, 3), wall seconds)."""
    if confidence not in CONFIDENCE_MODES:
        raise ValueError(f"confidence must be one of {CONFIDENCE_MODES}, got {confidence!r}")
    conf = np.asarray(case.scan.confidence, np.float64)
    scan = dict(scan_confidence=conf) if confidence == "weights" else dict(scan_valid=conf > SCAN_CONFIDENCE)
    t0 = time.perf_counter()
    r = reg.register(case.template, setup.faces, case.scan.verts, case.scan.faces, case.landmarks,
                     setup.landmark_index, setup.basis if basis else None, template_valid=setup.template_valid,
                     schedule=schedule, stage2_no_farther=stage2_no_farther, **scan)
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
    """Correspondence error over the error region: mean, median and 95th percentile (mm), and flips."""
    d = np.linalg.norm(X - case.gt, axis=1)[setup.region]
    return {"mean_mm": float(d.mean()), "median_mm": float(np.median(d)), "p95_mm": float(np.percentile(d, 95)),
            "flipped_triangles": flipped_triangles(X, case.gt, setup.faces, setup.region)}


def gap_target(scan: sf_scan.Scan, seen: bool = False) -> icp.Target:
    """The scan's surface for :func:`scan_gap`: its triangles without an outlier vertex (a spike is no
    surface) and off its border and the holes' borders (beyond them there is nothing to match); with
    ``seen``, also without a vertex of zero confidence (surface the scanner reports but says it did not
    see: the simulated scanner's view factor is 0 where the normal turns 84 degrees or more from the view)."""
    valid = ~np.asarray(scan.is_outlier, bool)
    if seen:
        valid &= np.asarray(scan.confidence) > 0
    return icp.make_target(scan.verts, scan.faces, valid)


def scan_distances(X: np.ndarray, target: icp.Target, region: np.ndarray) -> np.ndarray:
    """Distance (mm) from each vertex of the registered mesh ``X`` to the scan surface (V,), NaN outside
    ``region`` (V,) bool and where the closest scan point is not on a valid triangle of ``target``
    (:func:`gap_target`; a match needs all three vertices valid)."""
    m = icp.match(X, target, valid=region, d_max=np.inf, tau_n=-1.0)
    return np.where(m.weights > 0, m.distance, np.nan)


def scan_gap(X: np.ndarray, target: icp.Target, region: np.ndarray) -> float:
    """Largest :func:`scan_distances` of ``X`` (mm); NaN when no vertex qualifies."""
    d = scan_distances(X, target, region)
    return float(np.nanmax(d)) if np.isfinite(d).any() else float("nan")


def excess_gap(X: np.ndarray, gt: np.ndarray, target: icp.Target, region: np.ndarray) -> float:
    """Largest amount (mm) by which a vertex of ``X`` is farther from the scan than the same vertex of the
    ground truth ``gt``: the part of the gap the registration left, not the scan's own (its noise, its
    chords across curved skin, the surface it never saw). NaN when no vertex qualifies in both."""
    d = scan_distances(X, target, region) - scan_distances(gt, target, region)
    return float(np.nanmax(d)) if np.isfinite(d).any() else float("nan")


def register_all(setup: Setup, case: Case, bases: tuple[str, ...], baselines: bool,
                 stage2_no_farther: bool = False, confidence: str = "weights") -> tuple[dict, dict]:
    """Every method on one case: ({method: (V, 3) mesh}, {method: wall seconds or None}). ``bases``: which
    facejax runs, ``"generic"`` (stages 1-4) and/or ``"none"`` (:data:`NOBASIS`); ``stage2_no_farther``,
    ``confidence``: as in :func:`run_facejax`."""
    meshes, times = {"rigid": rigid_start(setup, case)}, {"rigid": None}
    if "generic" in bases:
        stages, seconds = run_facejax(setup, case, stage2_no_farther=stage2_no_farther, confidence=confidence)
        meshes.update(zip(STAGES, stages))
        times.update({m: None for m in STAGES[:-1]}, stage4=seconds)
    if "none" in bases:
        stages, seconds = run_facejax(setup, case, basis=False, stage2_no_farther=stage2_no_farther,
                                      confidence=confidence)
        meshes.update(nobasis_stage2=stages[1], nobasis_stage4=stages[3])
        times.update(nobasis_stage2=None, nobasis_stage4=seconds)
    if baselines:
        for name in BASELINES:
            meshes[name], times[name] = run_baseline(name, setup, case)
    return meshes, times


def peer_cases(n_cases: int, n: int | None, first: int, seed: int) -> set[int]:
    """The cases the peers run on: all when ``n`` is None or at least ``n_cases``; else case ``first``
    (the heat map's) and ``n - 1`` others drawn with ``seed``, so the subset spans identities and
    expressions instead of the first subject's."""
    if n is None or n >= n_cases:
        return set(range(n_cases))
    if n <= 0:
        return set()
    others = np.random.default_rng(seed).permutation([i for i in range(n_cases) if i != first])
    return {first, *others[:n - 1].tolist()}


def summarise(rows: list[dict], methods) -> dict:
    """Per method, over the registrations it ran: each error statistic averaged, the largest scan gap and
    how many registrations left one over :data:`GAP_MM`, wall seconds median and mean."""
    out = {}
    for m in methods:
        errs = [r["methods"][m] for r in rows if m in r["methods"]]
        if not errs:            # a peer given no case (--baseline-cases 0)
            continue
        s = {k: float(np.mean([e[k] for e in errs])) for k in ("mean_mm", "median_mm", "p95_mm", "flipped_triangles")}
        gaps = np.array([e["max_gap_mm"] for e in errs])
        s["registrations"] = len(errs)
        s["max_gap_mm"] = float(np.nanmax(gaps)) if np.isfinite(gaps).any() else None
        s["gap_over_2mm"] = int((gaps > GAP_MM).sum())
        for key in ("excess_gap", "seen_excess_gap"):
            excess = np.array([e.get(f"{key}_mm", np.nan) for e in errs])
            s[f"max_{key}_mm"] = float(np.nanmax(excess)) if np.isfinite(excess).any() else None
            s[f"{key}_over_2mm"] = int((excess > GAP_MM).sum())
        secs = [e["seconds"] for e in errs if e["seconds"] is not None]
        s["seconds_median"] = float(np.median(secs)) if secs else None
        s["seconds_mean"] = float(np.mean(secs)) if secs else None
        out[m] = s
    return out


def versus(rows: list[dict], peer: str = "nricp_sumner", ours=("stage4", "nobasis_stage4")) -> dict:
    """facejax against ``peer`` on the cases where both ran: per final method of ``ours``, its mean error
    over the peer's (means over those cases) and the peer's median seconds over its own (speed ratio)."""
    out = {"peer": peer}
    for m in ours:
        both = [r["methods"] for r in rows if peer in r["methods"] and m in r["methods"]]
        if not both:
            continue
        mean = lambda k: float(np.mean([r[k]["mean_mm"] for r in both]))
        secs = lambda k: float(np.median([r[k]["seconds"] for r in both]))
        out[m] = {"cases": len(both), "mean_mm": mean(m), "peer_mean_mm": mean(peer),
                  "error_ratio": mean(m) / mean(peer), "seconds_median": secs(m), "peer_seconds_median": secs(peer),
                  "speed_ratio": secs(peer) / secs(m)}
    return out


def _srgb_to_linear(c):
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def heatmap(path: Path, setup: Setup, face_frame: np.ndarray, errors: dict, *, cmap: str = "viridis",
            size: int = 320, vmin: float = 0.05) -> tuple[float, float]:
    """Render the ground-truth expression ``face_frame`` (V, 3) once per method in ``errors``
    ({method: (V,) mm}), coloured by that method's error (grey outside the error region) on one shared
    logarithmic colour bar from ``vmin`` mm to a round number above every method's 95th percentile,
    framed on the error region from the front; writes a PNG and returns the colour bar's range (mm)."""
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
    lo, hi = face_frame[setup.region].min(0), face_frame[setup.region].max(0)
    distance = 700.0
    half = 0.55 * float(np.max(hi[:2] - lo[:2])) + 5.0       # the region's larger side plus a margin (mm)
    view = dict(distance=distance, fov_deg=float(np.rad2deg(2 * np.arctan(half / distance))),
                center=(float(0.5 * (lo[0] + hi[0])), float(0.5 * (lo[1] + hi[1])), float(hi[2])))
    cols = 3
    rows = int(np.ceil(len(errors) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.9 * cols + 1.2, 3.3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (name, e) in zip(axes.ravel(), errors.items()):
        # matplotlib's colours are sRGB; the renderer shades linear albedo and we encode back to sRGB
        albedo = np.where(setup.region[:, None], _srgb_to_linear(cm(norm(np.maximum(e, vmin)))[:, :3]), 0.35)
        img = preview.render(face_frame, setup.faces, albedo, size=size, light=(0.2, 0.3, 1.0), **view)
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


def table(summary: dict, setup: Setup, cold_s: float, vs: dict, gt_gap: float) -> str:
    """The Markdown table of the summary (one row per method) and the comparison with nricp_sumner;
    ``gt_gap``: the ground truth's own largest gap to the scan (mm)."""
    fm = setup.face_model
    lines = [f"{fm.name}: correspondence error over the template's {setup.region_name!r} region, averaged over "
             f"the registrations each method ran (the thesis reports no quantitative registration numbers, "
             f"only Figs. 2.6-2.9). Gap: the largest distance from that region to the scan surface; beyond the "
             f"truth: the largest amount by which a vertex is farther from the scan than the same vertex of the "
             f"ground truth (what the registration left, not the scan's own gaps); seen: the same over the "
             f"scan's surface of nonzero confidence.", "",
             "| method | registrations | mean (mm) | median (mm) | p95 (mm) | flipped triangles | largest gap (mm) | "
             f"gaps > {GAP_MM:g} mm | largest gap beyond the truth (mm) | beyond the truth > {GAP_MM:g} mm | "
             f"seen: beyond the truth > {GAP_MM:g} mm | s / registration (median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, s in summary.items():
        lines.append(f"| {LABELS[m]} | {s['registrations']} | {s['mean_mm']:.3f} | {s['median_mm']:.3f} | "
                     f"{s['p95_mm']:.3f} | {s['flipped_triangles']:.1f} | {_fmt(s['max_gap_mm'], '.2f')} | "
                     f"{s['gap_over_2mm']} | {_fmt(s['max_excess_gap_mm'], '.2f')} | {s['excess_gap_over_2mm']} | "
                     f"{s['seen_excess_gap_over_2mm']} | {_fmt(s['seconds_median'], '.2f')} |")
    lines += ["", f"facejax's time covers all four stages (stages 1-3 are its intermediate meshes); its first, "
              f"untimed warm-up registration (jit compilation) took {cold_s:.1f} s. The ground truth itself is "
              f"up to {gt_gap:.2f} mm from the scan (noise, the scan's chords across curved skin, surface it never saw)."]
    for m in ("stage4", "nobasis_stage4"):
        if m in vs:
            v, target = vs[m], TARGETS[f"{m}_error_ratio_max"]
            lines += ["", f"On the {v['cases']} registrations {vs['peer']} ran: {LABELS[m]} {v['mean_mm']:.3f} mm "
                      f"against {v['peer_mean_mm']:.3f} mm, {v['error_ratio']:.2f}x its error (issue 21: at most "
                      f"{target:g}x on ICT); speed ratio {v['speed_ratio']:.1f} ({vs['peer']}'s median seconds over "
                      f"facejax's; issue 21: at least {TARGETS['speed_ratio_min']:g} at 10k vertices)."]
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="default")
    ap.add_argument("--face-model", choices=FACE_MODELS, default=DEFAULT_FACE_MODEL)
    ap.add_argument("--out", default="results/registration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--basis", choices=sorted(BASES), default="both",
                    help="facejax with the generic stage-1 basis, without one, or both (each case twice)")
    ap.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                    help="also run trimesh's nricp_sumner and nricp_amberg")
    ap.add_argument("--stage2-no-farther", action="store_true",
                    help="guard facejax's stage 2 against ending farther from the scan than stage 1 (register's "
                         "stage2_no_farther; off by default, as in register)")
    ap.add_argument("--scan-confidence", choices=CONFIDENCE_MODES, default="weights",
                    help="facejax gets the scan's confidence as match weights (register's scan_confidence, "
                         f"default) or as a cut-off at {SCAN_CONFIDENCE} (scan_valid)")
    ap.add_argument("--baseline-cases", type=int, default=None,
                    help="run the peers on this many cases only (default: the preset's; tiny and default: all)")
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    n_peer = p["baseline_cases"] if args.baseline_cases is None else args.baseline_cases
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    skipped = None if args.baselines else "--no-baselines"
    if args.baselines and (why := baselines_available()):
        skipped = why
    baselines = skipped is None
    bases = BASES[args.basis]
    methods = ("rigid",) + (STAGES if "generic" in bases else ()) + (NOBASIS if "none" in bases else ()) + \
        (BASELINES if baselines else ())

    setup = make_setup(p["template_vertices"], p["identities"], p["basis_identities"], args.seed, args.face_model)
    fm = setup.face_model
    jobs = [(i, e) for i in range(p["identities"]) for e in p["expressions"]]
    figure_e = FIGURE_EXPRESSION if FIGURE_EXPRESSION in p["expressions"] else p["expressions"][0]
    peers_on = peer_cases(len(jobs), n_peer, jobs.index((0, figure_e)), args.seed) if baselines else set()
    rows, cold_s, figure = [], None, None
    for k, (i, e) in enumerate(tqdm(jobs, desc="registrations")):
        case = make_case(setup, i, e, p["scan_vertices"], args.seed)
        if cold_s is None:          # warm up the jitted parts once, so per-registration times exclude compilation
            cold_s = run_facejax(setup, case, basis="generic" in bases, confidence=args.scan_confidence)[1]
        meshes, times = register_all(setup, case, bases, k in peers_on, args.stage2_no_farther, args.scan_confidence)
        target, seen = gap_target(case.scan), gap_target(case.scan, seen=True)
        stats = {m: {**error_stats(X, case, setup), "max_gap_mm": scan_gap(X, target, setup.region),
                     "excess_gap_mm": excess_gap(X, case.gt, target, setup.region),
                     "seen_excess_gap_mm": excess_gap(X, case.gt, seen, setup.region),
                     "seconds": times[m]} for m, X in meshes.items()}
        rows.append({"identity": i, "expression": e, "scan_vertices": len(case.scan.verts),
                     "gt_max_gap_mm": scan_gap(case.gt, target, setup.region), "methods": stats})
        tqdm.write(f"id {i} {e:>18}: " + ", ".join(f"{m} {s['mean_mm']:.3f}" for m, s in stats.items() if m != "rigid"))
        if (i, e) == (0, figure_e):
            figure = (setup.shapes[i, EXPRESSIONS.index(e)],
                      {m: np.linalg.norm(X - case.gt, axis=1) for m, X in meshes.items() if m not in HEATMAP_SKIP})

    summary = summarise(rows, methods)
    vs = versus(rows)
    vrange = heatmap(out / "heatmap.png", setup, figure[0], figure[1])
    config = {**p, "expressions": list(p["expressions"]), "baseline_cases": n_peer, "face_model": fm.name,
              "template_vertices_actual": len(setup.uv), "template_region": TEMPLATE_REGION.get(fm.name),
              "error_region": setup.region_name, "icp_region_vertices": int(setup.template_valid.sum()),
              "error_region_vertices": int(setup.region.sum()), "scanner": scanner_name(fm),
              "basis": list(bases), "stage2_no_farther": args.stage2_no_farther, "basis_shapes": len(setup.basis), "scan_confidence": args.scan_confidence,
              "scan_confidence_threshold": SCAN_CONFIDENCE if args.scan_confidence == "threshold" else None,
              "gap_mm": GAP_MM}
    res = {"preset": args.preset, "seed": args.seed, "config": config,
           "baselines": {"run": baselines, "cases": sorted(peers_on), **({"skipped": skipped} if skipped else {})},
           "facejax_cold_first_s": cold_s, "summary": summary, "versus": vs, "targets": TARGETS,
           "labels": {m: LABELS[m] for m in methods}, "per_registration": rows,
           "heatmap": {"file": "heatmap.png", "identity": 0, "expression": figure_e, "colour_range_mm": list(vrange)}}
    (out / "results.json").write_text(json.dumps(res, indent=1))
    md = table(summary, setup, cold_s, vs, max(r["gt_max_gap_mm"] for r in rows))
    if skipped:
        md += f"\n\nBaselines not run: {skipped}."
    (out / "results.md").write_text(md + "\n")
    print(md)
    return res


if __name__ == "__main__":
    main()
