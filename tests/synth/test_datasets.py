"""Dataset builders: the resumable, sharded, deterministic core and the three Mitsuba datasets."""

import functools
import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

from facejax.data import synthfaces as sf
from facejax.data.face_models import get_face_model
from facejax.render import align, camera, skin
from facejax.synth import datasets

TOP = sf.topology.grid_for("5k")
EXPR = ("neutral", "smile")
SUBJ = (0, 1)
FAST = dict(spp=2, irradiance_samples=4, vertices="5k", face_model="synthfaces", progress=False)
# Two 64 px views: frontal, and a true profile from the subject's left (+x) in which the head hides the
# subject's right eye (iBUG 36-41) and shows the left one (42-47).
VIEWS = {"front": camera.camera(64, 64), "profile": camera.camera(64, 64, eye=(700.0, 0.0, 0.0))}
LM = dict(subjects=SUBJ, expressions=EXPR, views=VIEWS, resolution=None, save_depth=True, **FAST)


@functools.lru_cache(maxsize=None)
def identities(n):
    """Identities 0..n-1 the way build_database draws them, written out independently of datasets: its
    identity i is sample_identities(key_id, N)[i] = sample_identity(split(key_id, N)[i]) (docs/synthfaces.md,
    "Determinism"), for any N > i; N = 7 here. (The vmapped form takes 5 s more to compile.)"""
    key_id = jax.random.split(jax.random.PRNGKey(0), 3)[0]
    return [sf.sample_identity(jax.random.split(key_id, 7)[i]) for i in range(n)]


def files_of(root):
    """{relative path: bytes} of every item and shared file (manifests differ between layouts by design)."""
    root = Path(root)
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.startswith("manifest")}


def counting(monkeypatch, fail_after=None):
    """Wrap the render_one that the dataset builders hand to `build`; record (and optionally abort) calls."""
    calls = []
    real = datasets.build

    def build(items, render_one, out_dir, **kw):
        def wrapped(item, seed):
            if fail_after is not None and len(calls) == fail_after:
                raise RuntimeError("simulated crash")
            calls.append(item.name)
            return render_one(item, seed)
        return real(items, wrapped, out_dir, **kw)

    monkeypatch.setattr(datasets, "build", build)
    return calls


# ------------------------------------------------------------------------------------------- the core

def toy_items(n=6):
    return [datasets.Item(f"{i:02d}/x", ("a.png", "b.npz", "c.json"), 10 + i, i) for i in range(n)]


def toy_render(item, seed):
    rng = np.random.default_rng(seed)
    return {"a.png": rng.integers(0, 256, (5, 7, 3), dtype=np.uint8), "b.npz": {"z": rng.normal(size=(3, 2))},
            "c.json": {"index": item.params, "seed": seed, "v": np.arange(3)}}


def test_core_formats_seeds_and_atomic_files(tmp_path):
    res = datasets.build(toy_items(), toy_render, tmp_path, seed=5, progress=False)
    assert len(res.rendered) == 6 and not res.skipped
    img = datasets.read_png(tmp_path / "03/x/a.png")
    s = datasets.item_seed(5, 13)
    np.testing.assert_array_equal(img, np.random.default_rng(s).integers(0, 256, (5, 7, 3), dtype=np.uint8))
    assert json.loads((tmp_path / "03/x/c.json").read_text()) == {"index": 3, "seed": s, "v": [0, 1, 2]}
    z = datasets.read_npz(tmp_path / "03/x/b.npz")["z"]
    rng = np.random.default_rng(s)
    rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(z, rng.normal(size=(3, 2)))
    assert not list(tmp_path.rglob(".*tmp*"))                    # no temporary files left behind
    lines = [json.loads(x) for x in (tmp_path / "manifest.jsonl").read_text().splitlines()]
    assert [r["name"] for r in lines] == [f"{i:02d}/x" for i in range(6)]
    assert lines[2]["seed"] == datasets.item_seed(5, 12)
    # seeds: deterministic, and different for neighbouring indices and seeds
    assert datasets.item_seed(5, 13) == s and len({datasets.item_seed(a, b) for a in range(3) for b in range(3)}) == 9


def test_core_skips_finished_items_and_rewrites_nothing(tmp_path):
    datasets.build(toy_items(), toy_render, tmp_path, shared={"dataset.json": {"k": 1}}, progress=False)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    calls = []
    res = datasets.build(toy_items(), lambda it, s: calls.append(it) or toy_render(it, s), tmp_path,
                         shared={"dataset.json": {"k": 1}}, progress=False)
    assert calls == [] and len(res.skipped) == 6 and not res.rendered
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before
    with pytest.raises(ValueError, match="other settings"):
        datasets.build(toy_items(), toy_render, tmp_path, shared={"dataset.json": {"k": 2}}, progress=False)
    # a missing file makes its item render again (and only that item)
    (tmp_path / "02/x/b.npz").unlink()
    res = datasets.build(toy_items(), toy_render, tmp_path, progress=False)
    assert res.rendered == ("02/x",)


def test_core_shards_partition_and_reproduce_the_full_build(tmp_path, monkeypatch):
    datasets.build(toy_items(7), toy_render, tmp_path / "all", progress=False)
    now = __import__("time").time()
    monkeypatch.setattr("time.time", lambda: now + 86400.0)    # a day later: zip entries must not carry the date
    r0 = datasets.build(toy_items(7), toy_render, tmp_path / "sh", shard=(0, 2), progress=False)
    r1 = datasets.build(toy_items(7), toy_render, tmp_path / "sh", shard=(1, 2), progress=False)
    assert set(r0.rendered).isdisjoint(r1.rendered) and len(r0.rendered) + len(r1.rendered) == 7
    assert r0.rendered == tuple(f"{i:02d}/x" for i in range(0, 7, 2))
    assert files_of(tmp_path / "all") == files_of(tmp_path / "sh")
    assert r0.manifest.name == "manifest-0-of-2.jsonl"
    assert [r["name"] for r in datasets.read_manifest(tmp_path / "sh")] == [f"{i:02d}/x" for i in range(7)]


def test_core_interrupted_build_resumes(tmp_path):
    done = []

    def crashy(item, seed):
        if len(done) == 3:
            raise RuntimeError("crash")
        done.append(item.name)
        return toy_render(item, seed)

    with pytest.raises(RuntimeError):
        datasets.build(toy_items(), crashy, tmp_path / "c", progress=False)
    # a crash in the middle of a manifest line must not break the next record
    with open(tmp_path / "c" / "manifest.jsonl", "a") as fh:
        fh.write('{"name": "03/x", "ind')
    res = datasets.build(toy_items(), toy_render, tmp_path / "c", progress=False)
    assert res.rendered == ("03/x", "04/x", "05/x") and len(res.skipped) == 3
    datasets.build(toy_items(), toy_render, tmp_path / "ref", progress=False)
    assert files_of(tmp_path / "c") == files_of(tmp_path / "ref")
    assert [r["name"] for r in datasets.read_manifest(tmp_path / "c")] == [f"{i:02d}/x" for i in range(6)]


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def flip_one_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def test_core_manifest_records_sizes_and_sha256(tmp_path):
    datasets.build(toy_items(2), toy_render, tmp_path, progress=False)
    for rec in datasets.read_manifest(tmp_path):
        assert list(rec["files"]) == ["a.png", "b.npz", "c.json"]
        for f, d in rec["files"].items():
            blob = (tmp_path / rec["name"] / f).read_bytes()
            assert d == {"bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}


@pytest.mark.parametrize("damage", [truncate, flip_one_byte])
def test_core_damaged_file_renders_that_item_again(tmp_path, damage):
    datasets.build(toy_items(), toy_render, tmp_path / "ref", progress=False)
    datasets.build(toy_items(), toy_render, tmp_path / "d", progress=False)
    damage(tmp_path / "d/02/x/a.png")
    assert files_of(tmp_path / "d") != files_of(tmp_path / "ref")
    calls = []
    res = datasets.build(toy_items(), lambda it, s: calls.append(it.name) or toy_render(it, s), tmp_path / "d",
                         progress=False)
    assert res.rendered == ("02/x",) == tuple(calls) and len(res.skipped) == 5
    assert files_of(tmp_path / "d") == files_of(tmp_path / "ref")              # byte-identical
    lines = (tmp_path / "d/manifest.jsonl").read_text().splitlines()
    assert len(lines) == 7 and json.loads(lines[-1])["name"] == "02/x"        # a fresh line for the repair
    # repaired: the next build skips everything and touches nothing
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "d").rglob("*")}
    res = datasets.build(toy_items(), toy_render, tmp_path / "d", progress=False)
    assert not res.rendered and len(res.skipped) == 6
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "d").rglob("*")} == before


def test_core_files_without_a_verifiable_record_render_again(tmp_path):
    datasets.build(toy_items(4), toy_render, tmp_path / "ref", progress=False)
    datasets.build(toy_items(4), toy_render, tmp_path / "d", progress=False)
    man = tmp_path / "d/manifest.jsonl"
    recs = [json.loads(x) for x in man.read_text().splitlines()]
    # 00/x: no record at all (a crash between its files and its line); 01/x: a record without digests
    # (an older build); 02/x: a record whose digest does not match; 03/x: intact
    old = {**recs[1], "files": list(recs[1]["files"])}
    bad = {**recs[2], "files": {**recs[2]["files"], "b.npz": {"bytes": 1, "sha256": "0" * 64}}}
    man.write_text("".join(json.dumps(r) + "\n" for r in (old, bad, recs[3])))
    res = datasets.build(toy_items(4), toy_render, tmp_path / "d", progress=False)
    assert res.rendered == ("00/x", "01/x", "02/x") and res.skipped == ("03/x",)
    assert files_of(tmp_path / "d") == files_of(tmp_path / "ref")
    # the later record for a name wins: the re-rendered items list their digests
    got = {r["name"]: r["files"] for r in datasets.read_manifest(tmp_path / "d")}
    assert got == {r["name"]: r["files"] for r in datasets.read_manifest(tmp_path / "ref")}


def test_core_other_shard_layouts_records_count(tmp_path):
    datasets.build(toy_items(), toy_render, tmp_path, progress=False)
    damage = tmp_path / "03/x/c.json"
    flip_one_byte(damage)
    # the records of manifest.jsonl prove shard 1 of 2's items finished, except the damaged one
    res = datasets.build(toy_items(), toy_render, tmp_path, shard=(1, 2), progress=False)
    assert res.rendered == ("03/x",) and res.skipped == ("01/x", "05/x")
    assert [json.loads(x)["name"] for x in res.manifest.read_text().splitlines()] == ["01/x", "03/x", "05/x"]
    res = datasets.build(toy_items(), toy_render, tmp_path, progress=False)
    assert not res.rendered and len(res.skipped) == 6
    assert json.loads(damage.read_text())["index"] == 3


@pytest.mark.parametrize("shard", [(2, 2), (0, 0), (-1, 2), (0.5, 2), "ab", (0, 1, 2)])
def test_core_bad_shard(tmp_path, shard):
    with pytest.raises(ValueError, match="shard"):
        datasets.build(toy_items(), toy_render, tmp_path, shard=shard, progress=False)


def test_core_bad_items_and_outputs(tmp_path):
    item = datasets.Item("a", ("x.png",), 0)
    for bad in ([item, item._replace(name="b")],                       # duplicate index: shared seed
                [item, item._replace(index=1)],                        # duplicate name
                [item._replace(name="../up")], [item._replace(files=("x.tiff",))], [item._replace(files=())]):
        with pytest.raises(ValueError):
            datasets.build(bad, toy_render, tmp_path, progress=False)
    for out in ({"y.png": np.zeros((2, 2), np.uint8)}, {"x.png": np.zeros((2, 2))}, None):
        with pytest.raises(ValueError):
            datasets.build([item], lambda it, s: out, tmp_path, progress=False)
    with pytest.raises(ValueError, match="NaN"):
        datasets.build([datasets.Item("j", ("x.json",), 0)], lambda it, s: {"x.json": [np.nan]}, tmp_path,
                       progress=False)
    assert not (tmp_path / "a" / "x.png").exists() and not (tmp_path / "j" / "x.json").exists()


# -------------------------------------------------------------------------------------- subjects

def test_subject_identity_matches_the_database_draw_and_split():
    ref = identities(2)
    for s in (0, 1):
        got = datasets.subject_identity(s, face_model="synthfaces")
        assert all(np.array_equal(np.asarray(got[k]), np.asarray(ref[s][k])) for k in ref[s])
    # the default face model is the ICT one: its subjects are its identities from the same keys
    key_id = jax.random.split(jax.random.PRNGKey(0), 3)[0]
    ict = get_face_model("ict")
    assert get_face_model() is ict
    np.testing.assert_array_equal(np.asarray(datasets.subject_identity(1)["shape"]),
                                  np.asarray(ict.sample_identity(jax.random.split(key_id, 2)[1])["shape"]))
    train, test = datasets.split_subjects()
    assert len(train) == 24 and len(test) == 23 and sorted(train + test) == list(range(47))
    assert datasets.split_subjects() == (train, test) and datasets.split_subjects(seed=1) != (train, test)
    with pytest.raises(ValueError):
        datasets.split_subjects(10, 10)


# ----------------------------------------------------------------------------------- visibility unit

def test_landmark_visibility_on_a_hand_made_depth_image():
    depth = np.full((10, 10), 500.0)
    depth[:, :5] = 450.0                                    # an occluder 50 mm in front over the left half
    px = np.array([[2.5, 5.0], [7.5, 5.0], [7.5, 5.0], [7.5, 5.0], [5.2, 5.0]])
    dist = np.array([500.0, 500.0, 501.0, 503.0, 500.0])
    vis = datasets.landmark_visibility(px, dist, np.ones(5, bool), depth, focal_px=1000.0, tol_mm=1.5)
    # hidden behind the occluder; on the surface; 1 mm (within tol) and 3 mm (beyond) behind it; next to
    # the occluder's edge, where a neighbouring pixel sees the surface
    assert vis.tolist() == [False, True, True, False, True]
    # the tolerance grows to one pixel footprint at low resolution (500 mm / 100 px = 5 mm)
    assert datasets.landmark_visibility(px[3:4], dist[3:4], [True], depth, focal_px=100.0).tolist() == [True]
    assert not datasets.landmark_visibility(px[1:2], dist[1:2], [False], depth, 1000.0).any()


# ------------------------------------------------------------------------------- (a) landmark images

@pytest.fixture(scope="module")
def lm_build(tmp_path_factory):
    root = tmp_path_factory.mktemp("landmarks")
    res = datasets.landmark_images(root, **LM)
    return root, res


def test_landmark_images_outputs_and_exact_landmarks(lm_build):
    root, res = lm_build
    assert res.rendered == tuple(f"{s:04d}/{e}/{v}" for s in SUBJ for e in EXPR for v in VIEWS)
    idents = identities(2)
    for name in res.rendered:
        s, e, v = name.split("/")
        img, mask = datasets.read_png(root / name / "image.png"), datasets.read_png(root / name / "mask.png")
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and mask.shape == (64, 64)
        assert 300 < (mask > 127).sum() < 64 * 64 - 300              # the head covers part of the image
        doc = json.loads((root / name / "landmarks.json").read_text())
        lm3 = np.asarray(sf.landmarks(idents[int(s)], sf.one_hot(e), "ibug68"))
        px, z, in_view = (np.asarray(a) for a in camera.project(lm3, VIEWS[v]))
        np.testing.assert_array_equal(np.asarray(doc["points"], np.float32), px)
        np.testing.assert_array_equal(np.asarray(doc["in_view"]), in_view)
        np.testing.assert_array_equal(np.asarray(doc["points3d"], np.float32), lm3)
        # an independent float64 pinhole projection
        K, w2c = np.asarray(doc["camera"]["K"]), np.asarray(doc["camera"]["world_to_camera"])
        pc = lm3.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
        np.testing.assert_allclose(doc["points"], (pc @ K.T)[:, :2] / pc[:, 2:], atol=2e-3)
        np.testing.assert_allclose(doc["distance_mm"], np.linalg.norm(pc, axis=1), rtol=1e-6)
        assert len(doc["points"]) == 68 and doc["layout"] == "ibug68" and doc["view"] == v
        # the jaw on the occluding contour: 17-67 are the surface points; a moved jaw point sits on the
        # outline of the head's mask (within 1.5 px at 64 px: the mesh is rendered, the contour exact)
        contour, moved = np.asarray(doc["points_contour"]), np.asarray(doc["contour_moved"], bool)
        np.testing.assert_array_equal(contour[17:], np.asarray(doc["points"])[17:])
        np.testing.assert_array_equal(contour[:17][~moved], np.asarray(doc["points"])[:17][~moved])
        inside = mask > 127
        edge = inside & ~(np.roll(inside, 1, 0) & np.roll(inside, -1, 0) & np.roll(inside, 1, 1) & np.roll(inside, -1, 1))
        ys, xs = np.nonzero(edge)
        for p in contour[:17][moved]:
            assert np.hypot(xs + 0.5 - p[0], ys + 0.5 - p[1]).min() < 1.5
        depth = datasets.read_npz(root / name / "depth.npz")["depth"]
        assert depth.shape == (64, 64) and depth.dtype == np.float32
        # the depth is the distance along the ray: at the nose tip it agrees with the landmark's distance
        u, w = np.floor(np.asarray(doc["points"][30])).astype(int)
        if v == "front":
            assert abs(depth[w, u] - doc["distance_mm"][30]) < 3.0


def test_landmark_visibility_profile_hides_the_far_eye(lm_build):
    root, _ = lm_build
    for s in SUBJ:
        for e in EXPR:
            prof = json.loads((root / f"{s:04d}/{e}/profile/landmarks.json").read_text())
            vis = np.asarray(prof["visible"])
            assert np.asarray(prof["in_view"]).all()
            assert not vis[36:42].any(), "the subject's right eye is behind the head seen from +x"
            assert vis[42:48].all(), "the subject's left eye faces the camera"
            front = np.asarray(json.loads((root / f"{s:04d}/{e}/front/landmarks.json").read_text())["visible"])
            assert front[36:48].all() and front[27:36].all()           # both eyes and the nose


def test_landmark_visibility_agrees_with_ray_casting(lm_build):
    """Independent reference: trimesh ray casts against the skin mesh, on the unambiguous landmarks."""
    root, _ = lm_build
    ident = identities(1)[0]
    for e in EXPR:
        mesh = trimesh.Trimesh(np.asarray(sf.face(ident, TOP.uv, sf.one_hot(e)), np.float64), TOP.faces, process=False)
        for v, cam in VIEWS.items():
            doc = json.loads((root / f"0000/{e}/{v}/landmarks.json").read_text())
            lm3 = np.asarray(doc["points3d"])
            eye = np.linalg.inv(np.asarray(cam.world_to_camera, np.float64))[:3, 3]
            d = lm3 - eye
            dist = np.linalg.norm(d, axis=1)
            loc, ray, tri = mesh.ray.intersects_location(np.repeat(eye[None], len(d), 0), d / dist[:, None],
                                                         multiple_hits=True)
            t = np.linalg.norm(loc - eye, axis=1)
            first, facing = np.full(len(d), np.inf), np.zeros(len(d))
            for k in np.argsort(-t):                                 # the nearest hit of each ray is written last
                first[ray[k]] = t[k]
                facing[ray[k]] = -mesh.face_normals[tri[k]] @ (d[ray[k]] / dist[ray[k]])
            gap = dist - first                                       # > 0: something in front of the landmark
            # the exact landmarks sit up to ~3 mm off the 5k mesh (chord error): "clearly visible" within 3 mm on
            # a surface turned at least 30 deg from grazing, "clearly hidden" behind more than 10 mm of head;
            # silhouette points are ambiguous at 64 px (a pixel spans 4.6 mm there)
            clear_vis, clear_hid = (np.abs(gap) < 3.0) & (facing > 0.5), gap > 10.0
            assert clear_vis.sum() >= (35 if v == "front" else 8) and clear_hid.sum() >= (0 if v == "front" else 15)
            vis = np.asarray(doc["visible"])
            assert vis[clear_vis].all() and not vis[clear_hid].any()


def test_landmark_rerun_skips_everything_and_rewrites_nothing(lm_build, monkeypatch):
    root, _ = lm_build
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    calls = counting(monkeypatch)
    res = datasets.landmark_images(root, **LM)
    assert calls == [] and len(res.skipped) == 8
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*")} == before
    with pytest.raises(ValueError, match="other settings"):          # resuming with other settings is refused
        datasets.landmark_images(root, **{**LM, "spp": 3})


def test_landmark_shards_and_an_interrupted_build_reproduce_the_full_build(lm_build, tmp_path, monkeypatch):
    root, full = lm_build
    kw = LM
    # shard 0 of 2 crashes (render_one raises) after 2 of its 4 items, then resumes; shard 1 runs after it
    calls = counting(monkeypatch, fail_after=2)
    with pytest.raises(RuntimeError, match="simulated"):
        datasets.landmark_images(tmp_path, shard=(0, 2), **kw)
    assert len(calls) == 2
    monkeypatch.undo()
    calls = counting(monkeypatch)
    r0 = datasets.landmark_images(tmp_path, shard=(0, 2), **kw)
    assert r0.skipped == full.rendered[0:4:2] and r0.rendered == full.rendered[4::2] == tuple(calls)
    r1 = datasets.landmark_images(tmp_path, shard=(1, 2), **kw)
    assert r1.rendered == full.rendered[1::2] and not r1.skipped
    assert files_of(tmp_path) == files_of(root)                               # bit-identical
    assert [r["name"] for r in datasets.read_manifest(tmp_path)] == list(full.rendered)


def test_an_item_built_alone_renders_as_in_the_full_build(lm_build, tmp_path):
    """Item seeds come from canonical indices, not from positions in the call's item list."""
    root, _ = lm_build
    datasets.landmark_images(tmp_path, **{**LM, "subjects": [1], "expressions": ["smile"]})
    alone = {k: v for k, v in files_of(tmp_path).items() if k != "dataset.json"}
    assert alone == {k: v for k, v in files_of(root).items() if k.startswith("0001/smile/")}


@pytest.mark.parametrize("kw, match", [
    ({"layout": "ibug49"}, "layout"), ({"resolution": 300}, "resolution"), ({"resolution": 128}, "resolution"),
    ({"shard": (1, 1)}, "shard"), ({"expressions": ["grin"]}, "expressions"), ({"subjects": [0, 0]}, "subjects"),
    ({"subjects": 3}, "subjects"), ({"views": "nope"}, "rig"), ({"spp": 0}, "spp"), ({"vertices": "7k"}, "resolution"),
])
def test_landmark_images_bad_input(tmp_path, kw, match):
    base = dict(subjects=[0], expressions=["neutral"], views="frontal", resolution=256, face_model="synthfaces",
                progress=False)
    with pytest.raises(ValueError, match=match):
        datasets.landmark_images(tmp_path, **{**base, **kw})
    assert not any(tmp_path.iterdir())                                     # nothing written


# ------------------------------------------------------------------------------ (b) projection pairs

def hat(ident, b):
    """A hand-made 'hair' occluder: a dark sphere over the forehead."""
    return {"cap": {"type": "sphere", "center": [0.0, 75.0, 60.0], "radius": 45.0,
                    "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.05, 0.03, 0.02]}}}}


def test_aligned_camera_renders_the_warped_frame():
    """Analytic: projecting through aligned_camera == warping the source projection by the transform."""
    src = camera.rig("thesis", width=200, height=150)["left/app"]
    lm = np.asarray(sf.landmarks(identities(1)[0], sf.one_hot("smile")), np.float64)
    px = np.asarray(camera.project(lm, src)[0], np.float64)
    T = align.ffhq_transform(px - 0.5, 64)
    cam = datasets.aligned_camera(src, T, 64)
    q = np.asarray(camera.project(lm, cam)[0], np.float64)
    np.testing.assert_allclose(q - 0.5, align.warp_points(px - 0.5, T), atol=2e-3)
    with pytest.raises(ValueError, match="similarity"):
        datasets.aligned_camera(src, np.diag([1.0, -1.0, 1.0]), 64)       # a reflection


@pytest.fixture(scope="module")
def pp_build(tmp_path_factory):
    root = tmp_path_factory.mktemp("pairs")
    res = datasets.projection_pairs(root, subjects=SUBJ, expressions=("smile",), views={"front": VIEWS["front"]},
                                    resolution=64, extras_fn=hat, **FAST)
    return root, res


def test_projection_pairs_alignment_and_masks(pp_build):
    root, res = pp_build
    assert res.rendered == ("0000/smile/front", "0001/smile/front")
    idents = identities(2)
    for s, name in enumerate(res.rendered):
        doc = json.loads((root / name / "alignment.json").read_text())
        im = {f: datasets.read_png(root / name / f)
              for f in ("complete.png", "skin.png", "mask.png", "complete_mask.png")}
        assert im["complete.png"].shape == im["skin.png"].shape == (64, 64, 3)
        assert im["mask.png"].shape == im["complete_mask.png"].shape == (64, 64)
        # the transform is FFHQ's, from the projected landmarks (independent recomputation)
        lm3 = np.asarray(sf.landmarks(idents[s], sf.one_hot("smile")), np.float64)
        px = np.asarray(camera.project(lm3, VIEWS["front"])[0], np.float64)
        T = align.ffhq_transform(px - 0.5, 64)
        np.testing.assert_allclose(doc["transform"], T, atol=1e-9)
        np.testing.assert_allclose(np.asarray(doc["inverse"]) @ T, np.eye(3), atol=1e-9)
        # the aligned skin mask is the source camera's skin mask warped by that transform
        r = skin.render(np.asarray(sf.face(idents[s], TOP.uv, sf.one_hot("smile")), np.float64), TOP.faces,
                        VIEWS["front"], albedo=0.5, envmap={"type": "constant"}, spp=4, irradiance_samples=2,
                        diffusion=False)
        warped = align.warp_image(r.mask.astype(np.float32), np.asarray(doc["transform"]), 64) > 0.5
        ours = im["mask.png"] > 127
        assert (warped & ours).sum() / (warped | ours).sum() > 0.95
        # the complete render's visible skin: the skin-only mask minus what the hat hides
        comp = im["complete_mask.png"] > 127
        assert comp.sum() < 0.9 * ours.sum() and (comp & ~ours).sum() <= 3
        hidden = ours & ~comp
        assert np.argwhere(hidden)[:, 0].mean() < 20                         # under the hat: the top rows
        low = slice(40, 64)
        assert np.abs(im["mask.png"][low].astype(int) - im["complete_mask.png"][low]).max() <= 2
        assert np.abs(im["complete.png"][hidden].astype(int) - im["skin.png"][hidden]).mean() > 20
        np.testing.assert_allclose(doc["landmarks_aligned"], align.warp_points(px - 0.5, T), atol=1e-9)


def test_projection_pairs_without_extras_and_bad_input(tmp_path):
    res = datasets.projection_pairs(tmp_path, subjects=[0], expressions=["neutral"], views={"front": VIEWS["front"]},
                                    resolution=64, **FAST)
    d = tmp_path / res.rendered[0]
    assert (d / "complete.png").read_bytes() == (d / "skin.png").read_bytes()
    assert (d / "complete_mask.png").read_bytes() == (d / "mask.png").read_bytes()
    for kw in ({"resolution": 100}, {"resolution": 32}, {"shard": (0, -1)}, {"extras_fn": 3}):
        with pytest.raises(ValueError):
            datasets.projection_pairs(tmp_path / "bad", **{**dict(subjects=[0], resolution=64, **FAST), **kw})


# ------------------------------------------------------------------------------------ (c) multi-view

def test_multiview_calibration_and_ground_truth(tmp_path):
    rig = camera.rig("thesis", width=48, height=48)
    views = {k: rig[k] for k in ("left/app", "right/app")}
    res = datasets.multiview(tmp_path, subjects=SUBJ, expressions=("neutral",), rig=views, resolution=None, **FAST)
    assert res.rendered == ("0000/neutral", "0001/neutral")
    cams = json.loads((tmp_path / "cameras.json").read_text())
    assert list(cams) == ["left_app", "right_app"]
    for stem, name in (("left_app", "left/app"), ("right_app", "right/app")):
        assert cams[stem]["name"] == name and cams[stem]["width"] == 48
        np.testing.assert_allclose(cams[stem]["K"], np.asarray(rig[name].K), rtol=1e-7)
        np.testing.assert_allclose(cams[stem]["world_to_camera"], np.asarray(rig[name].world_to_camera), atol=1e-6)
    topo = datasets.read_npz(tmp_path / "topology.npz")
    np.testing.assert_array_equal(topo["faces"], TOP.faces)
    idents = identities(2)
    for s, name in enumerate(res.rendered):
        geo = datasets.read_npz(tmp_path / name / "geometry.npz")
        np.testing.assert_array_equal(geo["verts"], np.asarray(sf.face(idents[s], TOP.uv, sf.one_hot("neutral"))))
        np.testing.assert_array_equal(geo["landmarks_ibug68"],
                                      np.asarray(sf.landmarks(idents[s], sf.one_hot("neutral"))))
        depth = datasets.read_npz(tmp_path / name / "depth.npz")
        for stem in cams:
            mask = datasets.read_png(tmp_path / name / f"{stem}_mask.png")
            assert datasets.read_png(tmp_path / name / f"{stem}.png").shape == (48, 48, 3)
            assert depth[stem].shape == (48, 48) and depth[stem].dtype == np.float32
            on = mask == 255
            # fully covered pixels see the head 600-780 mm away; uncovered ones see nothing
            assert on.sum() > 100 and np.all((depth[stem][on] > 600) & (depth[stem][on] < 780))
            assert (depth[stem][mask == 0] == 0).mean() > 0.95
        assert set(geo) == {"verts", "landmarks_ibug68"}
    with pytest.raises(ValueError, match="resolution"):
        datasets.multiview(tmp_path / "bad", subjects=[0], rig="thesis", resolution=0, **FAST)


def test_extras_names_record_partial_settings():
    """The manifest names an extras function with its bound settings, so datasets built with different
    settings (shell vs strand hair) are told apart."""
    import functools

    from facejax.synth import head
    assert datasets._fn_name(head.scene) == "facejax.synth.head.scene"
    assert datasets._fn_name(functools.partial(head.scene, hair="strands")) == "facejax.synth.head.scene(hair='strands')"
    assert datasets._fn_name(functools.partial(head.scene, hair="strands")) != datasets._fn_name(
        functools.partial(head.scene, hair="shell"))
