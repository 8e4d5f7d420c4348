"""Environment maps and emitters of facejax.render.lighting, checked against Mitsuba 3 itself and against
closed-form irradiance (uniform sky, a disc light, a square area light)."""

import numpy as np
import pytest

from facejax.render import lighting as L
from facejax.render._mitsuba import mi

LUMA = np.array([0.212671, 0.715160, 0.072169])


@pytest.fixture(scope="module")
def m():
    return mi()


def _unit(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _mitsuba_eval(m, emitter_dict, dirs):
    """Radiance Mitsuba's emitter returns for light arriving from ``dirs (N, 3)``."""
    scene = m.load_dict({"type": "scene", "light": emitter_dict})
    si = m.SurfaceInteraction3f()
    si.wi = m.Vector3f(np.ascontiguousarray(-dirs.T, np.float32))   # wi points away from the emitter
    return np.array(scene.emitters()[0].eval(si)).T


def _mitsuba_irradiance(m, emitter_dict, point, normal, n=1 << 17, seed=0):
    """Monte Carlo irradiance at ``point`` with ``normal`` from Mitsuba's own emitter sampling."""
    scene = m.load_dict({"type": "scene", "light": emitter_dict})
    it = m.Interaction3f()
    it.p = m.Point3f(*[np.full(n, c, np.float32) for c in point])
    sample = m.Point2f(np.random.default_rng(seed).random((2, n)).astype(np.float32))
    ds, w = scene.emitters()[0].sample_direction(it, sample)
    cos = np.maximum(np.array(ds.d).T @ np.asarray(normal, np.float64), 0.0)
    return (np.array(w).T * cos[:, None]).mean(0), np.array(ds.d).T


# ------------------------------------------------------------------- the mapping agrees with Mitsuba

def test_single_bright_texels_light_up_where_pixel_to_direction_says(m):
    h, w = 12, 24
    texels = [(5, 3), (8, 17), (2, 23), (10, 0)]            # (row, col); col 23 and 0 test the wrap in u
    env = np.zeros((h, w, 3), np.float32)
    for k, (i, j) in enumerate(texels):
        env[i, j] = (10.0 + k, 20.0, 5.0 * (k + 1))
    emitter = L.envmap_emitter(env)
    for k, (i, j) in enumerate(texels):
        centre = L.pixel_to_direction(np.array([[j, i]], float), env.shape)
        neighbours = L.pixel_to_direction(np.array([[j + 1, i], [j - 1, i], [j, i + 1], [j, i - 1]], float), env.shape)
        halfway = L.pixel_to_direction(np.array([[j + 0.5, i], [j, i - 0.5]], float), env.shape)
        np.testing.assert_allclose(_mitsuba_eval(m, emitter, centre)[0], env[i, j], rtol=1e-4)
        np.testing.assert_allclose(_mitsuba_eval(m, emitter, neighbours), 0.0, atol=1e-4)
        # Bilinear reconstruction between texel centres: half the value half a texel away.
        np.testing.assert_allclose(_mitsuba_eval(m, emitter, halfway), 0.5 * env[i, j][None].repeat(2, 0), rtol=1e-3)
        np.testing.assert_allclose(L.direction_to_pixel(centre, env.shape) % [w, h], [[j, i]], atol=1e-9)


def test_lookup_matches_mitsuba_eval_everywhere(m):
    rng = np.random.default_rng(1)
    env = rng.random((16, 32, 3)).astype(np.float32) * 5
    dirs = _unit(rng, 2000)
    np.testing.assert_allclose(L.lookup(env, dirs), _mitsuba_eval(m, L.envmap_emitter(env), dirs), atol=5e-5)


def test_axes_conventions(m):
    """+y is the top row, +z (in front of the face) the centre column, +x (the subject's left) u = 1/4."""
    h, w = 9, 16
    px = L.direction_to_pixel(np.eye(3), (h, w))
    np.testing.assert_allclose(px[1, 1], 0.0)                        # +y -> row 0
    np.testing.assert_allclose(px[2], [w / 2 - 0.5, (h - 1) / 2])    # +z -> u = 1/2 on the horizon
    np.testing.assert_allclose(px[0], [w / 4 - 0.5, (h - 1) / 2])    # +x -> u = 1/4
    assert L.direction_from_angles(0, 0) @ [0, 0, 1] == pytest.approx(1)
    assert L.direction_from_angles(90, 0) @ [1, 0, 0] == pytest.approx(1)
    assert L.direction_from_angles(0, 90) @ [0, 1, 0] == pytest.approx(1)


def test_rotate_matches_mitsuba_to_world(m):
    rng = np.random.default_rng(2)
    env = rng.random((16, 32, 3)).astype(np.float32)
    dirs = _unit(rng, 500)
    for yaw in (45.0, -90.0, 123.75):                               # 4, -8 and 11 whole texels
        turned = _mitsuba_eval(m, L.envmap_emitter(env, to_world=m.ScalarTransform4f().rotate([0, 1, 0], yaw)), dirs)
        np.testing.assert_allclose(L.lookup(L.rotate(env, yaw), dirs), turned, atol=5e-5)
    # +90 carries what was in front (+z) to the subject's left (+x).
    spot = L.studio((32, 64), key=L.Softbox(0, 0, 20, 20, 5.0, "disc"), fill=None, rim=None, background=0)
    front, left = L.lookup(L.rotate(spot, 90), np.array([[0.0, 0, 1], [1.0, 0, 0]]))[:, 0]
    assert front == 0 and left == pytest.approx(5.0)


def test_rotate_by_a_fraction_of_a_texel_is_close_to_the_exact_rotation(m):
    # A smooth map, so linear resampling in u costs little.
    d = L.texel_directions((32, 64))
    env = (1.5 + d[..., :1] + 0.5 * d[..., 2:3] * np.array([1.0, 0.5, 0.2])).astype(np.float32)
    dirs = _unit(np.random.default_rng(3), 300)
    exact = _mitsuba_eval(m, L.envmap_emitter(env, to_world=m.ScalarTransform4f().rotate([0, 1, 0], 10.3)), dirs)
    np.testing.assert_allclose(L.lookup(L.rotate(env, 10.3), dirs), exact, atol=2e-3)


# -------------------------------------------------------------------------------------- irradiance

def test_uniform_irradiance_is_pi():
    normals = _unit(np.random.default_rng(4), 50)
    e = L.irradiance(L.uniform(1.0), normals)
    np.testing.assert_allclose(e, np.pi, rtol=0.01)
    np.testing.assert_allclose(L.texel_solid_angles((32, 64)).sum(), 4 * np.pi, rtol=1e-12)


def test_disc_light_irradiance_matches_closed_form():
    # A disc of radiance Ls and angular radius a, seen face on, gives pi * Ls * sin(a)^2.
    a, ls = 12.0, 3.0
    box = L.Softbox(30.0, 20.0, 2 * a, 2 * a, ls, "disc")
    env = L.studio((256, 512), key=box, fill=None, rim=None, background=0.0)
    n = L.direction_from_angles(30.0, 20.0)[None]
    np.testing.assert_allclose(L.irradiance(env, n)[0], np.pi * ls * np.sin(np.deg2rad(a)) ** 2, rtol=0.01)


def test_irradiance_agrees_with_mitsuba_monte_carlo(m):
    env = L.studio((64, 128), background=0.05)
    normals = L.direction_from_angles([45.0, -135.0, 0.0, 90.0], [35.0, -35.0, 90.0, 0.0])
    ours = L.irradiance(env, normals)
    for n, e in zip(normals, ours):
        mc, _ = _mitsuba_irradiance(m, L.envmap_emitter(env), (0.0, 0.0, 0.0), n)
        # 2^17 importance-sampled directions: MC noise is a fraction of a percent; the quadrature's error
        # at the softbox edges is about as large.
        np.testing.assert_allclose(mc, e, rtol=0.02, atol=2e-3)


def test_studio_key_is_brighter_on_normals_facing_it():
    env = L.studio((64, 128))
    towards = L.direction_from_angles(L.KEY.azimuth_deg, L.KEY.elevation_deg)
    e = L.irradiance(env, np.stack([towards, -towards])) @ LUMA
    assert e[0] > 3 * e[1]
    # The key's own contribution lands on the hemisphere facing it only (it hides a little wall behind).
    gain = e - L.irradiance(L.studio((64, 128), key=None), np.stack([towards, -towards])) @ LUMA
    assert gain[0] > 1.0 and abs(gain[1]) < 1e-3 * gain[0]
    brighter = L.irradiance(L.studio((64, 128), key=2.0), towards[None]) @ LUMA
    assert brighter[0] > 1.5 * e[0]
    dark = L.irradiance(L.studio((64, 128), key=None, fill=None, rim=None, background=0.1), towards[None]) @ LUMA
    # Walls 0.1 above the horizon and 0.05 below: between pi * 0.05 and pi * 0.1.
    assert np.pi * 0.05 < dark[0] < np.pi * 0.1


# ----------------------------------------------------------------------------------------- outdoor

@pytest.mark.parametrize("elevation,azimuth", [(45.0, 30.0), (10.0, -120.0), (70.0, 180.0), (25.0, 95.0)])
def test_outdoor_sun_is_where_its_angles_say(m, elevation, azimuth):
    h, w = 128, 256
    env = L.outdoor((h, w), sun_elevation_deg=elevation, sun_azimuth_deg=azimuth, turbidity=4.0)
    # Independent of this module's angle helper: elevation from +y's plane, azimuth from +z towards +x.
    el, az = np.deg2rad(elevation), np.deg2rad(azimuth)
    sun = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    i, j = np.unravel_index(np.argmax(env @ LUMA), (h, w))
    found = L.pixel_to_direction(np.array([[j, i]], float), env.shape)[0]
    texel = np.deg2rad(360.0 / w)
    assert np.arccos(np.clip(found @ sun, -1, 1)) < 1.5 * texel
    # Mitsuba sees the sun there too: far brighter than the sky just beside it.
    beside = np.array([np.cos(el + 0.2) * np.sin(az), np.sin(el + 0.2), np.cos(el + 0.2) * np.cos(az)])
    lum = _mitsuba_eval(m, L.envmap_emitter(env), np.stack([sun, beside])) @ LUMA
    assert lum[0] > 100 * lum[1]


def test_outdoor_sun_delivers_its_irradiance(m):
    env = L.outdoor((128, 256), sun_elevation_deg=35.0, sun_azimuth_deg=-40.0, sun_irradiance=6.0,
                    sky_radiance=0.0, ground_albedo=0.0)
    sun = L.direction_from_angles(-40.0, 35.0)
    assert L.irradiance(env, sun[None])[0] @ LUMA == pytest.approx(6.0, rel=1e-4)
    mc, dirs = _mitsuba_irradiance(m, L.envmap_emitter(env), (0.0, 0.0, 0.0), sun)
    assert mc @ LUMA == pytest.approx(6.0, rel=0.03)             # Mitsuba's bilinear disc, same energy
    # All its samples come from the sun (disc of 1.5 texels, widened by the bilinear reconstruction).
    assert np.min(dirs @ sun) > np.cos(np.deg2rad(4.0))


def test_outdoor_sky_is_bluer_up_and_ground_below():
    env = L.outdoor((64, 128), turbidity=1.0)
    zenith, horizon, ground = L.lookup(env, np.array([[0.0, 1, 0], [0.0, 0.05, -1], [0.0, -1, 0]]))
    assert zenith[2] > zenith[0] and horizon[2] / horizon[0] < zenith[2] / zenith[0]
    assert np.all(ground > 0) and np.ptp(env[-3:], axis=(0, 1)).max() < 1e-5           # a uniform, lit ground


# --------------------------------------------------------------------------------------- from_file

def test_from_file_exr_and_srgb_png(m, tmp_path):
    import cv2

    rng = np.random.default_rng(5)
    env = (rng.random((8, 16, 3)) * 20).astype(np.float32)
    m.Bitmap(env).write(str(tmp_path / "env.exr"))
    np.testing.assert_allclose(L.from_file(tmp_path / "env.exr"), env, rtol=1e-6)

    srgb = rng.integers(0, 256, (8, 16, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "env.png"), srgb[..., ::-1])      # OpenCV writes BGR
    c = srgb / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)   # the sRGB EOTF
    np.testing.assert_allclose(L.from_file(tmp_path / "env.png"), linear, atol=2e-3)

    cv2.imwrite(str(tmp_path / "grey.png"), srgb[..., 0])
    g = L.from_file(tmp_path / "grey.png")
    assert g.shape == (8, 16, 3)
    np.testing.assert_allclose(g[..., 0], g[..., 2])
    np.testing.assert_allclose(g[..., 0], linear[..., 0], atol=2e-3)
    with pytest.raises(ValueError, match="not found"):
        L.from_file(tmp_path / "missing.exr")


# ---------------------------------------------------------------------------------- other emitters

def test_point_and_directional_lights(m):
    pt = L.point_light([0.0, 0.0, 500.0], intensity=[2.5e5, 5e5, 1e5])
    e, dirs = _mitsuba_irradiance(m, pt, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), n=64)
    np.testing.assert_allclose(e, np.array([2.5e5, 5e5, 1e5]) / 500.0 ** 2, rtol=1e-5)   # I / d^2, d in mm
    np.testing.assert_allclose(dirs, np.tile([0.0, 0.0, 1.0], (64, 1)), atol=1e-6)

    sun = L.directional([0.0, -1.0, -1.0], irradiance=3.0)           # travels down and towards -z
    e, dirs = _mitsuba_irradiance(m, sun, (10.0, 20.0, 30.0), np.array([0.0, 1.0, 1.0]) / np.sqrt(2), n=64)
    np.testing.assert_allclose(e, 3.0, rtol=1e-5)
    np.testing.assert_allclose(dirs.reshape(-1, 3), np.broadcast_to(np.array([0.0, 1.0, 1.0]) / np.sqrt(2), (len(dirs), 3)), atol=1e-6)


def _square_irradiance(half, dist):
    """Irradiance / radiance on the axis of a face-on square of side 2*half (four corner rectangles)."""
    a = half / dist
    return 4 * 0.5 * 2 * (a / np.sqrt(1 + a * a) * np.arctan(a / np.sqrt(1 + a * a)))


def test_area_light_faces_its_target_and_matches_closed_form(m):
    pos, target = np.array([300.0, 200.0, 600.0]), np.array([0.0, 0.0, 0.0])
    dist = np.linalg.norm(pos - target)
    light = L.area_light(pos, target, size_mm=(200.0, 200.0), radiance=2.0)
    facing = (pos - target) / dist
    e, _ = _mitsuba_irradiance(m, light, target, facing)
    np.testing.assert_allclose(e, 2.0 * _square_irradiance(100.0, dist), rtol=0.01)
    behind = pos + (pos - target)                                    # one-sided: nothing behind the panel
    e_back, _ = _mitsuba_irradiance(m, light, behind, -facing, n=4096)
    np.testing.assert_allclose(e_back, 0.0, atol=1e-9)
    # Width and height are full side lengths: a 2:1 panel is twice the area of a 1:1 one of the same height
    # (for a far target, irradiance is proportional to area).
    far = pos * 20
    e1, _ = _mitsuba_irradiance(m, L.area_light(far, target, (100.0, 50.0)), target, far / np.linalg.norm(far))
    e2, _ = _mitsuba_irradiance(m, L.area_light(far, target, (50.0, 50.0)), target, far / np.linalg.norm(far))
    np.testing.assert_allclose(e1 / e2, 2.0, rtol=1e-3)
    np.testing.assert_allclose(e2, 50.0 * 50.0 / np.linalg.norm(far) ** 2, rtol=1e-3)


# -------------------------------------------------------------------------------------- bad inputs

@pytest.mark.parametrize("bad", [np.ones((8, 16)), np.ones((8, 16, 4)), np.ones((2, 16, 3)),
                                 -np.ones((8, 16, 3)), np.full((8, 16, 3), np.nan), np.full((8, 16, 3), np.inf)])
def test_bad_envmaps_raise(bad):
    for fn in (lambda e: L.irradiance(e, [[0.0, 0, 1]]), L.envmap_emitter, lambda e: L.rotate(e, 10.0),
               lambda e: L.lookup(e, [[0.0, 1, 0]])):
        with pytest.raises(ValueError):
            fn(bad)


def test_bad_arguments_raise():
    env = L.uniform(1.0, (8, 16))
    cases = [
        lambda: L.irradiance(env, np.ones((4, 2))),                 # normals not (N, 3)
        lambda: L.irradiance(env, [[0.0, 0.0, 0.0]]),               # zero normal
        lambda: L.irradiance(env, [[np.nan, 0.0, 1.0]]),
        lambda: L.direction_to_pixel(np.ones(3), (8, 16)),
        lambda: L.pixel_to_direction([[0.0, 8.5]], (8, 16)),        # row past the nadir
        lambda: L.uniform(-1.0),
        lambda: L.uniform(1.0, (2, 16)),
        lambda: L.uniform([1.0, 2.0]),
        lambda: L.studio((16, 32), key=L.Softbox(0, 0, 190, 10, 1.0)),
        lambda: L.studio((16, 32), key=L.Softbox(0, 0, 10, 10, 1.0, "star")),
        lambda: L.studio((16, 32), key=-1.0),
        lambda: L.outdoor((16, 32), sun_elevation_deg=120.0),
        lambda: L.outdoor((16, 32), turbidity=0.5),
        lambda: L.outdoor((16, 32), sun_irradiance=np.nan),
        lambda: L.envmap_emitter(env, scale=-1.0),
        lambda: L.envmap_emitter(env, to_world=np.eye(2)),
        lambda: L.point_light([0.0, 0.0], 1.0),
        lambda: L.point_light([0.0, 0.0, 1.0], -1.0),
        lambda: L.area_light([0.0, 0, 1], [0.0, 0, 1]),
        lambda: L.area_light([0.0, 1, 0], [0.0, 0, 0]),             # up parallel to the view direction
        lambda: L.area_light([0.0, 0, 1], [0.0, 0, 0], size_mm=(0.0, 10.0)),
        lambda: L.directional([0.0, 0.0, 0.0], 1.0),
    ]
    for k, case in enumerate(cases):
        with pytest.raises(ValueError):
            case()
            pytest.fail(f"case {k} did not raise")


def test_ray_traced_diffuse_sphere_matches_irradiance(m):
    """A grey Lambertian sphere under the studio map: Mitsuba's direct lighting gives
    albedo / pi * irradiance(n) at every pixel (a convex shape never shadows itself)."""
    env, albedo, res, radius = L.studio((64, 128)), 0.5, 64, 100.0
    camera = (m.ScalarTransform4f().look_at(origin=[0, 0, 600], target=[0, 0, 0], up=[0, 1, 0])
              @ m.ScalarTransform4f().scale([110.0, 110.0, 1.0]))
    scene = m.load_dict({
        "type": "scene", "integrator": {"type": "direct", "emitter_samples": 4, "bsdf_samples": 0},
        "sensor": {"type": "orthographic", "to_world": camera, "sampler": {"type": "independent", "sample_count": 32},
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}},
        "sphere": {"type": "sphere", "radius": radius,
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [albedo] * 3}}},
        "env": L.envmap_emitter(env)})
    img = np.array(m.render(scene, seed=0)).mean(-1)
    r, c = np.mgrid[:res, :res]
    x, y = (c + 0.5 - res / 2) / (res / 2) * 110.0, -(r + 0.5 - res / 2) / (res / 2) * 110.0
    inside = x ** 2 + y ** 2 < (0.9 * radius) ** 2        # keep away from the silhouette's partial pixels
    n = np.stack([x[inside], y[inside], np.sqrt(radius ** 2 - x[inside] ** 2 - y[inside] ** 2)], -1) / radius
    pred = albedo / np.pi * L.irradiance(env, n).mean(-1)
    assert img[inside].mean() == pytest.approx(pred.mean(), rel=0.02)
    err = np.abs(img[inside] - pred).mean()
    mirrored = np.abs(img[inside] - albedo / np.pi * L.irradiance(env, n * [-1, 1, 1]).mean(-1)).mean()
    assert err < 0.12 * pred.mean() and err < 0.5 * mirrored         # per-pixel MC noise is ~7% here
