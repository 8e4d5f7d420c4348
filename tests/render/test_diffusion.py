"""Tests for facejax.render.diffusion: surface heat-kernel subsurface scattering (d'Eon et al. 2007).

References are independent of the module: analytic Gaussians (moments, kernel, erf step edge),
sphere eigenfunctions (spherical harmonics decay as exp(-l(l+1) t / R²)), the profile table of
d'Eon et al. 2007, and mass-weighted sums computed here from libigl's mass matrix.
"""

import time

import igl
import jax
import numpy as np
import pytest
import trimesh
from scipy.special import erf

from facejax.data import synthfaces as sf
from facejax.render import diffusion as d

SPEC_VARIANCES = [0.0064, 0.0484, 0.187, 0.567, 1.99, 7.41]


def _plane(h: float, half: float):
    """Regular right-triangle grid on [-half, half]², spacing h mm, in the z = 0 plane."""
    n = int(round(2 * half / h)) + 1
    x = np.linspace(-half, half, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    v = np.c_[X.ravel(), Y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, e = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.r_[np.c_[a, b, c], np.c_[a, c, e]].astype(np.int32)


def _single(var: float) -> d.DiffusionProfile:
    return d.DiffusionProfile(np.array([var]), np.ones((1, 3)))


def _mass(v, f):
    return igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()[:, None]


def _impulse(v, mass):
    """Unit-energy impulse at the vertex nearest the origin: E = δ / M_cc."""
    c = int(np.argmin(np.linalg.norm(v, axis=1)))
    e = np.zeros((len(v), 3))
    e[c] = 1.0 / mass[c]
    return e


@pytest.fixture(scope="module")
def face5k():
    top = sf.topology.grid_for(5000)
    ident = sf.sample_identity(jax.random.PRNGKey(0))
    v = np.asarray(sf.face(ident, top.uv), np.float64)
    albedo = np.clip(np.asarray(sf.albedo(ident, top.uv), np.float64), 0.0, 1.0)
    return v, np.asarray(top.faces), albedo


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=5, radius=10.0)   # 10242 vertices, edges ~0.38 mm
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32)


def test_profile_table_matches_spec():
    var, w = d.DEON_SKIN_PROFILE
    np.testing.assert_allclose(var, SPEC_VARIANCES)
    assert w.shape == (6, 3)
    np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-12)   # energy conserving per channel
    np.testing.assert_allclose(w[:, 0], [0.233, 0.100, 0.118, 0.113, 0.358, 0.078])
    np.testing.assert_allclose(w[4], [0.358, 0.004, 0.000])


def test_energy_conserved_on_face_with_shadow_edge(face5k):
    v, f, albedo = face5k
    p = d.prepare(v, f)
    m = _mass(v, f)
    e = np.where(v[:, :1] > 5.0, 1.0, 0.02) * np.array([[1.0, 0.9, 0.8]])   # sharp shadow edge
    a = np.full_like(e, 0.55)
    out = d.apply(p, e, a)
    # constant albedo: exact (columns of C sum to zero); 1e-10 leaves room for solver round-off
    np.testing.assert_allclose((m * out).sum(0), (m * e * a).sum(0), rtol=1e-10)
    # spatially varying albedo, mix 0.5: the "within 1%"
    out = d.apply(p, e, albedo)
    np.testing.assert_allclose((m * out).sum(0), (m * e * albedo).sum(0), rtol=1e-2)
    # mix 1 (all albedo before scattering): exact for any albedo
    out = d.apply(p, e, albedo, mix=1.0)
    np.testing.assert_allclose((m * out).sum(0), (m * e * albedo).sum(0), rtol=1e-10)
    # and the blur really moved energy across the edge (the sums above are not those of an identity);
    # at ~4.4 mm edges only Gaussians 5-6 act, which carry 44% of red and <1% of green/blue
    assert np.abs(out - e * albedo)[:, 0].max() > 0.02


def test_energy_conserved_on_sphere(sphere):
    v, f = sphere
    rng = np.random.default_rng(0)
    e = rng.uniform(0.0, 3.0, (len(v), 3)) * (v[:, 2:] > 2.0)   # noise in a cap, dark elsewhere
    out = d.diffuse(v, f, e, np.full_like(e, 0.3))
    m = _mass(v, f)
    np.testing.assert_allclose((m * out).sum(0), 0.3 * (m * e).sum(0), rtol=1e-10)
    cap = v[:, 2] > 5.0
    assert out[cap, 0].std() < 0.5 * (0.3 * e[cap, 0]).std()   # red's noise is smoothed


def test_constant_irradiance_stays_constant(face5k, sphere):
    for v, f in (face5k[:2], sphere):
        e = np.full((len(v), 3), 2.5)
        out = d.diffuse(v, f, e, np.full_like(e, 0.64))
        np.testing.assert_allclose(out, 2.5 * 0.64, rtol=1e-10)


def test_single_gaussian_second_moment_is_2v_on_plane():
    # t = v/2 mapping: a 2-D Gaussian of variance v per axis has E|r|² = 2v
    v, f = _plane(0.1, 6.0)
    var = 1.0
    p = d.prepare(v, f, _single(var))
    m = _mass(v, f)
    out = d.apply(p, _impulse(v, m))
    r2 = (v[:, :2] ** 2).sum(1, keepdims=True)
    np.testing.assert_allclose((m * out).sum(0), 1.0, rtol=1e-10)
    np.testing.assert_allclose((m * out * r2).sum(0), 2 * var, rtol=0.02)   # boundary at 6 sigma


def test_kernel_shape_approaches_gaussian_with_substeps():
    v, f = _plane(0.1, 6.0)
    var = 1.0
    m = _mass(v, f)
    r2 = (v[:, :2] ** 2).sum(1)
    g = np.exp(-r2 / (2 * var)) / (2 * np.pi * var)
    ref_edge = 0.5 * (1 + erf(v[:, 0] / np.sqrt(2 * var)))
    step = np.repeat(np.where(v[:, :1] > 0, 1.0, np.where(v[:, :1] < 0, 0.0, 0.5)), 3, axis=1)
    inner = np.abs(v[:, 1]) < 3.0   # away from the plane's y boundary
    l1, edge = {}, {}
    for n in (1, 4, 16):
        p = d.prepare(v, f, _single(var), substeps=n)
        l1[n] = float((m[:, 0] * np.abs(d.apply(p, _impulse(v, m))[:, 0] - g)).sum())
        edge[n] = float(np.abs(d.apply(p, step)[inner, 0] - ref_edge[inner]).max())
    # measured: L1 0.42 / 0.14 / 0.04; shadow edge vs erf 0.062 / 0.017 / 0.004
    assert l1[1] > l1[4] > l1[16]
    assert l1[4] < 0.2 and l1[16] < 0.06
    assert edge[4] < 0.025 and edge[16] < 0.008


def test_red_scatters_further_than_green_than_blue():
    v, f = _plane(0.25, 14.0)   # +-14 mm: ~5 sigma of the widest (red) Gaussian
    m = _mass(v, f)
    out = d.diffuse(v, f, _impulse(v, m))
    r2 = (v[:, :2] ** 2).sum(1, keepdims=True)
    spread = (m * out * r2).sum(0)
    var, w = np.array(SPEC_VARIANCES), d.DEON_SKIN_PROFILE.weights
    expected = 2 * (var[:, None] * w).sum(0)   # R 2.77, G 0.136, B 0.050 mm²
    assert spread[0] > spread[1] > spread[2]
    np.testing.assert_allclose(spread, expected, rtol=0.05)


def test_sphere_harmonic_decays_like_the_heat_kernel(sphere):
    # on a sphere of radius R, Y_l is an eigenfunction: Blur_v(Y_l) = exp(-l(l+1) (v/2) / R²) Y_l
    v, f = sphere
    R, var = 10.0, 7.41
    y2 = v[:, 0] * v[:, 1] / R**2   # degree-2 harmonic, |y2| <= 0.5
    e = np.repeat((1.0 + y2)[:, None], 3, axis=1)
    out = d.diffuse(v, f, e, profile=_single(var), substeps=16)
    ratio = (out[:, 0] - 1.0) @ y2 / (y2 @ y2)
    expected = np.exp(-6 * (var / 2) / R**2)   # 0.801
    # 1 - ratio within 5%: covers 16 implicit steps (+0.6%) and the mesh's eigenvalue error
    np.testing.assert_allclose(1 - ratio, 1 - expected, rtol=0.05)


def test_sub_resolution_gaussians_act_as_identity(face5k):
    v, f, albedo = face5k
    p = d.prepare(v, f)
    # mean edge ~4.4 mm: sigma = sqrt(v) below 0.25 * 4.4 mm for Gaussians 1-4
    assert [s is None for s in p.steps] == [True, True, True, True, False, False]
    tiny = d.DiffusionProfile(np.array([0.0064, 0.0484]), np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]))
    e = np.where(v[:, :1] > 0.0, 1.0, 0.0) * np.ones((1, 3))
    np.testing.assert_allclose(d.diffuse(v, f, e, albedo, profile=tiny), e * albedo, rtol=1e-14)  # sqrt(A)²
    # with identity_below=0 they blur
    assert not np.allclose(d.diffuse(v, f, e, albedo, profile=tiny, identity_below=0.0), e * albedo)


def test_scale_multiplies_variances():
    v, f = _plane(0.2, 10.0)
    m = _mass(v, f)
    r2 = (v[:, :2] ** 2).sum(1, keepdims=True)
    out = d.diffuse(v, f, _impulse(v, m), profile=_single(0.5), scale=3.0)
    np.testing.assert_allclose((m * out * r2).sum(0), 2 * 1.5, rtol=0.02)


def test_bad_input_raises(face5k):
    v, f, albedo = face5k
    p = d.prepare(v, f)
    e = np.ones((len(v), 3))
    bad_e = e.copy()
    bad_e[3, 1] = np.nan
    with pytest.raises(ValueError, match="shape"):
        d.apply(p, e[:-1])
    with pytest.raises(ValueError, match="shape"):
        d.apply(p, e[:, :2])
    with pytest.raises(ValueError, match="non-finite"):
        d.apply(p, bad_e)
    with pytest.raises(ValueError, match="irradiance must lie"):
        d.apply(p, -e)
    with pytest.raises(ValueError, match="albedo must lie"):
        d.apply(p, e, albedo + 1.0)
    with pytest.raises(ValueError, match="albedo must lie"):
        d.apply(p, e, albedo - 1.0)
    with pytest.raises(ValueError, match="shape"):
        d.apply(p, e, albedo[:10])
    with pytest.raises(ValueError, match="mix"):
        d.apply(p, e, albedo, mix=1.5)
    with pytest.raises(ValueError, match="SkinDiffusion"):
        d.apply((p.mass,), e)
    # degenerate meshes
    v_nan = v.copy()
    v_nan[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        d.prepare(v_nan, f)
    f_rep = f.copy()
    f_rep[0, 1] = f_rep[0, 0]
    with pytest.raises(ValueError, match="repeats"):
        d.prepare(v, f_rep)
    v_flat = v.copy()
    v_flat[f[0, 2]] = 0.5 * (v[f[0, 0]] + v[f[0, 1]])   # collinear corners: zero-area face
    with pytest.raises(ValueError):
        d.prepare(v_flat, f)
    with pytest.raises(ValueError, match="not used"):
        d.prepare(np.r_[v, [[0.0, 0.0, 0.0]]], f)
    with pytest.raises(ValueError, match="index"):
        d.prepare(v, np.r_[f, [[0, 1, len(v)]]])
    # bad parameters
    with pytest.raises(ValueError, match="substeps"):
        d.prepare(v, f, substeps=0)
    with pytest.raises(ValueError, match="scale"):
        d.prepare(v, f, scale=-1.0)
    with pytest.raises(ValueError, match="increasing"):
        d.prepare(v, f, d.DiffusionProfile(np.array([1.0, 0.5]), np.ones((2, 3))))
    with pytest.raises(ValueError, match="weights"):
        d.prepare(v, f, d.DiffusionProfile(np.array([1.0]), np.ones((1, 2))))


@pytest.mark.slow
def test_face_50k_energy_and_timing():
    top = sf.topology.grid_for(50000)
    v = np.asarray(sf.face(sf.sample_identity(jax.random.PRNGKey(0)), top.uv), np.float64)
    f = np.asarray(top.faces)
    t0 = time.perf_counter()
    p = d.prepare(v, f)
    t1 = time.perf_counter()
    e = np.where(v[:, :1] > 5.0, 1.0, 0.02) * np.ones((1, 3))
    out = d.apply(p, e, np.full_like(e, 0.5))
    t2 = time.perf_counter()
    print(f"50k prepare {t1 - t0:.2f} s, apply {t2 - t1:.3f} s")
    m = _mass(v, f)
    np.testing.assert_allclose((m * out).sum(0), 0.5 * (m * e).sum(0), rtol=1e-10)
