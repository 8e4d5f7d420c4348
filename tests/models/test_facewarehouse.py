"""Tests of the FaceWarehouse protocol (facejax.models.facewarehouse, thesis Sec. 3.2.3) on a tiny fake
dataset written in the real folder layout."""

import jax
import numpy as np
import pytest
import scipy.stats
from scipy.spatial.transform import Rotation

from facejax.data import formats
from facejax.models import facewarehouse as fw
from facejax.models import sdfm

NX, NY = 7, 6
V = NX * NY                                   # 42 vertices
TESTERS = [5, 1, 12, 2, 7, 3, 9, 4]            # written in this order, on purpose not sorted
N_TRAIN = 6


def grid_mesh():
    x, y = np.meshgrid(np.linspace(-40, 40, NX), np.linspace(-50, 50, NY))
    x, y = x.ravel(), y.ravel()
    base = np.stack([x, y, 30 * np.exp(-(x ** 2 + y ** 2) / 2000)], -1)        # a face-sized bump, mm
    idx = np.arange(V).reshape(NY, NX)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return base, np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).astype(np.int32)


def fake_identities(seed=0):
    """(I, 47, V, 3) mm from a random linear model: 3 identity directions, 47 expression deltas (0 =
    neutral) scaled per identity, so expressions differ between identities."""
    rng = np.random.default_rng(seed)
    base, faces = grid_mesh()
    U = rng.normal(size=(3, V, 3)) * 4
    E = rng.normal(size=(47, V, 3)) * 2
    E[0] = 0
    a = rng.normal(size=(len(TESTERS), 3))
    verts = base + np.einsum("ik,kvc->ivc", a, U)[:, None] + (1 + 0.3 * a[:, :1, None, None]) * E
    return verts.astype(np.float32), faces


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    root = tmp_path_factory.mktemp("facewarehouse")
    verts, faces = fake_identities()
    for i, t in enumerate(TESTERS):
        folder = root / f"Tester_{t}" / "Blendshape"
        folder.mkdir(parents=True)
        for j in range(47):
            formats.write_mesh(folder / f"shape_{j}.obj", verts[i, j], faces)
    by_tester = {t: verts[i] for i, t in enumerate(TESTERS)}
    return root, by_tester, formats.load_facewarehouse(root)


@pytest.fixture(scope="module")
def protocol(fake):
    """The end-to-end protocol on the fake data: 150 Adam steps of the 75-d model (~10 s with compiles)."""
    return fw.run_protocol(fake[2], 150, n_train=N_TRAIN, batch_size=16, progress=False, log_every=50)


def scipy_aligned_error(p, g):
    """Reference: rigidly align p (n, 3) to g (n, 3) with scipy's Wahba solver on centred points, then the
    mean vertex distance."""
    pc, gc = p - p.mean(0), g - g.mean(0)
    rot, _ = Rotation.align_vectors(gc, pc)
    return np.mean(np.linalg.norm(rot.apply(pc) + g.mean(0) - g, axis=-1))


def test_load_and_split(fake):
    root, by_tester, data = fake
    assert data["verts"].shape == (8, 47, V, 3)
    tr, te = fw.split(data, N_TRAIN)
    np.testing.assert_array_equal(tr["tester"], [1, 2, 3, 4, 5, 7])
    np.testing.assert_array_equal(te["tester"], [9, 12])
    for part in (tr, te):
        for row, t in zip(part["verts"], part["tester"]):
            np.testing.assert_array_equal(row, by_tester[t])
        np.testing.assert_array_equal(part["faces"], data["faces"])
    # The split goes by tester number, not by the order of the dict.
    perm = np.array([3, 0, 7, 5, 1, 6, 2, 4])
    shuffled = dict(data, verts=data["verts"][perm], tester=data["tester"][perm])
    tr2, te2 = fw.split(shuffled, N_TRAIN)
    np.testing.assert_array_equal(tr2["verts"], tr["verts"])
    np.testing.assert_array_equal(te2["tester"], [9, 12])


def test_split_errors(fake):
    data = fake[2]
    with pytest.raises(ValueError, match="more than n_train=140 identities.*found 8"):
        fw.split(data)
    with pytest.raises(ValueError, match="more than n_train=8"):
        fw.split(data, 8)
    with pytest.raises(ValueError, match="n_train must be an integer >= 2"):
        fw.split(data, 1)
    with pytest.raises(ValueError, match="'tester'"):
        fw.split({"verts": data["verts"], "faces": data["faces"]}, 3)
    with pytest.raises(ValueError, match="47"):
        fw.split(dict(data, verts=data["verts"][:, :40]), 3)
    with pytest.raises(ValueError, match="repeated"):
        fw.split(dict(data, tester=np.array([1, 1, 2, 3, 4, 5, 6, 7])), 3)


def test_config_and_dataset(fake):
    cfg = fw.config(V)
    assert (cfg.n_id, cfg.n_exp, cfg.n_id + cfg.n_exp, cfg.n_blend, cfg.albedo, cfg.lr) == (50, 25, 75, 47, False,
                                                                                            5e-4)
    assert fw.config(V, kl_weight=1e-5).kl_weight == 1e-5
    with pytest.raises(ValueError, match="fixed by the FaceWarehouse protocol"):
        fw.config(V, n_id=10)
    with pytest.raises(ValueError, match="n_verts"):
        fw.config(2)
    tr, _ = fw.split(fake[2], N_TRAIN)
    ds = fw.dataset(tr["verts"])
    assert ds.target.shape == (N_TRAIN * 47, V, 3) and ds.identity_inputs.shape == (N_TRAIN, V, 3)
    np.testing.assert_array_equal(ds.b, np.tile(np.eye(47), (N_TRAIN, 1)))
    R = tr["verts"][:, 0].astype(np.float64).mean(0)
    np.testing.assert_allclose(ds.normaliser.mean_neutral, R, atol=1e-4)
    sigma = np.std(tr["verts"].astype(np.float64) - R)
    np.testing.assert_allclose(ds.target.reshape(N_TRAIN, 47, V, 3), (tr["verts"] - R) / sigma, atol=1e-5)


def _recover_pair(x, D):
    """The pair (a, b) and alpha with x = alpha D_a + (1 - alpha) D_b, by brute force over all pairs."""
    best = None
    for a in range(len(D)):
        for b in range(len(D)):
            if a == b:
                continue
            u = (D[a] - D[b]).ravel()
            alpha = float(np.dot((x - D[b]).ravel(), u) / np.dot(u, u))
            res = np.abs(x - (alpha * D[a] + (1 - alpha) * D[b])).max()
            if best is None or res < best[0]:
                best = (res, a, b, alpha)
    return best


def test_augmented_sampler_convex_combinations(fake):
    tr, _ = fw.split(fake[2], N_TRAIN)
    ds = fw.dataset(tr["verts"])
    data = fw.make_augmented_sampler(ds, tr["verts"], 10)
    # Normalised meshes of the training identities, computed here from millimetres.
    R, s = ds.normaliser.mean_neutral.astype(np.float64), ds.normaliser.sigma_geo
    T = (tr["verts"].astype(np.float64) - R) / s                               # (I, 47, V, 3)
    batch = data(0, jax.random.PRNGKey(3))
    assert set(batch) == {"x_id", "b", "target"}                             # exactly what sdfm.loss reads
    assert batch["x_id"].shape == batch["target"].shape == (10, V, 3) and batch["b"].shape == (10, 47)
    np.testing.assert_array_equal(batch["b"].sum(1), 1.0)
    assert set(np.unique(batch["b"])) == {0.0, 1.0}
    # Real half: a training identity's neutral and one of its own meshes.
    for x, b, t in zip(batch["x_id"][:5], batch["b"][:5], batch["target"][:5]):
        i = int(np.argmin(np.abs(T[:, 0] - x).max((1, 2))))
        np.testing.assert_allclose(x, T[i, 0], atol=1e-5)
        np.testing.assert_allclose(t, T[i, int(np.argmax(b))], atol=1e-5)
    # Synthetic half: alpha and the pair recovered from the neutral alone must also explain the target.
    alphas = []
    for step in range(40):
        batch = data(step, jax.random.PRNGKey(100 + step))
        for x, b, t in zip(batch["x_id"][5:], batch["b"][5:], batch["target"][5:]):
            res, a, bb, alpha = _recover_pair(x, T[:, 0])
            assert res < 1e-5 and 0.0 <= alpha <= 1.0
            j = int(np.argmax(b))
            np.testing.assert_allclose(t, alpha * T[a, j] + (1 - alpha) * T[bb, j], atol=1e-5)
            alphas.append(alpha)
    # alpha ~ U(0, 1) (200 draws; deterministic keys).
    assert scipy.stats.kstest(alphas, "uniform").pvalue > 0.01
    # Determined by the key alone.
    again = data(7, jax.random.PRNGKey(3))
    first = data(0, jax.random.PRNGKey(3))
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])
    assert not np.array_equal(first["x_id"], data(0, jax.random.PRNGKey(4))["x_id"])
    with pytest.raises(ValueError, match="batch_size"):
        fw.make_augmented_sampler(ds, tr["verts"], 1)
    with pytest.raises(ValueError, match="not the meshes"):
        fw.make_augmented_sampler(ds, tr["verts"][::-1], 10)


def test_aligned_errors_match_scipy():
    rng = np.random.default_rng(1)
    g = rng.normal(size=(3, V, 3)) * 30
    rot = Rotation.random(3, random_state=2)
    moved = np.stack([rot[i].apply(g[i]) for i in range(3)]) + rng.normal(size=(3, 1, 3)) * 50
    # A pure rigid motion of the ground truth costs nothing (float32: ~1e-5 of ~100 mm).
    np.testing.assert_allclose(fw.aligned_errors(moved, g), 0.0, atol=1e-3)
    noisy = moved + rng.normal(size=moved.shape) * 2
    want = [scipy_aligned_error(noisy[i], g[i]) for i in range(3)]
    np.testing.assert_allclose(fw.aligned_errors(noisy, g), want, rtol=1e-4)
    # With a mask, only the masked vertices are aligned and measured; the others may be anything.
    mask = rng.random(V) < 0.6
    wild = noisy.copy()
    wild[:, ~mask] += 1e3
    want = [scipy_aligned_error(noisy[i, mask], g[i, mask]) for i in range(3)]
    np.testing.assert_allclose(fw.aligned_errors(wild, g, mask), want, rtol=1e-4)
    np.testing.assert_allclose(fw.aligned_errors(wild.reshape(1, 3, V, 3), g.reshape(1, 3, V, 3), mask), [want],
                               rtol=1e-4)
    with pytest.raises(ValueError, match="boolean"):
        fw.aligned_errors(noisy, g, mask.astype(int))
    with pytest.raises(ValueError, match="at least 3"):
        fw.aligned_errors(noisy, g, np.arange(V) < 2)
    with pytest.raises(ValueError, match="same shape"):
        fw.aligned_errors(noisy, g[:2])


def test_evaluate_equals_hand_computation(fake, protocol):
    data = fake[2]
    tr, te = fw.split(data, N_TRAIN)
    ds = fw.dataset(tr["verts"])
    cfg, params = protocol["config"], protocol["params"]
    np.testing.assert_allclose(protocol["normaliser"].mean_neutral, ds.normaliser.mean_neutral, atol=1e-5)
    # Move the test subjects rigidly so that the alignment matters.
    rot = Rotation.from_rotvec([0.2, -0.3, 0.1])
    test = rot.apply(te["verts"].reshape(-1, 3)).reshape(te["verts"].shape) + [5.0, -3.0, 8.0]
    mask = np.arange(V) % 3 != 0
    got = fw.evaluate(params, cfg, ds.normaliser, test, mask)
    # Hand computation: each subject's code through the public sdfm API, its 47 one-hot expressions
    # decoded with sdfm.synthesize, every mesh aligned with scipy.
    want = np.zeros((2, 47))
    for i in range(2):
        z = sdfm.identity_code(params, cfg, ds.normaliser, test[i, 0])
        pred = np.asarray(sdfm.synthesize(params, cfg, ds.normaliser, z, np.eye(47))[0], np.float64)
        for j in range(47):
            want[i, j] = scipy_aligned_error(pred[j][mask], test[i, j][mask])
    assert got["per_mesh"].shape == (2, 47)
    np.testing.assert_allclose(got["per_mesh"], want, rtol=1e-4)
    assert got["mean"] == pytest.approx(want.mean(), rel=1e-4)
    assert got["median"] == pytest.approx(np.median(want), rel=1e-4)
    assert got["max"] == pytest.approx(want.max(), rel=1e-4)
    # facewarehouse_eval is evaluate on the split's test part.
    direct = fw.evaluate(params, cfg, ds.normaliser, te["verts"])
    np.testing.assert_allclose(fw.facewarehouse_eval(params, cfg, ds.normaliser, data, N_TRAIN)["per_mesh"],
                               direct["per_mesh"], rtol=1e-6)
    with pytest.raises(ValueError, match="geometry-only"):
        fw.evaluate(params, sdfm.Config(n_id=50, n_exp=25, n_blend=47), ds.normaliser, test)


def test_run_protocol_trains_and_beats_mean_shape(fake, protocol):
    root, _, data = fake
    res = protocol
    np.testing.assert_array_equal(res["tester_test"], [9, 12])
    err = res["per_mesh"]
    assert err.shape == (2, 47)
    assert res["mean"] == pytest.approx(err.mean()) and res["max"] == pytest.approx(err.max())
    assert res["history"][-1]["step"] == 150 and res["history"][-1]["loss"] < res["history"][0]["loss"]
    # Baselines computed here with scipy alignment: the training mean neutral for every mesh, and the
    # (stronger) training mean of each expression.
    tr, te = fw.split(data, N_TRAIN)
    mean_neutral = tr["verts"][:, 0].mean(0)
    mean_expr = tr["verts"].mean(0)
    base_neutral = np.mean([scipy_aligned_error(mean_neutral, te["verts"][i, j]) for i in range(2) for j in range(47)])
    base_expr = np.mean([scipy_aligned_error(mean_expr[j], te["verts"][i, j]) for i in range(2) for j in range(47)])
    print(f"run_protocol: {res['mean']:.3f} mm; per-expression mean {base_expr:.3f}, mean neutral {base_neutral:.3f}")
    assert res["mean"] < base_expr < base_neutral, (res["mean"], base_expr, base_neutral)
    with pytest.raises(ValueError, match="scale"):
        fw.run_protocol(data, 1, n_train=N_TRAIN, scale=0.0)
