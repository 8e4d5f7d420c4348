"""Which half of the Shape Transformer limits its training on 2 CPU cores: the encoder or the decoder?

    python -m experiments.shape_transformer_decoder_probe --steps 600 --out out/experiments/st_probe
    python -m experiments.shape_transformer_decoder_probe --preset tiny --out out/experiments/st_probe_tiny

Two runs with the same data, steps, batch, points per shape and optimiser (those of
:mod:`experiments.shape_transformer`):

* ``autoencoder``: the whole model, encoder and decoder, trained end to end (the experiment's setting);
* ``decoder_pca_codes``: the decoder alone, given as its code each training shape's PCA-64 coefficients
  (whitened, fitted on the training offsets), the best 64-d linear code there is for these shapes.

If the decoder given near-perfect codes learns no faster than the autoencoder, the encoder's
information path (the shape-query token sees the other points only through XCA's channel attention)
is not what holds training back; the decoder's mapping from code and canonical position to offsets
is. Both are evaluated on held-out shapes with BatchNorm batch statistics over batches of ``batch``
held-out shapes (the same treatment for both), beside PCA-64's own reconstruction and the mean shape.
A third number, the decoder's training-batch loss with each shape's code replaced by another shape's,
checks that the decoder does use its code.

Writes ``results.json`` and ``results.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import shape_transformer as E
from facejax import train as _train
from facejax.models import pca
from facejax.models import shape_transformer as st

# SynthFaceDB, as docs/shape_transformer.md's probe table was made (the experiment's default is now ICT)
PRESETS = {"tiny": dict(E.PRESETS["tiny"], steps=12, face_model="synthfaces"),
           "default": dict(steps=600, face_model="synthfaces")}


def _decoder_loss(mcfg: st.Config):
    def loss_fn(params, batch, key):
        pred = st.decode(params, mcfg, batch["z"], batch["queries"], bn="batch")
        scale = jax.lax.stop_gradient(params["norm"]["offset_scale"])   # the normaliser is never trained
        return jnp.mean(jnp.square((pred - batch["targets"]) / scale)), {}
    return loss_fn


def _decoder_sampler(data: E.Data, codes: np.ndarray, batch: int, points: int):
    v = data.canonical.shape[0]

    def sample(step, key):
        k_shape, k_pts = jax.random.split(key)
        idx = np.asarray(jax.random.choice(k_shape, len(codes), (batch,)))
        dec = np.stack([np.asarray(jax.random.choice(k, v, (min(points, v),), replace=False))
                        for k in jax.random.split(k_pts, batch)])
        return {"z": codes[idx], "queries": data.canonical[dec],
                "targets": np.take_along_axis(data.train_offsets[idx], dec[..., None], 1)}
    return sample


def _batched(fn, n: int, batch: int):
    """Concatenate ``fn(idx)`` over index batches of ``batch`` covering ``range(n)``; the last batch is
    padded by repeating its final index (one compilation for every batch)."""
    out = []
    for i in range(0, n, batch):
        idx = np.arange(i, i + batch).clip(max=n - 1)
        out.append(np.asarray(fn(idx))[: min(batch, n - i)])
    return np.concatenate(out)


def run(cfg: E.Config, *, progress: bool = True) -> dict:
    data = E.load_data(cfg, progress=progress)
    mcfg = st.Config(width=cfg.width, code=cfg.width, lpi=cfg.lpi)     # as experiments.shape_transformer
    val = data.val_shapes[E._eval_idx(data, cfg)]
    val_off = val - data.canonical
    model = pca.fit_pca(data.train_offsets, mcfg.code)
    whitened = lambda off: np.asarray(pca.encode(model, off)) / model.stddev   # noqa: E731  unit variance codes
    codes = whitened(data.train_offsets).astype(np.float32)
    tcfg = _train.TrainConfig(steps=cfg.steps, lr=cfg.lr, warmup_steps=min(cfg.warmup, cfg.steps - 1), clip_norm=1.0,
                              batch_size=cfg.batch, log_every=max(cfg.steps // 10, 1), ckpt_every=10 ** 9,
                              seed=cfg.seed)
    err = lambda pred_off: float(np.linalg.norm(pred_off - val_off, axis=-1).mean())   # noqa: E731
    q = jnp.broadcast_to(data.canonical, (cfg.batch,) + data.canonical.shape)
    out = {"code": mcfg.code, "steps": cfg.steps, "lr": cfg.lr, "batch": cfg.batch,
           "decoder_points": cfg.decoder_points, "n_val_shapes": len(val), "mean_shape_mm": err(np.zeros_like(val_off)),
           "pca_reconstruction_mm": err(np.asarray(pca.reconstruct(model, val_off)))}

    # the whole autoencoder, as in experiments.shape_transformer
    params = st.init(jax.random.PRNGKey(cfg.seed), mcfg, data.normaliser)
    sampler = st.make_sampler(data.canonical, data.train_offsets, cfg.batch, encoder_points=data.encoder_idx,
                              decoder_points=min(cfg.decoder_points, data.canonical.shape[0]))
    t0 = time.perf_counter()
    res = _train.train(st.make_loss_fn(mcfg), params, sampler, tcfg, progress=progress)
    p = res.state.params
    enc = jax.jit(lambda idx: st.decode(p, mcfg, st.encode(p, mcfg, q, jnp.asarray(val_off)[idx], bn="batch"), q,
                                        bn="batch"))
    out["autoencoder"] = {"seconds": time.perf_counter() - t0, "val_mm": err(_batched(enc, len(val), cfg.batch)),
                          "loss_by_tenth": [h["loss"] for h in res.history]}

    # the decoder alone, given each shape's PCA code
    params = st.init(jax.random.PRNGKey(cfg.seed), mcfg, data.normaliser)
    sampler = _decoder_sampler(data, codes, cfg.batch, cfg.decoder_points)
    loss_fn = _decoder_loss(mcfg)
    t0 = time.perf_counter()
    res = _train.train(loss_fn, params, sampler, tcfg, progress=progress)
    p = res.state.params
    vz = jnp.asarray(whitened(val_off), jnp.float32)
    dec = jax.jit(lambda idx: st.decode(p, mcfg, vz[idx], q, bn="batch"))
    probe = jax.tree.map(jnp.asarray, sampler(0, jax.random.PRNGKey(cfg.seed + 7)))
    wrong = dict(probe, z=jnp.roll(probe["z"], 1, axis=0))
    out["decoder_pca_codes"] = {"seconds": time.perf_counter() - t0, "val_mm": err(_batched(dec, len(val), cfg.batch)),
                                "loss_by_tenth": [h["loss"] for h in res.history],
                                "probe_loss_own_codes": float(loss_fn(p, probe, None)[0]),
                                "probe_loss_other_shapes_codes": float(loss_fn(p, wrong, None)[0])}
    return out


def markdown(r: dict) -> str:
    ae, dc = r["autoencoder"], r["decoder_pca_codes"]
    fmt = lambda xs: ", ".join(f"{x:.3f}" for x in xs)   # noqa: E731
    return "\n".join([
        f"# Shape Transformer: encoder or decoder? ({r['steps']} steps, batch {r['batch']}, "
        f"{r['decoder_points']} decoder points, Adam {r['lr']:g})", "",
        f"Held-out shapes: {r['n_val_shapes']}; errors are mean per-vertex distances (mm).", "",
        "| run | held-out mean (mm) | seconds |", "|---|---|---|",
        f"| autoencoder (encoder + decoder) | {ae['val_mm']:.3f} | {ae['seconds']:.0f} |",
        f"| decoder alone, given PCA-{r['code']} codes | {dc['val_mm']:.3f} | {dc['seconds']:.0f} |",
        f"| PCA-{r['code']} reconstruction itself | {r['pca_reconstruction_mm']:.3f} | |",
        f"| mean shape | {r['mean_shape_mm']:.3f} | |", "",
        f"Training loss (normalised MSE) by tenth of the run: autoencoder {fmt(ae['loss_by_tenth'])}; "
        f"decoder with PCA codes {fmt(dc['loss_by_tenth'])}.", "",
        f"Decoder, one training batch: loss {dc['probe_loss_own_codes']:.3f} with each shape's own code, "
        f"{dc['probe_loss_other_shapes_codes']:.3f} with another shape's.", ""])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="default")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--out", default="out/experiments/st_probe")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    cfg = replace(E.Config(), **PRESETS[args.preset])
    if args.steps is not None:
        cfg = replace(cfg, steps=args.steps)
    r = run(cfg, progress=not args.no_progress)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(r, indent=1))
    (out / "results.md").write_text(markdown(r))
    print(markdown(r))
    return r


if __name__ == "__main__":
    main()
