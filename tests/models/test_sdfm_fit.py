"""Code fitting (facejax.models.sdfm_fit): targets the model can reproduce exactly are recovered,
fixed codes stay fixed, a rigidly moved, subsampled scan is registered, bad input is rejected."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.models import sdfm, sdfm_fit
from facejax.synth import training_data

CFG = sdfm.Config(n_id=4, n_exp=8, n_layers=2, albedo=False)
V = 300


@pytest.fixture(scope="module")
def model():
    top = sf.topology.grid(20, 15)
    ds, _ = training_data.sdfm_dataset(jax.random.PRNGKey(0), top.uv, 3, albedo=False)
    params = sdfm.init(jax.random.PRNGKey(1), CFG, V)
    # An untrained decoder barely moves the mean; scale its output layer so that codes matter (mm-scale
    # differences), as they do in a trained model.
    params["dec"]["out"]["w"] = 10.0 * params["dec"]["out"]["w"]
    z_id = 0.8 * jax.random.normal(jax.random.PRNGKey(2), (CFG.n_id,))
    z_exp = sdfm.encode_expression(params, CFG, jnp.eye(24)[3])[0] + 0.3
    target, _ = sdfm.from_displacements(ds.normaliser, sdfm.decode(params, CFG, z_id, z_exp))
    return params, ds.normaliser, z_id, z_exp, np.asarray(target)


def test_fit_codes_recovers_a_reachable_target(model):
    params, norm, z_id, z_exp, target = model
    fit = sdfm_fit.fit_codes(params, CFG, norm, target, steps=400, lr=3e-2)
    start = float(np.linalg.norm(norm.mean_neutral - target, axis=-1).mean())
    assert float(fit.error_mm[0]) == pytest.approx(
        float(np.linalg.norm(np.asarray(sdfm.synthesize(params, CFG, norm, jnp.zeros(4), jnp.eye(24)[0])[0]) - target,
                             axis=-1).mean()), rel=1e-4)
    final = float(np.linalg.norm(np.asarray(fit.vertices) - target, axis=-1).mean())
    assert final == pytest.approx(float(fit.error_mm[-1]), rel=1e-3)
    assert final < 0.1 * float(fit.error_mm[0]) and final < 0.1 * start


def test_optimize_expression_code_keeps_identity(model):
    params, norm, z_id, z_exp, target = model
    fit = sdfm_fit.optimize_expression_code(params, CFG, norm, target, z_id, np.eye(24)[0], steps=1000, lr=3e-2)
    np.testing.assert_array_equal(np.asarray(fit.z_id), np.asarray(z_id))
    assert float(fit.error_mm[-1]) < 0.1 * float(fit.error_mm[0])
    # Zero weights on half the vertices: those vertices do not count in the reported error.
    w = np.zeros(V)
    w[:150] = 1.0
    part = sdfm_fit.optimize_expression_code(params, CFG, norm, target, z_id, np.eye(24)[0], steps=0, weights=w)
    pred = np.asarray(sdfm.decode(params, CFG, z_id, sdfm.encode_expression(params, CFG, np.eye(24)[0])[0]))
    err = np.linalg.norm(norm.mean_neutral + norm.sigma_geo * pred - target, axis=-1)
    assert float(part.error_mm[0]) == pytest.approx(err[:150].mean(), rel=1e-4)


def test_fit_scan_recovers_pose_and_shape(model):
    params, norm, z_id, z_exp, target = model
    R = Rotation.from_rotvec([0.02, -0.04, 0.01]).as_matrix()
    t = np.array([1.5, -2.0, 1.0])
    rng = np.random.default_rng(0)
    keep = rng.permutation(V)[:240]                     # a scan with holes: 20% of the surface missing
    scan = target[keep] @ R.T + t
    res = sdfm_fit.fit_scan(params, CFG, norm, scan, n_outer=6, steps=150, lr=3e-2)
    assert np.degrees(Rotation.from_matrix(res.R @ R.T).magnitude()) < 1.0
    assert np.linalg.norm(res.t - t) < 1.0
    on_scan = np.asarray(res.fit.vertices) @ res.R.T + res.t
    start = np.linalg.norm(norm.mean_neutral[keep] - target[keep], axis=-1).mean()
    assert np.linalg.norm(on_scan[keep] - scan, axis=-1).mean() < 0.25 * start
    assert res.error_mm[-1] <= res.error_mm[0]


def test_bad_input(model):
    params, norm, z_id, z_exp, target = model
    with pytest.raises(ValueError, match=r"\(300, 3\)"):
        sdfm_fit.fit_codes(params, CFG, norm, target[:299])
    with pytest.raises(ValueError, match="NaN"):
        sdfm_fit.fit_codes(params, CFG, norm, np.where(np.arange(V)[:, None] == 5, np.nan, target))
    with pytest.raises(ValueError, match="nothing to fit"):
        sdfm_fit.fit_codes(params, CFG, norm, target, fit_identity=False, fit_expression=False)
    with pytest.raises(ValueError, match="last axis of length 4"):
        sdfm_fit.fit_codes(params, CFG, norm, target, z_id=np.zeros(5))
    with pytest.raises(ValueError, match="weights"):
        sdfm_fit.fit_codes(params, CFG, norm, target, weights=np.zeros(V))
    with pytest.raises(ValueError, match="points"):
        sdfm_fit.fit_scan(params, CFG, norm, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="within"):
        sdfm_fit.fit_scan(params, CFG, norm, target + 1000.0)
