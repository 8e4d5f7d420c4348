"""Two-layer skin rendering: energy sanity, analytic irradiance, outputs, determinism, bad input."""

import json

import numpy as np
import pytest
import trimesh

from facejax.geometry.mesh import vertex_normals
from facejax.render import camera, skin

R_MM = 60.0
SPHERE = trimesh.creation.icosphere(subdivisions=4, radius=R_MM)
V, F = np.asarray(SPHERE.vertices, np.float64), np.asarray(SPHERE.faces, np.int64)
WHITE_ENV = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
CAM = camera.camera(64, 64, eye=(0.0, 0.0, 700.0), target=(0.0, 0.0, 0.0), fov_deg=15.0)


def test_white_lambertian_sphere_under_uniform_light_renders_to_one():
    """Zero specular and zero diffusion: Lambertian, so radiance = albedo * E / pi = 1 (within 2%)."""
    r = skin.render(V, F, CAM, albedo=1.0, specular=0.0, envmap=WHITE_ENV, spp=16, diffusion=False,
                    irradiance_samples=256)
    inside = r.mask > 0.999
    assert inside.sum() > 500
    assert abs(r.linear[inside].mean() - 1.0) < 0.02
    assert np.percentile(np.abs(r.linear[inside] - 1.0), 95) < 0.05
    np.testing.assert_allclose(r.irradiance.mean(0), np.pi, rtol=0.01)


def test_point_light_irradiance_matches_inverse_square_law():
    light = np.array([0.0, 0.0, 400.0])
    E = skin.irradiance(V, F, lights=[{"type": "point", "position": light.tolist(),
                                       "intensity": {"type": "rgb", "value": [1e5, 1e5, 1e5]}}], samples=8)
    n = np.asarray(vertex_normals(V, F), np.float64)       # the renderer shades with the mesh's normals
    to_light = light - V
    d = np.linalg.norm(to_light, axis=1)
    expected = 1e5 * np.maximum(np.sum(n * to_light, 1) / d, 0.0) / d ** 2
    lit = expected > 0.05 * expected.max()
    np.testing.assert_allclose(E[lit, 0], expected[lit], rtol=0.03)
    assert np.all(E[V[:, 2] < -5.0] == 0.0)                     # the far side is in shadow


def test_occluder_casts_a_shadow():
    light = {"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": {"type": "rgb", "value": [1.0] * 3}}
    from facejax.render import _mitsuba
    mi = _mitsuba.mi()
    E_open = skin.irradiance(V, F, lights=[light], samples=4)
    front = V[:, 2] > 0.5 * R_MM
    np.testing.assert_allclose(E_open[front, 0], np.asarray(vertex_normals(V, F))[front, 2], rtol=1e-3)  # cos
    # a 40 x 40 mm card 100 mm in front of the sphere shadows the vertices right behind it
    card = {"card": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0.0, 0.0, 160.0])
                     .scale([20.0, 20.0, 1.0])}}
    E = skin.irradiance(V, F, lights=[light], samples=4, occluders=card)
    behind = front & (np.abs(V[:, 0]) < 15) & (np.abs(V[:, 1]) < 15)
    beside = front & ((np.abs(V[:, 0]) > 25) | (np.abs(V[:, 1]) > 25))
    assert behind.sum() > 10 and np.all(E[behind] == 0.0)
    np.testing.assert_allclose(E[beside], E_open[beside])


def test_outputs_and_determinism():
    kw = dict(albedo=np.full((len(V), 3), 0.5), specular=0.3, envmap=WHITE_ENV, spp=1, irradiance_samples=4,
              diffusion=False)
    a = skin.render(V, F, CAM, seed=3, uv=np.zeros((len(V), 2)) + 0.25, **kw)
    b = skin.render(V, F, CAM, seed=3, uv=np.zeros((len(V), 2)) + 0.25, **kw)
    c = skin.render(V, F, CAM, seed=4, uv=np.zeros((len(V), 2)) + 0.25, **kw)
    assert np.array_equal(a.linear, b.linear) and not np.array_equal(a.linear, c.linear)
    assert a.linear.shape == a.srgb.shape == a.normals.shape == a.position.shape == (64, 64, 3)
    assert a.mask.shape == a.depth.shape == (64, 64) and a.uv.shape == (64, 64, 2)
    assert 0.0 <= a.mask.min() and a.mask.max() <= 1.0 and 0.0 <= a.srgb.min() and a.srgb.max() <= 1.0
    centre = (32, 32)
    assert a.mask[centre] == 1.0
    assert abs(a.depth[centre] - (700.0 - R_MM)) < 1.0              # ray distance to the sphere's front
    np.testing.assert_allclose(a.normals[centre], [0, 0, 1], atol=0.05)
    np.testing.assert_allclose(a.position[centre], [0, 0, R_MM], atol=1.0)
    np.testing.assert_allclose(a.uv[centre], [0.25, 0.25], atol=1e-4)
    assert a.mask[0, 0] == 0.0 and a.depth[0, 0] == 0.0


def test_specular_layer_adds_a_highlight_and_fresnel_stays_small():
    light = [{"type": "point", "position": [0.0, 0.0, 700.0], "intensity": {"type": "rgb", "value": [3e5] * 3}}]
    kw = dict(albedo=0.4, lights=light, spp=16, irradiance_samples=4, diffusion=False)
    dull = skin.render(V, F, CAM, specular=0.0, **kw)
    shiny = skin.render(V, F, CAM, specular=1.0, **kw)
    gain = shiny.linear[30:34, 30:34].mean() / dull.linear[30:34, 30:34].mean()
    assert gain > 1.1                                         # a highlight where light, normal and eye align
    edge = (dull.mask > 0.999) & (np.hypot(*np.mgrid[-32:32, -32:32] + 0.5) < 8)
    assert shiny.linear[edge].mean() >= 0.9 * dull.linear[edge].mean()
    assert skin.fresnel_schlick(1.0) == pytest.approx(skin.F0) and skin.fresnel_schlick(0.0) == pytest.approx(1.0)


@pytest.mark.parametrize("change, message", [
    (dict(verts=np.full_like(V, np.nan)), "finite|NaN|non-finite"),
    (dict(albedo=np.ones((3, 3))), "albedo"),
    (dict(albedo=1.5), "albedo"),
    (dict(cam=camera.camera(64, 64, eye=(0.0, 0.0, 700.0), target=(0.0, 0.0, 1400.0))), "looks away"),
    (dict(envmap=None), "nothing lights"),
    (dict(roughness=0.0), "roughness"),
    (dict(roughness=np.full(5, 0.3)), "roughness"),
    (dict(uv=np.zeros((3, 2))), "uv"),
])
def test_bad_input_raises(change, message):
    kw = dict(verts=V, faces=F, cam=CAM, albedo=0.5, envmap=WHITE_ENV, spp=1, irradiance_samples=2, diffusion=False)
    kw.update(change)
    with pytest.raises(ValueError, match=message):
        skin.render(**kw)


# covered fast: the render tests here and in test_diffusion.py; the benchmark harness by test_benchmarks.py
@pytest.mark.slow
def test_skin_render_benchmark_quick(tmp_path):
    from benchmarks import skin_render

    path = skin_render.main(["--quick", "--spp", "4", "--out", str(tmp_path)])
    row = json.loads(path.read_text())["rows"][0]
    assert row["skin_pixels"] > 1000 and set(row["passes_s"]) == {"irradiance", "diffusion", "camera", "mask_labels_aovs"}


def test_extra_shapes_hide_and_shadow_the_skin():
    from facejax.render import _mitsuba
    mi = _mitsuba.mi()
    card = {"card": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0.0, 0.0, 200.0])
                     .scale([10.0, 10.0, 1.0]),
                     "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.9, 0.1, 0.1]}}}}
    sun = {"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": {"type": "rgb", "value": [2.0] * 3}}
    kw = dict(albedo=0.5, specular=0.0, envmap=WHITE_ENV, lights=[sun], spp=4, irradiance_samples=64, diffusion=False)
    plain = skin.render(V, F, CAM, **kw)
    carded = skin.render(V, F, CAM, extras=card, **kw)
    assert plain.mask[32, 32] == 1.0 and carded.mask[32, 32] == 0.0          # the card hides the skin
    assert carded.linear[32, 32, 0] > 3 * carded.linear[32, 32, 2]           # and is seen, red
    assert abs(carded.depth[32, 32] - 500.0) < 1.0                           # first surface: the card
    assert carded.mask[5:10, 32].max() == 0.0 or carded.mask.sum() > 0.8 * plain.mask.sum()
    behind = (V[:, 2] > 0.9 * R_MM) & (np.hypot(V[:, 0], V[:, 1]) < 5.0)
    # in the card's shadow the sun's 2 (times cos ~ 1) is missing
    assert carded.irradiance[behind, 0].mean() < plain.irradiance[behind, 0].mean() - 1.5
    with pytest.raises(ValueError, match="extra"):
        skin.render(V, F, CAM, extras={"skin": {"type": "sphere"}}, **kw)


def test_labels_and_landmarks():
    from facejax.render import _mitsuba
    mi = _mitsuba.mi()
    halves = np.where(V[:, 0] > 0, skin.LABEL_NAMES.index("brows"), skin.LABEL_NAMES.index("skin"))
    under = np.array([0.0, -R_MM * np.sin(0.73), R_MM * np.cos(0.73)])   # on the sphere ...
    card_centre = [0.0, under[1] * 500.0 / (700.0 - under[2]), 200.0]     # ... right behind the card's centre
    card = {"card": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate(card_centre)
                     .scale([8.0, 8.0, 1.0]), "bsdf": {"type": "diffuse"}}}
    points = np.array([[0.0, 0.0, R_MM], [0.0, 0.0, -R_MM], under, [500.0, 0.0, 0.0]])
    r = skin.render(V, F, CAM, albedo=0.5, envmap=WHITE_ENV, spp=1, irradiance_samples=2, diffusion=False,
                    extras=card, extra_labels={"card": "clothing"}, skin_labels=halves, landmarks=points)
    names = np.asarray(skin.LABEL_NAMES)
    assert names[r.labels[32, 40]] == "brows" and names[r.labels[32, 24]] == "skin"      # +x is image-right
    assert names[r.labels[0, 0]] == "background"
    px, _, _ = camera.project(points, CAM)
    np.testing.assert_allclose(r.landmarks, np.asarray(px))
    card_px = np.asarray(camera.project(np.array([card_centre]), CAM)[0])[0].astype(int)
    assert names[r.labels[card_px[1], card_px[0]]] == "clothing"
    assert r.landmarks_visible.tolist() == [True, False, False, False]   # front; behind the sphere; under the card; outside
    assert set(np.unique(r.labels)) <= set(range(len(names)))
    with pytest.raises(ValueError, match="extra_labels"):
        skin.render(V, F, CAM, albedo=0.5, envmap=WHITE_ENV, spp=1, extras=card, extra_labels={"card": "hat"})
    with pytest.raises(ValueError, match="skin_labels"):
        skin.render(V, F, CAM, albedo=0.5, envmap=WHITE_ENV, spp=1, skin_labels=np.full(len(V), 9))


def test_albedo_texture_is_sampled_at_the_vertex_uvs():
    # the lookup itself (geometry.texture.sample_texture) is tested in tests/geometry/test_texture.py
    uv_sphere = np.stack([(V[:, 0] / R_MM + 1) / 2, np.full(len(V), 0.5)], 1)
    colours = np.zeros((2, 2, 3))
    colours[:, 0] = [0.8, 0.1, 0.1]
    colours[:, 1] = [0.1, 0.1, 0.8]
    r = skin.render(V, F, CAM, albedo=colours, uv=uv_sphere, envmap=WHITE_ENV, spp=4, irradiance_samples=8,
                    diffusion=False, specular=0.0)
    assert r.linear[32, 20, 0] > 2 * r.linear[32, 20, 2] and r.linear[32, 44, 2] > 2 * r.linear[32, 44, 0]
    with pytest.raises(ValueError, match="needs the mesh's uv"):
        skin.render(V, F, CAM, albedo=colours, envmap=WHITE_ENV, spp=1)
    with pytest.raises(ValueError, match="texture"):
        skin.render(V, F, CAM, albedo=np.zeros((4, 0, 3)), uv=uv_sphere, envmap=WHITE_ENV, spp=1)


def test_roughness_map_sharpens_the_highlight_where_smooth():
    light = [{"type": "point", "position": [0.0, 0.0, 700.0], "intensity": {"type": "rgb", "value": [3e5] * 3}}]
    kw = dict(albedo=0.0, lights=light, spp=16, irradiance_samples=2, diffusion=False, specular=1.0)
    smooth, rough = (skin.render(V, F, CAM, roughness=m, **kw) for m in (0.15, 0.6))
    left = V[:, 0] < 0
    mixed = skin.render(V, F, CAM, roughness=np.where(left, 0.15, 0.6), **kw)
    peak = lambda r, cols: r.linear[30:34, cols].mean()
    assert peak(smooth, slice(30, 34)) > 2 * peak(rough, slice(30, 34))          # a sharper, higher peak
    # just left of the centre the map's smooth side matches the smooth render, right of it the rough one
    np.testing.assert_allclose(peak(mixed, slice(29, 31)), peak(smooth, slice(29, 31)), rtol=0.15)
    np.testing.assert_allclose(peak(mixed, slice(34, 36)), peak(rough, slice(34, 36)), rtol=0.15)
