"""The FaceWarehouse protocol of the SDFM (thesis Sec. 3.2.3, Fig. 3.4 left; Jiang et al. 2019).

Data: ``facejax.data.formats.load_facewarehouse`` gives ``verts`` (I, 47, V, 3), ``faces`` and ``tester``
(I,): every identity in the 47 FaceWarehouse expressions, ``shape_0`` neutral. Coordinates are used as
stored (``run_protocol``'s ``scale`` converts them to mm); errors are in those units times ``scale``.

Protocol. :func:`split` keeps the first 140 identities by tester number for training and the rest for
testing. The model is the geometry-only SDFM with a 75-d latent space, n_id = 50 and n_exp = 25
(:func:`config`), trained on one-hot blendweights over the 47 expressions (:func:`dataset`) with identity
augmentation (:func:`make_augmented_sampler`): half of every batch are synthetic identities
``alpha X_a + (1 - alpha) X_b`` of two training identities, one alpha ~ U(0, 1) for the neutral and the
expression. :func:`evaluate` predicts every test mesh from its subject's neutral and the expression's
one-hot, ``D(mu_id(neutral), mu_exp(e_j))``, Kabsch-aligns the prediction to the ground truth on the
evaluated vertices and reports the mean per-vertex Euclidean error over them, summarised by mean, median
and max over the meshes. :func:`run_protocol` does it all from the loaded dataset.
"""

from __future__ import annotations

import functools
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax import checks
from facejax import train as _train
from facejax.geometry import rigid
from facejax.models import sdfm
from facejax.models.pca import mean_vertex_error

__all__ = ["N_EXPRESSIONS", "N_TRAIN", "split", "config", "dataset", "make_augmented_sampler", "predict",
           "aligned_errors", "evaluate", "facewarehouse_eval", "run_protocol"]

N_EXPRESSIONS = 47   # FaceWarehouse's blendshapes per identity (data.formats.FW_EXPRESSIONS), shape_0 = neutral
N_TRAIN = 140                            # Jiang et al. 2019: identities 1-140 train, 141-150 test


def _check_verts(verts, name: str) -> np.ndarray:
    v = np.asarray(verts)
    if v.ndim != 4 or v.shape[1] != N_EXPRESSIONS or v.shape[-1] != 3:
        raise ValueError(f"{name} must be (I, {N_EXPRESSIONS}, V, 3) FaceWarehouse meshes, got shape {v.shape}")
    checks.finite(v, name)
    return v


# ---------------------------------------------------------------------------------------------- split

def split(data: dict, n_train: int = N_TRAIN) -> tuple[dict, dict]:
    """Train / test split of a loaded FaceWarehouse dict (``verts`` (I, 47, V, 3), ``faces``, ``tester``
    (I,)): the ``n_train`` identities with the smallest tester numbers train, the rest test. Each half is a
    dict with the same keys, identities ordered by tester number. Needs 2 <= n_train < I (two identities
    to interpolate between, at least one to test); small ``n_train`` serves small or partial datasets."""
    for key in ("verts", "faces", "tester"):
        if key not in data:
            raise ValueError(f"data must be the dict of load_facewarehouse with key {key!r}; "
                             f"found keys {sorted(data)}")
    verts = _check_verts(data["verts"], "data['verts']")
    tester = np.asarray(data["tester"])
    if tester.shape != (verts.shape[0],):
        raise ValueError(f"data['tester'] must have one number per identity ({verts.shape[0]}), "
                         f"got shape {tester.shape}")
    if len(np.unique(tester)) != len(tester):
        raise ValueError(f"data['tester'] holds repeated tester numbers: {tester.tolist()}")
    n_train = checks.integer(n_train, "n_train", 2)
    I = verts.shape[0]
    if I <= n_train:
        raise ValueError(f"the protocol needs more than n_train={n_train} identities ({n_train} to train, at "
                         f"least 1 to test), found {I}; pass a smaller n_train for a small dataset")
    order = np.argsort(tester, kind="stable")
    tr, te = order[:n_train], order[n_train:]
    part = lambda idx: {"verts": verts[idx], "faces": data["faces"], "tester": tester[idx]}  # noqa: E731
    return part(tr), part(te)


# ----------------------------------------------------------------------------------- model and data

def config(n_verts: int, **overrides) -> sdfm.Config:
    """The geometry-only SDFM of the protocol: 75-d latent space as n_id = 50 + n_exp = 25 (Jiang et al.'s
    split, as in their code), n_blend = 47 one-hot expressions, albedo = False; ``overrides`` replace other
    Config fields (e.g. ``kl_weight=1e-5`` as in Jiang et al.'s code). The Config does not depend on V;
    ``n_verts`` (the mesh's vertex count, for ``sdfm.init``) is checked here (>= 3, as Kabsch alignment
    needs) so a wrong count fails early."""
    checks.integer(n_verts, "n_verts", 3)
    fields = {"n_id": 50, "n_exp": 25, "n_blend": N_EXPRESSIONS, "albedo": False}
    clash = sorted(set(overrides) & set(fields))
    if clash:
        raise ValueError(f"{clash} are fixed by the FaceWarehouse protocol and cannot be overridden")
    return sdfm.Config(**fields, **overrides)


def dataset(train_verts: Float[Array, "I 47 V 3"]) -> sdfm.Dataset:
    """Geometry-only SDFM training set of the training identities (I, 47, V, 3): one sample per identity
    and expression with one-hot blendweights e_j (47,), R = mean training neutral (sdfm.build_dataset)."""
    return sdfm.build_dataset(_check_verts(train_verts, "train_verts"))


def make_augmented_sampler(ds: sdfm.Dataset, train_verts: Float[Array, "I 47 V 3"], batch_size: int):
    """``data(step, key) -> batch`` for :func:`facejax.train.train` with identity augmentation (after Jiang et al.).

    The batch holds exactly the keys ``sdfm.loss`` reads for a geometry-only model: ``x_id`` (B, V, 3),
    ``b`` (B, 47), ``target`` (B, V, 3), normalised with ``ds.normaliser``. The first ``B - B // 2`` rows are
    real samples drawn uniformly with replacement from ``ds``; the last ``B // 2`` are synthetic: identities
    a != b drawn uniformly, alpha ~ U(0, 1), expression j uniform over the 47, and neutral / target the
    meshes ``alpha X_a + (1 - alpha) X_b`` (the same alpha for both), normalised (drawn by
    :func:`sdfm.make_sampler` with ``mix``, which mixes the normalised meshes: the same thing). ``train_verts`` (I, 47, V, 3) must be the meshes ``ds`` was built from.
    The batch depends only on ``key``.
    """
    verts = _check_verts(train_verts, "train_verts").astype(np.float64)
    I, _, V, _ = verts.shape
    if ds.identity_inputs.shape[-1] != 3:
        raise ValueError("the augmented sampler builds geometry-only batches; got an XYZRGB dataset "
                         f"(identity_inputs {ds.identity_inputs.shape})")
    if ds.identity_inputs.shape != (I, V, 3) or ds.b.shape[-1] != N_EXPRESSIONS:
        raise ValueError(f"train_verts {verts.shape} do not match the dataset (identity inputs "
                         f"{ds.identity_inputs.shape}, blendweights {ds.b.shape})")
    # The cheap guard against passing meshes other than the ones ds was built from.
    if not np.allclose(np.asarray(sdfm.to_displacements(ds.normaliser, verts[:, 0])), ds.identity_inputs,
                       rtol=1e-4, atol=1e-4):
        raise ValueError("train_verts are not the meshes the dataset was built from (their neutrals differ)")
    if I < 2:
        raise ValueError(f"synthetic identities need at least 2 training identities, got {I}")
    batch_size = checks.integer(batch_size, "batch_size", 2)
    # sdfm's sampler mixes normalised displacements, which equals normalising the mixed meshes (the
    # normalisation is affine); only the keys a geometry-only loss reads are kept.
    sample = sdfm.make_sampler(ds, batch_size, mix=(batch_size // 2) / batch_size)

    def data(step, key):
        out = sample(step, key)
        return {k: out[k] for k in ("x_id", "b", "target")}
    return data


# ------------------------------------------------------------------------------------------ evaluation

def predict(params: dict, cfg: sdfm.Config, norm: sdfm.Normaliser, neutrals: Float[Array, "I V 3"]
            ) -> Float[Array, "I 47 V 3"]:
    """``D(mu_id(neutral), mu_exp(e_j))`` for every neutral (I, V, 3) and expression j: meshes (I, 47, V, 3)."""
    if cfg.albedo or cfg.n_blend != N_EXPRESSIONS:
        raise ValueError(f"need a geometry-only model with n_blend={N_EXPRESSIONS} (see config), got "
                         f"albedo={cfg.albedo}, n_blend={cfg.n_blend}")
    x_id = sdfm.to_displacements(norm, neutrals)          # host-side checks and normalising, then one jit
    if x_id.ndim != 3:
        raise ValueError(f"neutrals must be (I, V, 3), got shape {np.shape(neutrals)}")
    return _predict(params, cfg, norm, x_id)


@functools.partial(jax.jit, static_argnums=1)
def _predict(params, cfg, norm, x_id):
    mu_id = sdfm.encode_identity(params, cfg, x_id)[0]                                     # (I, n_id)
    mu_exp = sdfm.encode_expression(params, cfg, jnp.eye(N_EXPRESSIONS))[0]               # (47, n_exp)
    return sdfm.from_displacements(norm, sdfm.decode(params, cfg, mu_id[:, None], mu_exp[None]))[0]


@jax.jit
@jax.vmap
def _align(p, g):
    R, t = rigid.kabsch(p, g)
    return rigid.apply(R, t, p)


def aligned_errors(pred: Float[Array, "... V 3"], gt: Float[Array, "... V 3"],
                   vertex_mask: Float[Array, "V"] | None = None) -> Float[Array, "..."]:
    """Per-mesh error (...,) after rigid alignment: each predicted mesh is Kabsch-aligned (rotation and
    translation) to its ground truth on the ``vertex_mask`` vertices (V,) bool (default all), then the mean
    per-vertex Euclidean distance over those vertices is taken (Jiang et al.'s measurement)."""
    pred, gt = jnp.asarray(pred, jnp.float32), jnp.asarray(gt, jnp.float32)
    if pred.shape != gt.shape or pred.ndim < 2 or pred.shape[-1] != 3:
        raise ValueError(f"pred and gt must have the same shape (..., V, 3), got {pred.shape} and {gt.shape}")
    V = pred.shape[-2]
    m = np.ones(V, bool) if vertex_mask is None else np.asarray(vertex_mask)
    if m.shape != (V,) or m.dtype != bool:
        raise ValueError(f"vertex_mask must be a boolean array of shape ({V},), got {m.dtype} {m.shape}")
    if m.sum() < 3:
        raise ValueError(f"vertex_mask must select at least 3 vertices for the alignment, got {int(m.sum())}")
    for name, x in (("pred", pred), ("gt", gt)):
        if not bool(jnp.all(jnp.isfinite(x))):
            raise ValueError(f"{name} contains NaN or inf")
    lead = pred.shape[:-2]
    p, g = pred[..., m, :].reshape(-1, int(m.sum()), 3), gt[..., m, :].reshape(-1, int(m.sum()), 3)
    # Non-degenerate points are checked once here, since value checks are skipped under vmap.
    rigid.check_correspondences(g[0], g[0])
    aligned = _align(p, g)
    return mean_vertex_error(aligned, g).reshape(lead)


def evaluate(params: dict, cfg: sdfm.Config, norm: sdfm.Normaliser, test_verts: Float[Array, "I 47 V 3"],
             vertex_mask: Float[Array, "V"] | None = None) -> dict:
    """The protocol's metric on test identities (I, 47, V, 3): predict every mesh from its subject's neutral
    and the one-hot of its expression (:func:`predict`), then :func:`aligned_errors` over the
    ``vertex_mask`` (V,) bool vertices (Jiang et al.: the 11,510 front vertices; default all). Returns
    ``{"mean", "median", "max"}`` floats over the I * 47 meshes and ``"per_mesh"`` (I, 47) numpy."""
    test = _check_verts(test_verts, "test_verts")
    pred = predict(params, cfg, norm, test[:, 0])
    err = np.asarray(aligned_errors(pred, test, vertex_mask), np.float64)
    return {"mean": float(err.mean()), "median": float(np.median(err)), "max": float(err.max()), "per_mesh": err}


def facewarehouse_eval(params: dict, cfg: sdfm.Config, norm: sdfm.Normaliser, data: dict, n_train: int = N_TRAIN,
                       vertex_mask: Float[Array, "V"] | None = None) -> dict:
    """``facewarehouse_eval``: :func:`evaluate` on the test identities of ``split(data, n_train)``."""
    return evaluate(params, cfg, norm, split(data, n_train)[1]["verts"], vertex_mask)


def run_protocol(data: dict, steps: int, *, n_train: int = N_TRAIN, batch_size: int = 32, seed: int = 0,
                 scale: float = 1.0, vertex_mask: Float[Array, "V"] | None = None, log_every: int = 100,
                 progress: bool | None = None, run_dir=None, **config_overrides) -> dict:
    """Split FaceWarehouse ``data`` (the dict of ``facejax.data.formats.load_facewarehouse(root)``: ``verts``
    (I, 47, V, 3), ``faces``, ``tester`` (I,); the model layer loads no files), train the
    protocol's SDFM for ``steps`` Adam updates at ``cfg.lr`` (5e-4) on augmented batches of ``batch_size``,
    and evaluate it on the test identities.

    ``scale`` multiplies the stored coordinates (use it to get mm); ``vertex_mask`` (V,) bool selects the
    evaluated vertices; ``config_overrides`` go to :func:`config`; ``run_dir``, ``progress``, ``log_every``
    go to :func:`facejax.train.train`. Returns :func:`evaluate`'s dict plus ``"params"``, ``"config"``,
    ``"normaliser"``, ``"history"`` (training records) and ``"tester_train"`` / ``"tester_test"`` (numbers).
    """
    steps = checks.integer(steps, "steps", 1)
    if not (isinstance(scale, numbers.Real) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
    if not (isinstance(data, dict) and {"verts", "tester"} <= data.keys()):
        raise ValueError("data must be the dict of facejax.data.formats.load_facewarehouse(root) (verts, faces, "
                         f"tester), got {type(data).__name__}")
    data = dict(data, verts=data["verts"].astype(np.float64) * float(scale))
    tr, te = split(data, n_train)
    V = tr["verts"].shape[2]
    cfg = config(V, **config_overrides)
    ds = dataset(tr["verts"])
    params = sdfm.init(jax.random.PRNGKey(seed), cfg, V)
    tcfg = _train.TrainConfig(steps=steps, batch_size=batch_size, lr=cfg.lr, seed=seed, log_every=log_every)
    res = _train.train(sdfm.make_loss_fn(cfg), params, make_augmented_sampler(ds, tr["verts"], batch_size), tcfg,
                       run_dir=run_dir, progress=progress)
    out = evaluate(res.state.params, cfg, ds.normaliser, te["verts"], vertex_mask)
    out.update(params=res.state.params, config=cfg, normaliser=ds.normaliser, history=res.history,
               tester_train=tr["tester"], tester_test=te["tester"])
    return out
