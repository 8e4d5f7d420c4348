"""The multi-stage scan registration of the thesis (Sec. 2.2.2, "Expression Registration", Eq. 2.1-2.3).

``register`` brings a template (a subject's registered neutral, V vertices) onto an expression scan:

1. linear blendshape model + rigid fit to the scan's 3-D landmarks (Eq. 2.1);
2. one Laplacian solve with landmark constraints and a strong Laplacian;
3. twenty point-to-point non-rigid ICP steps;
4. ten point-to-plane steps,

with the regularisation relaxed over the iterations (our default weights, geometric
interpolation of weights, linear of ``d_max``). Correspondences are recomputed before every ICP step
and used only where both ends are valid (template mask; scan confidence, holes, scan border).
``register_neutral`` is the neutral's entry point (landmarks and contours + Laplacian deformation,
then the dense stages), ``register_subject`` registers all expressions of a subject from its neutral.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from tqdm.auto import tqdm

from facejax.geometry import blendshapes as _bs
from facejax.geometry import icp as _icp
from facejax.geometry import laplacian as _lap
from facejax.geometry import mesh as _mesh
from facejax.geometry import rigid as _rigid
from facejax.geometry import sparse as _sparse

__all__ = ["Stage", "Schedule", "DEFAULT_SCHEDULE", "Energies", "StageReport", "Registration", "register",
           "register_neutral", "register_subject", "UNITS_TO_MM", "FACE_SPAN_MM"]


@dataclass(frozen=True)
class Stage:
    """One ICP stage: ``steps`` linear solves; weights go ``(start, end)`` geometrically, d_max linearly."""
    steps: int
    point_to_plane: bool
    w_landmarks: float
    w_icp: float
    w_laplacian: tuple[float, float]
    w_shape: tuple[float, float]
    d_max: tuple[float, float]
    tau_n: float

    def at(self, k: int) -> dict:
        f = k / max(self.steps - 1, 1)
        geo = lambda ab: ab[0] * (ab[1] / ab[0]) ** f
        return {"w_laplacian": geo(self.w_laplacian), "w_shape": geo(self.w_shape),
                "d_max": self.d_max[0] + f * (self.d_max[1] - self.d_max[0])}


@dataclass(frozen=True)
class Schedule:
    """Stage 2's landmark and Laplacian weights, then the ICP stages (thesis Sec. 2.2.2; our default weights)."""
    landmark_weight: float = 100.0
    laplacian_weight: float = 100.0
    icp: tuple[Stage, ...] = field(default_factory=lambda: (
        Stage(20, False, 10.0, 1.0, (50.0, 1.0), (10.0, 0.5), (10.0, 3.0), 0.5),
        Stage(10, True, 10.0, 1.0, (1.0, 0.1), (0.5, 0.05), (3.0, 1.5), 0.7),
    ))
    # how point-to-plane steps are solved (see icp.nonrigid_step): "projected" (V x V, warm-started
    # CG on a reused factor) or True (the exact 3V x 3V system, one factorisation per step)
    point_to_plane_solve: bool | str = "projected"
    # V x V steps: CG preconditioned by a Cholesky factor shared by consecutive steps
    warm_solver: bool = True
    # how many factors the warm solver plans for the ICP steps: the range of the Laplacian weight is
    # split into this many equal parts on a log scale, and each part's steps share one factor built
    # at the part's geometric-mean weights (CG then needs few steps at either end of the part)
    warm_factorizations: int = 2
    # the first ICP stage's starting capture range widens to reach what stage 2 leaves: to
    # ``capture_margin`` times the ``capture_quantile`` of the template's distances to the scan after
    # stage 2 (valid vertices with a valid closest point), at most ``capture_max_mm``; a region stage 2
    # leaves beyond d_max would otherwise take no correspondence at all (None: the schedule's d_max as is)
    capture_quantile: float | None = 1.0
    capture_margin: float = 1.25
    capture_max_mm: float = 50.0


DEFAULT_SCHEDULE = Schedule()
_vertex_normals = jax.jit(_mesh.vertex_normals)     # compiled once per mesh size, then ~1 ms a call


@dataclass(frozen=True)
class Energies:
    """Unweighted energy terms of a stage's result ``X`` (V, 3), each a sum of squares in mm^2.

    landmarks: ``sum_l ||X[landmark_index[l]] - landmarks[l]||^2``;
    laplacian: ``||L X - L X_ref||^2``, ``X_ref`` the mesh the stage's last solve started from
    (stage 1: its own result, so 0);
    icp: ICP stages only, ``sum_i c_i ||p_i - x_i||^2`` with the last step's weights ``c_i`` and
    matches ``p_i`` (point-to-plane stages: ``c_i (n_i . (p_i - x_i))^2``), else None;
    shape: ICP stages only, ``||X - X_2||^2`` over the vertices outside ``template_valid`` (``X_2``
    the stage-2 mesh they are held to), else None."""
    landmarks: float
    laplacian: float
    icp: float | None = None
    shape: float | None = None


StageKind = Literal["landmark_fit", "laplacian", "point_to_point", "point_to_plane"]


@dataclass(frozen=True)
class StageReport:
    """Diagnostics of one registration stage (an entry of ``Registration.stages``). Distances run from
    the stage's mesh to the scan, over the vertices in ``template_valid`` whose closest scan point lies
    on a valid scan triangle (no distance or normal limit).

    index: stage number, 1-based, in the order the stages ran;
    kind: ``"landmark_fit"`` (stage 1), ``"laplacian"`` (stage 2), ``"point_to_point"`` or
    ``"point_to_plane"`` (an ICP stage);
    name: a human-readable description, e.g. ``"point-to-point ICP"``;
    solves: linear solves the stage made (0 for a closed-form fit);
    mean_mm, p95_mm: mean and 95th-percentile distance to the scan, mm (NaN when ``matched`` is 0);
    matched: how many vertices those distances are taken over;
    energy: the stage's :class:`Energies` (mm^2); None for ``register_neutral``'s stages 1 and 2;
    valid_correspondences: ICP stages, correspondences with nonzero weight at the stage's last step;
    factorizations: ICP stages with ``Schedule.warm_solver``, sparse factorisations the stage made;
    cg_iterations: same stages, the CG steps of each of its ``solves`` solves (-1: a direct solve);
    weights: ``register``'s stage 1 with a basis, the fitted blendshape weights (B,), unitless;
    scale: ``register_neutral``'s stage 1, the similarity's scale factor, unitless;
    kept: stage 2, the fraction of its solve's displacement kept: 1, or less when the whole step ends
    farther from the scan than stage 1 (landmarks that disagree with the scan, such as another
    landmark convention, pull the mesh off it); the stage's mesh is stage 1's plus that fraction;
    unmatched: ICP stages, vertices in ``template_valid`` of the stage's mesh whose closest scan point is
    valid but that the stage's last capture rejects (beyond its last d_max, or normals apart by more
    than its tau_n): parts of the template the stage leaves off the scan.
    Fields that do not apply to a stage are None."""
    index: int
    kind: StageKind
    name: str
    solves: int
    mean_mm: float
    p95_mm: float
    matched: int
    energy: Energies | None = None
    valid_correspondences: int | None = None
    factorizations: int | None = None
    cg_iterations: tuple[int, ...] | None = None
    weights: tuple[float, ...] | None = None
    scale: float | None = None
    kept: float | None = None
    unmatched: int | None = None

    def to_dict(self) -> dict:
        """All fields as plain JSON-ready values (nested dicts, tuples as sequences, None kept)."""
        return asdict(self)


class Registration(NamedTuple):
    """``verts`` (V, 3) the registered template; ``stages`` one :class:`StageReport` per stage, in
    order; ``stage_verts`` the mesh (V, 3) after each stage."""
    verts: np.ndarray
    stages: list[StageReport]
    stage_verts: list[np.ndarray]


def _unrestricted_matches(X, target, template_valid):
    return _icp.match(X, target, valid=template_valid, d_max=np.inf, tau_n=-1.0)


def _distance_report(X, target, template_valid, matches=None):
    """Distances from ``X`` to the scan; ``matches``: :func:`_unrestricted_matches` of ``X`` if known."""
    m = _unrestricted_matches(X, target, template_valid) if matches is None else matches
    d = m.distance[m.weights > 0]
    if len(d) == 0:
        return {"mean_mm": float("nan"), "p95_mm": float("nan"), "matched": 0}
    return {"mean_mm": float(d.mean()), "p95_mm": float(np.percentile(d, 95)), "matched": int(len(d))}


def _energies(X, L, reference, landmark_index, landmarks, matches=None, point_to_plane=False,
              shape_mask=None, shape_targets=None) -> Energies:
    e = {"landmarks": float(np.sum((X[landmark_index] - landmarks) ** 2)),
         "laplacian": float(np.sum((L @ X - L @ reference) ** 2))}
    if matches is not None:
        r = matches.points - X
        e["icp"] = float(np.sum(matches.weights * (np.sum(r * matches.normals, 1) ** 2 if point_to_plane
                                                   else np.sum(r * r, 1))))
    if shape_mask is not None:
        e["shape"] = float(np.sum((X[shape_mask] - shape_targets[shape_mask]) ** 2))
    return Energies(**e)


def _check_inputs(template, faces, landmarks, landmark_index, basis):
    X = np.asarray(template, np.float64)
    _mesh.validate(X, faces)
    lm = np.asarray(landmarks, np.float64)
    idx = np.asarray(landmark_index, np.int64)
    if lm.ndim != 2 or lm.shape[1] != 3 or lm.shape[0] != idx.shape[0] or idx.ndim != 1:
        raise ValueError(f"landmarks (L, 3) and landmark_index (L,) must agree, got {lm.shape} and {idx.shape}")
    if not np.isfinite(lm).all():
        raise ValueError(f"landmark {int(np.argmax(~np.isfinite(lm).all(1)))} is not finite")
    if idx.size == 0 or idx.min() < 0 or idx.max() >= len(X):
        raise ValueError(f"landmark indices must be in [0, {len(X)}), got {idx.min() if idx.size else 'none'}"
                         f"..{idx.max() if idx.size else ''}")
    if basis is not None:
        b = np.asarray(basis)
        if b.ndim != 3 or b.shape[1:] != X.shape:
            raise ValueError(f"basis must be (B, {len(X)}, 3), got {b.shape}")
    return X, lm, idx


UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
FACE_SPAN_MM = (60.0, 400.0)     # bounding-box diagonal of a face's landmarks, any layout: a sanity range


def _in_mm(units: str, what: str, points: np.ndarray) -> float:
    """The factor from ``units`` to millimetres, after checking that ``points`` (landmarks, in those
    units) span a face: every distance in :class:`Schedule` is in millimetres, so a face in other
    units registers differently, with no other sign of it."""
    if units not in UNITS_TO_MM:
        raise ValueError(f"units must be one of {tuple(UNITS_TO_MM)}, got {units!r}")
    k = UNITS_TO_MM[units]
    span = float(np.linalg.norm(np.ptp(points, axis=0))) * k
    lo, hi = FACE_SPAN_MM
    if not lo <= span <= hi:
        guess = next((u for u, f in UNITS_TO_MM.items() if lo <= span / k * f <= hi), None)
        hint = f"; if they are in {guess}, pass units={guess!r}" if guess else ""
        in_mm = "" if k == 1.0 else f" ({span:.4g} mm)"
        raise ValueError(f"the {what} span {span / k:.4g} {units}{in_mm}, outside the {lo:.0f}-{hi:.0f} mm "
                         f"of a face's landmarks{hint}")
    return k


def _scaled(r: Registration, k: float) -> Registration:
    """A registration computed in millimetres, in the caller's units (the stage reports stay in mm)."""
    return r if k == 1.0 else Registration(r.verts / k, r.stages, [v / k for v in r.stage_verts])


def _factor_plan(schedule: Schedule) -> list[tuple[bool, tuple[float, float]]]:
    """Per ICP step (all stages in order): (starts a new part, (w_laplacian, w_shape) of its factor)."""
    n = schedule.warm_factorizations
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"Schedule.warm_factorizations must be an integer >= 1, got {n!r}")
    w = np.array([[st.at(k)["w_laplacian"], st.at(k)["w_shape"]] for st in schedule.icp for k in range(st.steps)])
    if len(w) == 0:
        return []
    n = min(int(n), len(w))
    logw = np.log(w[:, 0])
    span = logw.max() - logw.min()
    part = np.zeros(len(w), int) if span == 0 else np.minimum(((logw.max() - logw) / span * n).astype(int), n - 1)
    plan = []
    for i, q in enumerate(part):
        rows = w[part == q]
        mid = tuple(float(np.sqrt(rows[:, j].max() * max(rows[:, j].min(), 1e-12))) for j in range(2))
        plan.append((i == 0 or q != part[i - 1], mid))
    return plan


STAGE2_FRACTIONS = (1.0, 0.75, 0.5, 0.25, 0.0)   # stage 2 steps tried, largest first, when the whole one ends farther


def _no_farther(X1, X2, target, template_valid, first: StageReport, on: bool = True):
    """Stage 2's mesh: the whole step ``X2``, or, if it ends farther from the scan (mean distance) than
    stage 1's ``first`` report, ``X1 + a (X2 - X1)`` for the ``a`` in :data:`STAGE2_FRACTIONS` with the
    smallest mean distance (the largest ``a`` on ties); a = 0 is stage 1 itself, so stage 2 never ends farther from the scan than its start.
    Returns (mesh, a, its :func:`_unrestricted_matches`); with ``on`` False, the whole step.

    The distance to the scan cannot tell a step that landmarks pull the right way from one they pull
    the wrong way: on ICT expression scans from the subject's own neutral, a smile's full step ends
    farther from the scan (the strong Laplacian bends the surface between the moved mouth corners off
    it) yet closer in correspondence, which the ICP stages keep, so trimming it costs final accuracy.
    So :func:`register` (a subject's own neutral, the same landmark convention) takes the whole step by
    default and :func:`register_neutral` (another person's or model's template, whose landmarks may
    mean something else) guards it; a trimmed step (``kept`` < 1) with trusted landmarks is worth a
    second run with the guard off (docs/registration.md)."""
    if not on:
        return X2, 1.0, _unrestricted_matches(X2, target, template_valid)
    best = None
    for a in STAGE2_FRACTIONS:
        X = X2 if a == 1.0 else X1 + a * (X2 - X1)
        m = _unrestricted_matches(X, target, template_valid)
        mean = _distance_report(X, target, template_valid, m)["mean_mm"]
        if a == 1.0 and not mean > first.mean_mm:         # the usual case: one search, the whole step
            return X, a, m
        if best is None or mean < best[0]:
            best = (mean, X, a, m)
    return best[1], best[2], best[3]


def _capture_range(schedule: Schedule, unrestricted) -> float:
    """The first ICP stage's starting d_max (mm): the schedule's, widened to reach what stage 2 left
    (see :class:`Schedule`'s ``capture_*``)."""
    d0 = schedule.icp[0].d_max[0] if schedule.icp else 0.0
    q = schedule.capture_quantile
    if q is None:
        return d0
    if not 0.0 < q <= 1.0:
        raise ValueError(f"Schedule.capture_quantile must be in (0, 1] or None, got {q!r}")
    d = unrestricted.distance[unrestricted.weights > 0]
    if len(d) == 0:
        return d0
    return float(max(d0, min(schedule.capture_margin * np.quantile(d, q), schedule.capture_max_mm)))


def _dense_stages(X, faces, L, target, lm, idx, template_valid, schedule, stages, stage_verts, progress,
                  unrestricted):
    """The ICP stages from ``X``; ``unrestricted``: :func:`_unrestricted_matches` of ``X``, reweighted
    for each stage's first step instead of searching again (as the end-of-stage report is)."""
    shape_mask = ~template_valid
    start = X.copy()
    d_max_start = _capture_range(schedule, unrestricted)
    gram = _icp.make_gram(L)            # built once: every step reuses its matrix and diagonal positions
    solver = _sparse.WarmSolver() if schedule.warm_solver else None
    plan = iter(_factor_plan(schedule))
    for s_i, stage in enumerate(schedule.icp):
        matches = None
        n_fac, n_it = (solver.factorizations, len(solver.iterations)) if solver else (0, 0)
        if s_i == 0 and d_max_start > stage.d_max[0]:
            stage = replace(stage, d_max=(d_max_start, stage.d_max[1]))
        for k in tqdm(range(stage.steps), desc=f"stage {3 + s_i}", disable=not progress, leave=False):
            p = stage.at(k)
            new_part, pre_weights = next(plan)
            if solver is not None and new_part:
                solver.reset()
            normals = np.asarray(_vertex_normals(X, faces), np.float64)
            search = dict(normals=normals, valid=template_valid, d_max=p["d_max"], tau_n=stage.tau_n)
            matches = _icp.reweight(unrestricted, **search) if k == 0 else _icp.match(X, target, **search)
            if not (matches.weights > 0).any():
                raise ValueError(f"stage {3 + s_i} step {k}: no valid correspondences (d_max {p['d_max']:.2f} mm); "
                                 "is the template aligned with the scan?")
            X_prev = X
            X = _icp.nonrigid_step(X, matches, L, X_prev, w_icp=stage.w_icp, w_laplacian=p["w_laplacian"],
                                   point_to_plane=stage.point_to_plane and schedule.point_to_plane_solve,
                                   landmarks=idx, landmark_targets=lm, w_landmarks=stage.w_landmarks,
                                   shape_mask=shape_mask, shape_targets=start, w_shape=p["w_shape"],
                                   laplacian_gram=gram, solver=solver, preconditioner_weights=pre_weights)
        kind = "point_to_plane" if stage.point_to_plane else "point_to_point"
        unrestricted = _unrestricted_matches(X, target, template_valid)
        # what the stage's last capture (d_max, tau_n) would reject on its final mesh, of what has scan under it
        final = _icp.reweight(unrestricted, normals=np.asarray(_vertex_normals(X, faces), np.float64),
                              valid=template_valid, d_max=p["d_max"], tau_n=stage.tau_n)
        unmatched = int(((unrestricted.weights > 0) & ~(final.weights > 0)).sum())
        stages.append(StageReport(3 + s_i, kind, f"{kind.replace('_', '-')} ICP",
                                  solves=stage.steps, valid_correspondences=int((matches.weights > 0).sum()),
                                  unmatched=unmatched,
                                  **({"factorizations": solver.factorizations - n_fac,
                                      "cg_iterations": tuple(solver.iterations[n_it:])} if solver else {}),
                                  energy=_energies(X, L, X_prev, idx, lm, matches, stage.point_to_plane,
                                                   shape_mask, start),
                                  **_distance_report(X, target, template_valid, unrestricted)))
        stage_verts.append(X.copy())
    return X


def _stage1(X0, lm, idx, basis):
    """Stage 1: linear model + rigid fit to the landmarks (Eq. 2.1), or rigid only: (X1, weights or None)."""
    if basis is None:
        R, t = (np.asarray(a, np.float64) for a in _rigid.kabsch(X0[idx], lm))
        return X0 @ R.T + t, None
    fit = _bs.fit_to_landmarks(jnp.asarray(lm, jnp.float32), jnp.asarray(X0, jnp.float32),
                               jnp.asarray(basis, jnp.float32), jnp.asarray(idx))
    return np.asarray(fit.mesh, np.float64), np.asarray(fit.w)


def register(template, faces, scan_verts, scan_faces, landmarks, landmark_index, basis=None, *,
             template_valid=None, scan_valid=None, scan_confidence=None, scan_normals=None,
             stage2_no_farther: bool = False, schedule: Schedule = DEFAULT_SCHEDULE,
             laplacian: sp.spmatrix | None = None, units: str = "mm", progress: bool = False) -> Registration:
    """Register ``template`` (V, 3) with ``faces`` onto a scan: a mesh (``scan_verts`` (Vs, 3),
    ``scan_faces``) or a point cloud (``scan_faces=None`` and its unit ``scan_normals`` (Vs, 3)).

    landmarks: (L, 3) scan-frame 3-D landmarks, matched to template vertices ``landmark_index`` (L,);
    basis: (B, V, 3) expression deltas for stage 1 (None: rigid only); template_valid: (V,) bool,
    vertices that may take ICP constraints (the rest get shape preservation); scan_valid: (Vs,) bool
    (holes, parts not to match); scan_confidence: (Vs,) in [0, 1], a scanner's per-vertex confidence,
    weighting each correspondence by the confidence where it lands (:func:`facejax.geometry.icp.make_target`)
    rather than cutting low-confidence surface away, which leaves a region the scanner saw only at a
    grazing angle (under the chin of an open jaw) with no correspondence at all; laplacian: (V, V), default the row-normalised cotangent Laplacian of
    the template rest pose; stage2_no_farther: keep only as much of stage 2's step as does not end
    farther from the scan than stage 1 (:func:`_no_farther`; off by default here: the template is the
    subject's own neutral, whose landmarks mean what the scan's do). units: of the template, scan, landmarks and basis, ``"mm"`` (default),
    ``"cm"`` or ``"m"``; the work is done in millimetres (the :class:`Schedule`'s distances), the
    result comes back in ``units`` and the stage reports in mm. Landmarks that do not span a face in
    those units (:data:`FACE_SPAN_MM`) are a ValueError that says which units they look like.
    """
    X0, lm, idx = _check_inputs(template, faces, landmarks, landmark_index, basis)
    k = _in_mm(units, "scan landmarks", lm)
    _in_mm(units, "template's landmark vertices", X0[idx])
    if k != 1.0:
        X0, lm, scan_verts = X0 * k, lm * k, np.asarray(scan_verts, np.float64) * k
        basis = None if basis is None else np.asarray(basis) * k
    V = len(X0)
    tv = np.ones(V, bool) if template_valid is None else np.asarray(template_valid, bool)
    if tv.shape != (V,) or not tv.any():
        raise ValueError(f"template_valid must be ({V},) with at least one True")
    L = _lap.row_normalized_laplacian(X0, faces) if laplacian is None else sp.csr_matrix(laplacian)
    # Stage 2's matrix depends only on L and the landmark indices, so it is factorised on the second
    # core while the scan's search tree is built and stage 1 runs (the factorisation's BLAS work runs
    # outside the GIL, so the two overlap).
    with ThreadPoolExecutor(max_workers=1) as pool:
        stage2 = pool.submit(_lap.prepare, X0, faces, handles=idx, handle_weight=schedule.landmark_weight,
                             laplacian_weight=schedule.laplacian_weight, laplacian=L)
        target = _icp.make_target(scan_verts, scan_faces, scan_valid, normals=scan_normals,
                                  confidence=scan_confidence)
        X1, w = _stage1(X0, lm, idx, basis)
        d = stage2.result()
    stages, stage_verts = [], []
    stages.append(StageReport(1, "landmark_fit", "linear model + rigid", solves=1,
                              weights=None if w is None else tuple(w.tolist()),
                              energy=_energies(X1, L, X1, idx, lm), **_distance_report(X1, target, tv)))
    stage_verts.append(X1)
    # Stage 2: landmarks + strong Laplacian around the stage-1 shape, never ending farther from the scan
    X2, kept, unrestricted = _no_farther(X1, _lap.apply_host(d, X1, handle_targets=lm), target, tv, stages[0],
                                         stage2_no_farther)
    stages.append(StageReport(2, "laplacian", "landmarks + strong Laplacian", solves=1, kept=kept,
                              energy=_energies(X2, L, X1, idx, lm), **_distance_report(X2, target, tv, unrestricted)))
    stage_verts.append(X2)
    X = _dense_stages(X2, faces, L, target, lm, idx, tv, schedule, stages, stage_verts, progress, unrestricted)
    return _scaled(Registration(X, stages, stage_verts), k)


def register_neutral(template, faces, scan_verts, scan_faces, landmarks, landmark_index, *, contours=(),
                     template_valid=None, scan_valid=None, scan_confidence=None, scan_normals=None,
                     stage2_no_farther: bool = True,
                     schedule: Schedule = DEFAULT_SCHEDULE,
                     contour_spacing_mm: float = 2.0, units: str = "mm", progress: bool = False) -> Registration:
    """Neutral registration: similarity alignment on landmarks (Umeyama), a Laplacian deformation with
    landmark and contour constraints (w = 100 each, Laplacian weight 1: fixed, ``schedule``'s
    ``landmark_weight`` and ``laplacian_weight`` are :func:`register`'s stage 2 only), then the dense
    ICP stages of ``schedule``. The scan is a mesh or,
    with ``scan_faces=None``, a point cloud with unit ``scan_normals``, and ``scan_valid`` and
    ``scan_confidence`` are as in :func:`register`.
    stage2_no_farther (on by default): stage 2 never ends farther from the scan than the similarity
    start; a template from another person or model may carry landmarks that mean other places.

    contours: pairs ``(template_vertex_path (P,), scan_polyline (M, 3))``; both are resampled to one
    point per ``contour_spacing_mm`` of scan polyline by normalised arc length (our choice). units: of
    the scan, its landmarks and contours (``"mm"``, ``"cm"`` or ``"m"``, checked as in :func:`register`;
    the template may be at any scale, the similarity fit takes it to the scan's); the result comes back
    in those units, the stage reports in mm."""
    X0, lm, idx = _check_inputs(template, faces, landmarks, landmark_index, None)
    k = _in_mm(units, "scan landmarks", lm)
    if k != 1.0:
        lm, scan_verts = lm * k, np.asarray(scan_verts, np.float64) * k
        contours = [(path, np.asarray(poly, np.float64) * k) for path, poly in contours]
    V = len(X0)
    tv = np.ones(V, bool) if template_valid is None else np.asarray(template_valid, bool)
    target = _icp.make_target(scan_verts, scan_faces, scan_valid, normals=scan_normals, confidence=scan_confidence)
    s, R, t = (np.asarray(a, np.float64) for a in _rigid.umeyama(X0[idx], lm))
    X1 = s * X0 @ R.T + t
    L = _lap.row_normalized_laplacian(X1, faces)
    sels, pts = [], []
    for path, polyline in contours:
        poly = np.asarray(polyline, np.float64)
        length = np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()
        n = max(2, int(np.ceil(length / contour_spacing_mm)) + 1)
        sels.append(_lap.vertex_path_selection(X1, path, n))
        pts.append(_lap.resample_polyline(poly, n))
    sel = sp.vstack(sels).tocsr() if sels else None
    d = _lap.prepare(X1, faces, handles=idx, handle_weight=100.0, contours=sel, contour_weight=100.0,
                     laplacian_weight=1.0, laplacian=L)
    first = StageReport(1, "landmark_fit", "similarity on landmarks", solves=0, scale=float(s),
                        **_distance_report(X1, target, tv))
    X2 = _lap.apply_host(d, X1, handle_targets=lm, contour_targets=None if sel is None else np.concatenate(pts))
    X2, kept, unrestricted = _no_farther(X1, X2, target, tv, first, stage2_no_farther)
    stages = [first, StageReport(2, "laplacian", "landmarks + contours + Laplacian", solves=1, kept=kept,
                                 **_distance_report(X2, target, tv, unrestricted))]
    stage_verts = [X1, X2]
    X = _dense_stages(X2, faces, L, target, lm, idx, tv, schedule, stages, stage_verts, progress, unrestricted)
    return _scaled(Registration(X, stages, stage_verts), k)


def register_subject(neutral, faces, scans, landmarks, landmark_index, basis=None, *, template_valid=None,
                     schedule: Schedule = DEFAULT_SCHEDULE, units: str = "mm", progress: bool = True
                     ) -> list[Registration]:
    """Register every expression scan of a subject starting from its registered ``neutral`` (V, 3).

    scans: a list of ``(verts, faces, valid or None)``; landmarks: a list of (L, 3) per scan; units as in
    :func:`register`. The neutral's Laplacian is built once and shared."""
    if len(scans) != len(landmarks):
        raise ValueError(f"got {len(scans)} scans but {len(landmarks)} landmark sets")
    L = _lap.row_normalized_laplacian(np.asarray(neutral, np.float64), faces)     # scale-free: any units
    out = []
    for (sv, sf_, valid), lm in tqdm(list(zip(scans, landmarks)), desc="expressions", disable=not progress):
        out.append(register(neutral, faces, sv, sf_, lm, landmark_index, basis, template_valid=template_valid,
                            scan_valid=valid, schedule=schedule, laplacian=L, units=units))
    return out
