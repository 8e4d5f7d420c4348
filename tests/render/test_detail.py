"""Skin mesostructure: tangent frames, normal and displacement maps, height-to-normal conversion, pores,
and the renderer's use of them (a normal-mapped flat patch renders like the patch really tilted)."""

import numpy as np
import pytest

from facejax.geometry.mesh import vertex_normals
from facejax.render import camera, detail, lighting, skin

N = 21
_xs = np.linspace(-50.0, 50.0, N)
_X, _Y = np.meshgrid(_xs, _xs)
PLANE = np.stack([_X.ravel(), _Y.ravel(), np.zeros(N * N)], 1)           # 100 x 100 mm, normal +z
UV = np.stack([(_X.ravel() + 50.0) / 100.0, (_Y.ravel() + 50.0) / 100.0], 1)
FACES = np.array([f for i in range(N - 1) for j in range(N - 1)
                  for f in ([i * N + j, i * N + j + 1, (i + 1) * N + j + 1], [i * N + j, (i + 1) * N + j + 1, (i + 1) * N + j])])
INTERIOR = (np.abs(PLANE[:, 0]) < 40) & (np.abs(PLANE[:, 1]) < 40)
TH = np.deg2rad(25.0)
CAM = camera.camera(48, 48, eye=(0.0, 0.0, 2000.0), target=(0.0, 0.0, 0.0), fov_deg=2.0)


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    return {"y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]])}[axis]


def _constant_map(normal, size=8):
    return np.broadcast_to(detail.encode_normals(np.asarray(normal, np.float64)), (size, size, 3)).copy()


def test_tangent_follows_increasing_u_for_any_uv_layout():
    """For uv = M (x, y) + c on the plane, dp/du is the first column of M^-1: s must point along it."""
    a = np.deg2rad(30.0)
    M = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.diag([0.01, 0.02])
    uv = PLANE[:, :2] @ M.T + 0.5
    s, t, n = detail.tangent_frames(PLANE, FACES, uv)
    dpdu = np.linalg.inv(M)[:, 0]
    want = np.array([*dpdu, 0.0]) / np.linalg.norm(dpdu)
    np.testing.assert_allclose(s, np.broadcast_to(want, s.shape), atol=1e-9)
    np.testing.assert_allclose(n, np.broadcast_to([0.0, 0.0, 1.0], n.shape), atol=1e-9)
    np.testing.assert_allclose(t, np.cross(n, s), atol=1e-12)


def test_flat_map_keeps_normals_and_a_constant_map_tilts_them_in_the_tangent_frame():
    flat = detail.perturbed_normals(PLANE, FACES, UV, _constant_map([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(flat, np.asarray(vertex_normals(PLANE, FACES)), atol=1e-9)
    tilted = detail.perturbed_normals(PLANE, FACES, UV, _constant_map([np.sin(TH), 0.0, np.cos(TH)]))
    np.testing.assert_allclose(tilted, np.broadcast_to([np.sin(TH), 0.0, np.cos(TH)], tilted.shape), atol=1e-9)


def test_displacement_of_a_ramp_is_the_ramp():
    """Bilinear sampling reproduces a linear height field exactly away from the clamped border texels."""
    size = 64
    u = (np.arange(size) + 0.5) / size
    ramp = np.broadcast_to(3.0 * u[None, :], (size, size))           # h = 3 u mm, u along columns
    out = detail.displace(PLANE, FACES, UV, ramp, scale=2.0)
    inner = (UV[:, 0] > 1 / size) & (UV[:, 0] < 1 - 1 / size)
    np.testing.assert_allclose(out[inner, 2], 6.0 * UV[inner, 0], atol=1e-9)
    np.testing.assert_allclose(out[:, :2], PLANE[:, :2])


def test_normals_from_height_agree_with_the_displaced_geometry():
    """Two independent routes to the same normals: finite differences of the height texture
    (normal_map_from_height) and the vertex normals of the mesh displaced by that height."""
    size = 256
    c = (np.arange(size) + 0.5) / size
    U, Vv = np.meshgrid(c, c[::-1])                                  # row 0 is v = 1
    bump = 6.0 * np.exp(-((U - 0.5) ** 2 + (Vv - 0.45) ** 2) / (2 * 0.15 ** 2))   # mm
    nm = detail.normal_map_from_height(bump, texel_mm=(100.0 / size, 100.0 / size))
    shaded = detail.perturbed_normals(PLANE, FACES, UV, nm)
    moved = detail.displace(PLANE, FACES, UV, bump)
    geometric = np.asarray(vertex_normals(moved, FACES), np.float64)
    angle = np.degrees(np.arccos(np.clip(np.sum(shaded * geometric, 1), -1, 1)))[INTERIOR]
    tilt = np.degrees(np.arccos(geometric[INTERIOR, 2]))
    assert tilt.max() > 10.0                                          # the bump really tilts the surface
    assert angle.max() < 1.5 and angle.mean() < 0.5, (angle.max(), angle.mean())


@pytest.mark.parametrize("axis", ["u", "v"])
@pytest.mark.parametrize("specular", [0.0, 1.0])
def test_a_normal_mapped_flat_patch_renders_like_the_tilted_patch(axis, specular):
    """Constant normal map = the geometry rotated to that normal: the same radiance in both layers
    (a distant camera and a directional light, so the whole patch sees one configuration)."""
    normal, R = (([np.sin(TH), 0.0, np.cos(TH)], _rot("y", TH)) if axis == "u"
                 else ([0.0, np.sin(TH), np.cos(TH)], _rot("x", -TH)))
    kw = dict(uv=UV, albedo=0.5, specular=specular, roughness=0.2, spp=16, diffusion=False,
              irradiance_samples=8, check_visible=False,
              lights=[lighting.directional((-0.5, -0.5, -1.0), 1.0)])
    mapped = skin.render(PLANE, FACES, CAM, normal_map=_constant_map(normal), **kw)
    tilted = skin.render(PLANE @ R.T, FACES, CAM, **kw)
    flat = skin.render(PLANE, FACES, CAM, **kw)
    centre = slice(18, 30)
    a, b, c = (r.linear[centre, centre].mean() for r in (mapped, tilted, flat))
    assert abs(b - c) > 0.005                                         # the tilt changes the shading ...
    assert abs(a - b) < 0.005 * b, (a, b, c)                          # ... and the map reproduces it


def test_normal_map_orientation_in_the_specular_layer_matches_the_vertices():
    """A map tilted only in its top half (v > 0.5): Mitsuba's per-pixel specular lights the top of
    the image, and the per-vertex normals are tilted at the top vertices."""
    nm = _constant_map([0.0, 0.0, 1.0], 16)
    nt = np.array([np.sin(TH), 0.0, np.cos(TH)])
    nm[:8] = detail.encode_normals(nt)
    to_light = 2 * nt * nt[2] - np.array([0.0, 0.0, 1.0])                # mirror of the view about nt
    r = skin.render(PLANE, FACES, CAM, uv=UV, normal_map=nm, albedo=0.0, specular=1.0, roughness=0.05,
                    lights=[lighting.directional(-to_light, 1.0)], spp=16, diffusion=False,
                    irradiance_samples=8, check_visible=False)
    assert r.linear[4:20].mean() > 0.3 and r.linear[28:44].mean() < 0.01
    pn = detail.perturbed_normals(PLANE, FACES, UV, nm)
    np.testing.assert_allclose(pn[PLANE[:, 1] > 10].mean(0), nt, atol=1e-6)
    np.testing.assert_allclose(pn[PLANE[:, 1] < -10].mean(0), [0.0, 0.0, 1.0], atol=1e-6)


def test_pore_height_map_is_deterministic_zero_mean_and_pitted():
    kw = dict(domain_mm=(40.0, 40.0), pores_per_cm2=50.0, pore_radius_mm=0.2, pore_depth_mm=0.05)
    h = detail.pore_height_map(512, seed=3, **kw)
    assert h.shape == (512, 512) and abs(h.mean()) < 1e-12
    np.testing.assert_array_equal(h, detail.pore_height_map(512, seed=3, **kw))
    assert not np.array_equal(h, detail.pore_height_map(512, seed=4, **kw))
    # pits, not bumps: the deepest points go well below the noise, nothing rises as far
    assert h.min() < -0.03 and abs(h.min()) > 1.5 * h.max()
    # without the noise the pits are separate: about 50 / cm^2 * 16 cm^2 = 800 of them (Poisson)
    from scipy import ndimage
    pits = detail.pore_height_map(512, seed=3, **kw, roughness_mm=0.0)
    count = ndimage.label(pits < pits.mean() - 0.01)[1]
    assert 680 < count < 900, count
    noise = detail.pore_height_map(512, seed=3, domain_mm=(40.0, 40.0), pores_per_cm2=0.0, roughness_mm=0.01)
    assert noise.std() == pytest.approx(0.01, rel=1e-6)


def test_bad_detail_inputs_raise():
    with pytest.raises(ValueError, match="uv"):
        detail.displace(PLANE, FACES, None, np.zeros((4, 4)))
    with pytest.raises(ValueError, match="height_map"):
        detail.displace(PLANE, FACES, UV, np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="normal_map"):
        detail.perturbed_normals(PLANE, FACES, UV, np.zeros((4, 4)))
    with pytest.raises(ValueError, match="into the surface"):
        detail.perturbed_normals(PLANE, FACES, UV, _constant_map([0.0, 0.0, -1.0]))
    with pytest.raises(ValueError, match="texel_mm"):
        detail.normal_map_from_height(np.zeros((4, 4)), texel_mm=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        skin.render(PLANE, FACES, CAM, uv=UV, albedo=0.5, lights=[lighting.directional((0, 0, -1), 1.0)],
                    normal_map=np.full((4, 4, 3), 2.0), check_visible=False)
    with pytest.raises(ValueError, match="uv"):
        skin.render(PLANE, FACES, CAM, albedo=0.5, lights=[lighting.directional((0, 0, -1), 1.0)],
                    displacement=np.zeros((4, 4)), check_visible=False)
