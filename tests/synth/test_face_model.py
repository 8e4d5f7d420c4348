"""The face-model interface: SynthFaceDB conforms to it, and a face model written here, which nothing in the
library knows, plugs into the image dataset builder and the training-data builders unchanged."""

from __future__ import annotations

import json
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.data import synthfaces as sf
from facejax.data.face_model import FaceModel, Mesh, check_face_model, on_texels, texel_uv
from facejax.data.face_models import FACE_MODELS, get_face_model
from facejax.data.synthfaces.model import SYNTHFACES
from facejax.render import camera
from facejax.synth import datasets, regions, training_data


@dataclass(frozen=True)
class Dome:
    """A stand-in face model: a spherical cap of radius ``r`` (an identity) facing +z, with one expression
    that pushes a bump out around the cap's centre. UV (u, v) in [0, 1]^2 maps to polar angles."""

    name: str = "dome"
    version: str = "test"
    expressions: tuple = ("neutral", "bump")
    landmark_layouts: tuple = ("ibug68",)
    regions: tuple = ("face", "skin", "mandible")
    uv_domain: tuple = ((0.0, 0.0), (1.0, 1.0))
    has_skull: bool = True

    def sample_identity(self, key):
        return {"r": 80.0 + 10.0 * jax.random.uniform(key), "hue": jax.random.uniform(jax.random.fold_in(key, 1))}

    def blendweights(self, expression):
        return np.eye(2, dtype=np.float32)[self.expressions.index(expression)]

    def mesh(self, vertices=None):
        n = 12 if vertices is None else int(vertices)
        u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
        uv = np.stack([u.ravel(), v.ravel()], -1).astype(np.float32)
        k, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
        a = (j * n + k).ravel()
        faces = np.concatenate([np.stack([a, a + 1, a + n + 1], -1), np.stack([a, a + n + 1, a + n], -1)])
        return Mesh(uv, faces.astype(np.int32))

    def _point(self, r, uv):
        th, ph = (uv[:, 0] - 0.5) * 1.6, (uv[:, 1] - 0.5) * 1.6      # +-46 degrees around +z
        return r[..., None] * jnp.stack([jnp.sin(th) * jnp.cos(ph), jnp.sin(ph), jnp.cos(th) * jnp.cos(ph)], -1)

    def surface(self, ident, uv, b=None):
        uv = jnp.asarray(uv, jnp.float32)
        bump = 0.0 if b is None else b[1] * 6.0 * jnp.exp(-((uv[:, 0] - 0.5) ** 2 + (uv[:, 1] - 0.5) ** 2) / 0.02)
        return self._point(ident["r"] + bump, uv)

    def landmark_uv(self, layout="ibug68"):
        if layout != "ibug68":
            raise ValueError(layout)
        g = np.linspace(0.3, 0.7, 9)
        return np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)[:68].astype(np.float32)

    def region(self, name, uv):
        uv = np.asarray(uv)
        if name == "mandible":
            return uv[:, 1] < 0.2
        return np.ones(len(uv), bool)

    def albedo(self, ident, uv, b=None):
        uv = jnp.asarray(uv, jnp.float32)
        return jnp.stack([0.5 + 0.2 * ident["hue"] + 0 * uv[:, 0], 0.35 + 0.1 * uv[:, 0], 0.3 + 0.1 * uv[:, 1]], -1)

    def skull(self, ident, uv, b=None):
        return self._point(ident["r"] - 8.0, jnp.asarray(uv, jnp.float32))


DOME = Dome()


def test_synthfaces_and_the_stand_in_conform():
    for fm in (SYNTHFACES, DOME):
        assert isinstance(fm, FaceModel) and check_face_model(fm) is fm


def test_get_face_model_by_name_default_and_object():
    from facejax.data.ict.model import ICT
    assert FACE_MODELS == ("ict", "synthfaces")
    assert get_face_model() is ICT and get_face_model("ict") is ICT and get_face_model("synthfaces") is SYNTHFACES
    assert get_face_model(DOME) is DOME
    with pytest.raises(ValueError, match="unknown face model 'sfdb'"):
        get_face_model("sfdb")
    with pytest.raises(ValueError, match="not a face model"):
        get_face_model(object())


def test_check_face_model_names_what_is_missing():
    class Half:
        name = "half"

        def surface(self, ident, uv, b=None):
            return uv

    with pytest.raises(ValueError, match=r"lacks \[.*'version'.*'region'"):
        check_face_model(Half())
    with pytest.raises(ValueError, match="must name the regions"):
        check_face_model(Dome(regions=("mandible",)))
    with pytest.raises(ValueError, match="distinct names"):
        check_face_model(Dome(expressions=("a", "a")))


def test_synthfaces_model_is_the_synthfaces_functions():
    mesh = SYNTHFACES.mesh("5k")
    ident = SYNTHFACES.sample_identity(jax.random.PRNGKey(3))
    b = SYNTHFACES.blendweights("smile")
    np.testing.assert_array_equal(np.asarray(SYNTHFACES.surface(ident, mesh.uv, b)),
                                  np.asarray(sf.face(ident, mesh.uv, sf.one_hot("smile"))))
    np.testing.assert_array_equal(
        np.asarray(SYNTHFACES.surface(ident, SYNTHFACES.landmark_uv("studio89"), b)),
        np.asarray(sf.landmarks(ident, sf.one_hot("smile"), "studio89")))
    fx, fy = sf.layout.uv_to_face(mesh.uv)
    face = SYNTHFACES.region("face", mesh.uv)
    np.testing.assert_array_equal(face, (np.abs(fx) < 70) & (fy > -90) & (fy < 80))
    kinds = sf.layout.regions(mesh.uv)
    assert (SYNTHFACES.region("eyes", mesh.uv) == (kinds == 2)).all() and SYNTHFACES.region("eyes", mesh.uv).any()
    with pytest.raises(ValueError, match="unknown region"):
        SYNTHFACES.region("ears", mesh.uv)
    with pytest.raises(ValueError, match="unknown expression"):
        SYNTHFACES.blendweights("wink")


def test_texels_match_synthfaces_albedo_texture():
    ident = sf.sample_identity(jax.random.PRNGKey(1))
    uv = texel_uv(8)
    assert uv[0].tolist() == pytest.approx([1 / 16, 1 - 1 / 16]) and uv[8].tolist() == pytest.approx([1 / 16, 1 - 3 / 16])
    tex = on_texels(lambda q: sf.albedo(ident, jnp.asarray(q)), 8, chunk=24)          # 64 texels in 3 chunks
    np.testing.assert_allclose(tex, sf.albedo_texture(ident, 8), rtol=1e-6, atol=1e-7)


def test_skull_mesh_drops_the_mandible():
    mesh = DOME.mesh(10)
    ident = DOME.sample_identity(jax.random.PRNGKey(0))
    verts, faces = regions.skull_mesh(ident, mesh, DOME)
    np.testing.assert_allclose(np.linalg.norm(verts, axis=1), float(ident["r"]) - 8.0, rtol=1e-5)
    low = mesh.uv[:, 1] < 0.2
    assert len(faces) < len(mesh.faces) and not low[faces].any()
    assert set(map(tuple, faces)) == {tuple(f) for f in mesh.faces if not low[f].any()}
    assert {k: int(m.sum()) for k, m in regions.region_masks(mesh, DOME).items()} == {
        "face": 100, "skin": 100, "mandible": int(low.sum())}


def test_landmark_images_of_a_stand_in_face_model(tmp_path):
    cam = camera.camera(48, 48, eye=(0.0, 0.0, 400.0))
    res = datasets.landmark_images(tmp_path, subjects=(0, 1), expressions=("bump",), views={"front": cam},
                                   resolution=None, vertices=16, spp=2, irradiance_samples=4, diffusion=False,
                                   face_model=DOME, progress=False)
    assert res.rendered == ("0000/bump/front", "0001/bump/front")
    settings = json.loads((tmp_path / "dataset.json").read_text())
    assert settings["face_model"] == "dome" and settings["generator_version"] == "test"
    assert settings["n_vertices"] == 256
    for s in (0, 1):
        doc = json.loads((tmp_path / f"{s:04d}/bump/front/landmarks.json").read_text())
        # Ground truth recomputed here from the model's own definition: subject s is the identity of key
        # split(split(PRNGKey(0), 3)[0], s + 1)[s].
        key = jax.random.split(jax.random.split(jax.random.PRNGKey(0), 3)[0], s + 1)[s]
        ident = DOME.sample_identity(key)
        p3 = np.asarray(DOME.surface(ident, DOME.landmark_uv(), DOME.blendweights("bump")))
        np.testing.assert_allclose(doc["points3d"], p3, rtol=1e-6)
        np.testing.assert_allclose(doc["points"], np.asarray(camera.project(p3, cam)[0]), rtol=1e-6)
        assert all(doc["visible"])                    # a convex cap facing the camera hides none of them
        mask = datasets.read_png(tmp_path / f"{s:04d}/bump/front/mask.png")
        image = datasets.read_png(tmp_path / f"{s:04d}/bump/front/image.png")
        assert mask.shape[:2] == (48, 48) and 0.1 < (mask > 127).mean() < 0.9
        assert image[mask > 127].mean() > image[mask == 0].mean()       # the lit skin is brighter than black
    with pytest.raises(ValueError, match="expressions"):
        datasets.landmark_images(tmp_path / "x", subjects=(0,), expressions=("smile",), views={"front": cam},
                                 resolution=None, face_model=DOME, progress=False)
    with pytest.raises(ValueError, match="layout"):
        datasets.landmark_images(tmp_path / "x", subjects=(0,), layout="studio89", views={"front": cam},
                                 resolution=None, face_model=DOME, progress=False)


def test_sdfm_dataset_of_a_stand_in_face_model():
    mesh = DOME.mesh(6)
    ds, idents = training_data.sdfm_dataset(jax.random.PRNGKey(0), mesh.uv, 3, albedo=False, face_model=DOME)
    assert idents["r"].shape == (3,)
    expected = np.stack([[np.asarray(DOME.surface(jax.tree.map(lambda a: a[i], idents), mesh.uv, b))
                          for b in np.eye(2, dtype=np.float32)] for i in range(3)])
    got = np.asarray(training_data.surfaces(DOME, jax.tree.map(lambda a: a[1], idents), mesh.uv, np.eye(2)))
    np.testing.assert_allclose(got, expected[1], rtol=1e-6)
    assert ds.normaliser.mean_neutral.shape == (36, 3)
    np.testing.assert_allclose(ds.normaliser.mean_neutral, expected[:, 0].mean(0), rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="SynthFaceDB's performances"):
        training_data.sdfm_dataset(jax.random.PRNGKey(0), mesh.uv, 2, n_frames=3, face_model=DOME)


def test_frontal_landmarks_of_a_stand_in_face_model():
    ident = DOME.sample_identity(jax.random.PRNGKey(4))
    bs = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]], np.float32)
    got = training_data.frontal_landmarks(ident, bs, image_size=256, face_model=DOME)
    cam = camera.camera(256, 256, eye=(0.0, 0.0, training_data.FRONTAL_DISTANCE_MM))
    for b, px in zip(bs, got):
        p3 = DOME.surface(ident, DOME.landmark_uv("ibug68"), jnp.asarray(b))
        np.testing.assert_allclose(px, np.asarray(camera.project(p3, cam)[0]), rtol=1e-5, atol=1e-3)
    assert got.shape == (3, 68, 2) and not np.allclose(got[0], got[1])      # the bump moves the landmarks
