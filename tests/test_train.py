"""The training loop: convergence, exact resume, data parallelism, NaN guard, EMA, clipping, schedules."""

import json
import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax import io
from facejax.nn import dense
from facejax.train import (NonFiniteLossError, TrainConfig, make_schedule, shard_batch, train)

_R = np.random.RandomState(0)
X = _R.randn(32, 3).astype(np.float32)
W_TRUE = np.array([[1.0], [-2.0], [0.5]], np.float32)
B_TRUE = np.array([0.3], np.float32)
Y = X @ W_TRUE + B_TRUE


def linear_loss(params, batch, key):
    r = dense.apply(params, batch["x"]) - batch["y"]
    mse = jnp.mean(r ** 2)
    return mse, {"mse": mse, "max_abs": jnp.max(jnp.abs(r))}


def full_batch(step, key):
    return {"x": X, "y": Y}


def zeros_params():
    return {"w": jnp.zeros((3, 1)), "b": jnp.zeros((1,))}


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def _strip_time(records):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


def test_overfits_linear_regression():
    # Noise-free data, so the minimum is exactly (W_TRUE, B_TRUE) with zero loss.
    initial = float(np.mean(Y ** 2))  # loss at zero params, computed by hand
    r = train(linear_loss, zeros_params(), full_batch, TrainConfig(steps=300, lr=0.05, log_every=50))
    assert r.history[-1]["step"] == 300
    assert r.history[-1]["loss"] < 1e-3 * initial
    np.testing.assert_allclose(r.state.params["w"], W_TRUE, atol=1e-2)
    np.testing.assert_allclose(r.state.params["b"], B_TRUE, atol=1e-2)
    assert int(r.state.step) == 300
    assert [h["step"] for h in r.history] == [50, 100, 150, 200, 250, 300]


def noisy_loss(params, batch, key):
    """Uses the loss key (random example weights) so a wrong key on resume changes the result."""
    wts = jax.random.uniform(key, (batch["x"].shape[0], 1))
    r = dense.apply(params, batch["x"]) - batch["y"]
    return jnp.mean(wts * r ** 2), {"mean_w": jnp.mean(wts)}


def noisy_data(step, key):
    """Uses both the step and the data key."""
    noise = 0.1 * jax.random.normal(key, Y.shape)
    return {"x": X * (1.0 + 0.01 * step), "y": Y + noise}


_RESUME_CFG = dict(lr=0.05, log_every=1, ckpt_every=5, optimizer="adamw", weight_decay=1e-3,
                   clip_norm=5.0, ema_decay=0.9, seed=3)


def test_resume_reproduces_uninterrupted_run(tmp_path):
    full = train(noisy_loss, zeros_params(), noisy_data, TrainConfig(steps=20, **_RESUME_CFG))
    run = tmp_path / "run"
    first = train(noisy_loss, zeros_params(), noisy_data, TrainConfig(steps=10, **_RESUME_CFG), run_dir=run)
    assert first.checkpoint == io.checkpoint_path(run, 10)
    second = train(noisy_loss, zeros_params(), noisy_data, TrainConfig(steps=20, **_RESUME_CFG), run_dir=run)
    assert [h["step"] for h in second.history] == list(range(11, 21))
    assert _strip_time(second.history) == _strip_time(full.history[10:])
    for a, b in ((second.state.params, full.state.params), (second.state.ema_params, full.state.ema_params)):
        for x, y in zip(jax.tree.leaves(_np(a)), jax.tree.leaves(_np(b))):
            np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree.leaves(_np(second.state.opt_state)), jax.tree.leaves(_np(full.state.opt_state))):
        np.testing.assert_array_equal(x, y)
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in lines] == list(range(1, 21))
    assert second.checkpoint == io.checkpoint_path(run, 20)
    assert [s for s, _ in io.list_checkpoints(run)] == [10, 15, 20]  # keep=3


class _Crash(Exception):
    pass


def test_resume_after_crash_with_cosine_schedule(tmp_path):
    cfg = TrainConfig(steps=16, schedule="warmup_cosine", warmup_steps=3, **_RESUME_CFG)
    full = train(noisy_loss, zeros_params(), noisy_data, cfg)

    def crashing(step, key):
        if step == 13:
            raise _Crash  # a kill after steps 11..13 were logged but not checkpointed
        return noisy_data(step, key)

    run = tmp_path / "run"
    with pytest.raises(_Crash):
        train(noisy_loss, zeros_params(), crashing, cfg, run_dir=run)
    assert io.latest_checkpoint(run) == io.checkpoint_path(run, 10)
    resumed = train(noisy_loss, zeros_params(), noisy_data, cfg, run_dir=run)
    assert _strip_time(resumed.history) == _strip_time(full.history[10:])
    np.testing.assert_array_equal(resumed.state.params["w"], full.state.params["w"])
    # The stale records for steps 11..13 were rewound, not duplicated.
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in lines] == list(range(1, 17))


def test_resume_refuses_changed_config(tmp_path):
    run = tmp_path / "run"
    cfg = TrainConfig(steps=4, schedule="cosine", lr=0.1, log_every=1)
    train(linear_loss, zeros_params(), full_batch, cfg, run_dir=run)
    with pytest.raises(ValueError, match=r"config field 'lr'.*0\.2.*0\.1"):
        train(linear_loss, zeros_params(), full_batch, TrainConfig(steps=4, schedule="cosine", lr=0.2), run_dir=run)
    with pytest.raises(ValueError, match=r"'steps' \(the lr schedule depends on it\)"):
        train(linear_loss, zeros_params(), full_batch, TrainConfig(steps=8, schedule="cosine", lr=0.1), run_dir=run)
    with pytest.raises(ValueError, match="already holds checkpoint"):
        train(linear_loss, zeros_params(), full_batch, cfg, run_dir=run, resume=False)
    # Bookkeeping fields may change.
    r = train(linear_loss, zeros_params(), full_batch, TrainConfig(steps=4, schedule="cosine", lr=0.1, log_every=2),
              run_dir=run)
    assert r.history == [] and r.checkpoint == io.checkpoint_path(run, 4)


def test_iterable_data_resumes_by_skipping(tmp_path):
    batches = [noisy_data(s, jax.random.key(s)) for s in range(12)]
    cfg = dict(lr=0.05, log_every=1, optimizer="sgd")
    full = train(linear_loss, zeros_params(), batches, TrainConfig(steps=12, **cfg))
    run = tmp_path / "run"
    train(linear_loss, zeros_params(), batches, TrainConfig(steps=6, **cfg), run_dir=run)
    resumed = train(linear_loss, zeros_params(), iter(batches), TrainConfig(steps=12, **cfg), run_dir=run)
    np.testing.assert_array_equal(resumed.state.params["w"], full.state.params["w"])
    with pytest.raises(ValueError, match="ran out at step 3"):
        train(linear_loss, zeros_params(), batches[:3], TrainConfig(steps=5, **cfg))


_MULTI_DEVICE_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from facejax.train import TrainConfig, shard_batch, train
    from jax.sharding import Mesh

    assert jax.device_count() == 4, jax.devices()
    r = np.random.RandomState(1)
    X = r.randn(32, 3).astype(np.float32)
    Y = X @ np.array([[1.0], [-2.0], [0.5]], np.float32) + 0.3
    seen = []

    def loss_fn(p, b, key):
        # Called at trace time with the sharding the compiled step gives the batch.
        jax.debug.inspect_array_sharding(b["x"], callback=lambda s: seen.append(s))
        res = b["x"] @ p["w"] + p["b"] - b["y"]
        return jnp.mean(res ** 2), {}

    def data(step, key):
        i = (np.arange(16) + 16 * step) % 32  # a different half of the points each step
        return {"x": X[i], "y": Y[i]}

    cfg = TrainConfig(steps=25, lr=0.1, optimizer="sgd", log_every=1)
    p0 = {"w": jnp.zeros((3, 1)), "b": jnp.zeros((1,))}
    r4 = train(loss_fn, p0, data, cfg)
    assert len(seen) == 1 and seen[0].num_devices == 4 and not seen[0].is_fully_replicated, seen
    assert r4.state.params["w"].sharding.num_devices == 4
    assert r4.state.params["w"].sharding.is_fully_replicated
    r1 = train(loss_fn, p0, data, cfg, devices=jax.devices()[:1])
    assert seen[1].num_devices == 1, seen

    placed = shard_batch(data(0, None), Mesh(np.array(jax.devices()), ("data",)))
    assert sorted(s.data.shape for s in placed["x"].addressable_shards) == [(4, 3)] * 4
    try:
        train(loss_fn, p0, lambda s, k: {"x": X[:30], "y": Y[:30]}, cfg)
        raise AssertionError("no error for a batch of 30 on 4 devices")
    except ValueError as e:
        assert "leading dim 30" in str(e) and "4 devices" in str(e), e
    json.dump({"loss4": [h["loss"] for h in r4.history], "loss1": [h["loss"] for h in r1.history],
               "w4": np.asarray(r4.state.params["w"]).tolist(), "w1": np.asarray(r1.state.params["w"]).tolist()},
              sys.stdout)
""")


def test_data_parallel_four_host_devices_matches_one(tmp_path):
    script = tmp_path / "dp.py"
    script.write_text(_MULTI_DEVICE_SCRIPT)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=120,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    loss4, loss1 = np.array(out["loss4"]), np.array(out["loss1"])
    assert len(loss4) == 25 and loss1[-1] < 0.1 * loss1[0]
    # Not bit-exact: the 4-device step sums each shard first and then all-reduces, a different
    # float32 summation order than one device's; differences are a few ulp per step (~1e-7).
    np.testing.assert_allclose(loss4, loss1, rtol=1e-5)
    np.testing.assert_allclose(out["w4"], out["w1"], rtol=1e-5, atol=1e-6)


def test_nan_stops_and_keeps_last_good_checkpoint(tmp_path):
    def data(step, key):
        y = Y if step < 12 else np.full_like(Y, np.nan)  # update 13 (0-based step 12) goes bad
        return {"x": X, "y": y}

    run = tmp_path / "run"
    cfg = TrainConfig(steps=20, lr=0.05, log_every=1, ckpt_every=5)
    with pytest.raises(NonFiniteLossError, match=r"step 13 \(loss=nan.*last good checkpoint at .*step_00000010 was kept"
                       ) as err:
        train(linear_loss, zeros_params(), data, cfg, run_dir=run)
    assert err.value.step == 13 and math.isnan(err.value.loss)
    assert [s for s, _ in io.list_checkpoints(run)] == [5, 10]
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])  # strict JSON: NaN -> null
    assert last == {"step": 13, "loss": None, "grad_norm": None, "non_finite": True, "params_finite": False}
    assert io.latest_checkpoint(run) == io.checkpoint_path(run, 10)
    ck = io.load_checkpoint(io.checkpoint_path(run, 10), params_template=zeros_params())
    clean = train(linear_loss, zeros_params(), full_batch, TrainConfig(steps=10, lr=0.05, log_every=1, ckpt_every=5))
    np.testing.assert_array_equal(ck.params["w"], clean.state.params["w"])
    assert ck.step == 10


def test_non_finite_gradient_with_finite_loss_is_caught():
    def loss_fn(params, batch, key):
        mse, aux = linear_loss(params, batch, key)
        # sqrt(c * |w|^2): finite value 0 at c = 0 but gradient 0 * inf = nan.
        return mse + jnp.sqrt(batch["c"] * jnp.sum(params["w"] ** 2)), aux

    def data(step, key):
        return {"x": X, "y": Y, "c": np.float32(0.0 if step == 2 else 1.0)}

    p0 = {"w": jnp.ones((3, 1)), "b": jnp.zeros((1,))}
    with pytest.raises(NonFiniteLossError, match="step 3.*grad_norm=nan.*no checkpoint had been written") as err:
        train(loss_fn, p0, data, TrainConfig(steps=5, lr=0.01))
    assert np.isfinite(err.value.loss)


def test_ema_matches_hand_computed_average():
    c = np.array([[1.0], [-2.0], [3.0]], np.float32)

    def loss_fn(params, batch, key):  # constant gradient c for w, 0 for b
        return jnp.sum(params["w"] * batch["c"]) + 0.0 * jnp.sum(params["b"]), {}

    p0 = {"w": jnp.asarray([[0.5], [0.25], [-1.0]]), "b": jnp.zeros((1,))}
    lr, d = 0.1, 0.9
    r = train(loss_fn, p0, lambda s, k: {"c": c}, TrainConfig(steps=3, lr=lr, optimizer="sgd", ema_decay=d))
    w, ema = np.asarray(p0["w"]), np.asarray(p0["w"])
    for _ in range(3):
        w = w - lr * c
        ema = d * ema + (1 - d) * w
    np.testing.assert_allclose(r.state.params["w"], w, rtol=1e-6)
    np.testing.assert_allclose(r.state.ema_params["w"], ema, rtol=1e-6)
    # Sanity of the reference itself: ema lags the params.
    assert not np.allclose(ema, w)


@pytest.mark.parametrize("clip,g_scale", [(1.0, 1.0), (20.0, 1.0), (1.0, 0.01)])
def test_gradient_clipping_bounds_sgd_update(clip, g_scale):
    g = g_scale * np.array([[3.0], [4.0], [12.0]], np.float32)  # |g| = 13 * g_scale

    def loss_fn(params, batch, key):
        return jnp.sum(params["w"] * batch["g"]), {}

    lr = 0.5
    p0 = {"w": jnp.zeros((3, 1))}
    r = train(loss_fn, p0, lambda s, k: {"g": g}, TrainConfig(steps=1, lr=lr, optimizer="sgd", clip_norm=clip,
                                                              log_every=1))
    update = np.asarray(r.state.params["w"]) - 0.0
    gnorm = 13.0 * g_scale
    expected = -lr * g * min(1.0, clip / gnorm)
    np.testing.assert_allclose(update, expected, rtol=1e-6)
    assert np.linalg.norm(update) <= lr * clip * (1 + 1e-6)
    assert r.history[0]["grad_norm"] == pytest.approx(gnorm, rel=1e-6)  # logged before clipping


def test_schedules_match_formulas():
    lr, steps, warm, frac = 0.1, 20, 4, 0.05
    cos = make_schedule(TrainConfig(steps=steps, lr=lr, schedule="cosine", final_lr_frac=frac))
    wc = make_schedule(TrainConfig(steps=steps, lr=lr, schedule="warmup_cosine", warmup_steps=warm, final_lr_frac=frac))
    ex = make_schedule(TrainConfig(steps=steps, lr=lr, schedule="exponential", final_lr_frac=frac))
    const = make_schedule(TrainConfig(steps=steps, lr=lr))
    for t in range(steps + 1):
        c = lr * (frac + (1 - frac) * 0.5 * (1 + math.cos(math.pi * t / steps)))
        assert float(cos(t)) == pytest.approx(c, rel=1e-5)
        if t < warm:
            w = lr * t / warm
        else:
            w = lr * (frac + (1 - frac) * 0.5 * (1 + math.cos(math.pi * (t - warm) / (steps - warm))))
        assert float(wc(t)) == pytest.approx(w, rel=1e-5, abs=1e-9)
        assert float(ex(t)) == pytest.approx(lr * frac ** (t / steps), rel=1e-5)
        assert float(const(t)) == pytest.approx(lr, rel=1e-7)


def test_logged_lr_and_jsonl_and_eval_hook(tmp_path):
    cfg = TrainConfig(steps=10, lr=0.05, schedule="warmup_cosine", warmup_steps=2, log_every=5, eval_every=5)
    sched = make_schedule(cfg)
    calls = []

    def eval_fn(params, step):
        calls.append(step)
        r = np.asarray(params["w"]).T @ X.T + np.asarray(params["b"])[:, None] - Y.T  # independent numpy mse
        return {"mse": float(np.mean(r ** 2))}

    run = tmp_path / "run"
    r = train(linear_loss, zeros_params(), full_batch, cfg, run_dir=run, eval_fn=eval_fn)
    assert calls == [5, 10]
    assert [h["lr"] for h in r.history] == [pytest.approx(float(sched(n - 1))) for n in (5, 10)]
    assert r.history[0]["lr"] == pytest.approx(0.05 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 2 / 8))))
    final_mse = float(np.mean((X @ np.asarray(r.state.params["w"]) + np.asarray(r.state.params["b"]) - Y) ** 2))
    assert r.evals[-1]["eval"]["mse"] == pytest.approx(final_mse, rel=1e-5)
    assert set(r.history[0]["aux"]) == {"mse", "max_abs"}
    assert r.history[0]["aux"]["mse"] == r.history[0]["loss"]
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert [(ln["step"], "eval" in ln) for ln in lines] == [(5, False), (5, True), (10, False), (10, True)]
    assert all({"step", "loss", "lr", "grad_norm", "aux", "wall_time"} <= set(ln) for ln in lines if "eval" not in ln)


def test_config_validation():
    with pytest.raises(ValueError, match="schedule must be one of"):
        TrainConfig(schedule="linear")
    with pytest.raises(ValueError, match="optimizer must be one of"):
        TrainConfig(optimizer="lion")
    with pytest.raises(ValueError, match="use optimizer='adamw'"):
        TrainConfig(optimizer="adam", weight_decay=0.1)
    with pytest.raises(ValueError, match="warmup_cosine' needs warmup_steps"):
        TrainConfig(schedule="warmup_cosine")
    with pytest.raises(ValueError, match="clip_norm"):
        TrainConfig(clip_norm=0.0)
    with pytest.raises(ValueError, match="aux values must be scalars"):
        train(lambda p, b, k: (jnp.sum(p["w"]), {"v": p["w"]}), {"w": jnp.zeros(2)}, lambda s, k: {},
              TrainConfig(steps=1, log_every=1))


def test_shard_batch_one_device_keeps_values():
    from jax.sharding import Mesh
    mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
    placed = shard_batch({"x": X, "s": np.float32(2.0)}, mesh)
    np.testing.assert_array_equal(placed["x"], X)
    assert placed["s"].shape == ()


# ----------------------------------------------------------------------------- bad input and crashes


def test_resume_drops_a_metrics_line_cut_by_a_crash(tmp_path):
    cfg = TrainConfig(steps=10, lr=0.05, log_every=1, ckpt_every=5)
    whole = train(linear_loss, zeros_params(), full_batch, cfg, run_dir=tmp_path / "whole")
    run = tmp_path / "run"
    train(linear_loss, zeros_params(), full_batch, TrainConfig(steps=5, lr=0.05, log_every=1, ckpt_every=5),
          run_dir=run)
    log = run / "metrics.jsonl"
    log.write_text(log.read_text() + '{"step": 6, "loss": 0.1')           # the crash cut this record short
    r = train(linear_loss, zeros_params(), full_batch, cfg, run_dir=run)
    lines = [json.loads(ln) for ln in log.read_text().splitlines()]
    ref = [json.loads(ln) for ln in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    assert _strip_time(lines) == _strip_time(ref)
    for a, b in zip(jax.tree.leaves(r.state.params), jax.tree.leaves(whole.state.params)):
        np.testing.assert_array_equal(a, b)                             # resume is exact


def test_resume_names_a_corrupt_metrics_line(tmp_path):
    cfg = TrainConfig(steps=4, lr=0.05, log_every=1, ckpt_every=2)
    run = tmp_path / "run"
    train(linear_loss, zeros_params(), full_batch, TrainConfig(steps=2, lr=0.05, log_every=1, ckpt_every=2),
          run_dir=run)
    log = run / "metrics.jsonl"
    lines = log.read_text().splitlines()
    log.write_text("\n".join([lines[0], "garbage", *lines[1:]]) + "\n")
    with pytest.raises(ValueError, match=r"metrics.jsonl: line 2 is not a metrics record"):
        train(linear_loss, zeros_params(), full_batch, cfg, run_dir=run)


@pytest.mark.parametrize("field, value", [("lr", float("nan")), ("lr", float("inf")), ("lr", -1e-3),
                                          ("weight_decay", float("nan")), ("steps", "10"), ("steps", 2.5),
                                          ("seed", None), ("clip_norm", float("nan")), ("log_every", True)])
def test_config_rejects_bad_fields_at_construction(field, value):
    kwargs = {"optimizer": "adamw"} if field == "weight_decay" else {}
    with pytest.raises(ValueError, match=rf"{field}"):
        TrainConfig(**{field: value}, **kwargs)


def test_check_schedule_rejects_non_finite_and_negative_rates():
    from facejax.train import check_schedule
    check_schedule(lambda t: 1e-3 * (1.0 - t / 10), 10)                 # 1e-4 at the last step: fine
    with pytest.raises(ValueError, match="at step 5"):
        check_schedule(lambda t: jnp.where(t >= 5, jnp.nan, 1e-3), 10)
    with pytest.raises(ValueError, match="at step 9"):
        check_schedule(lambda t: 1e-3 * (0.85 - t / 10), 10)             # negative from step 9


def test_params_that_overflow_are_never_checkpointed_as_good(tmp_path):
    # An lr of 3e38 (finite in float32) keeps the loss and gradient of step 1 finite but
    # overflows the params to inf: the gradient at zero params, -2 X^T Y / n, exceeds 3.4e38 / 3e38.
    grad = 2 * X.T @ (-Y) / len(X)
    assert float(np.abs(grad).max()) * 3e38 > float(np.finfo(np.float32).max)     # in float64
    cfg = TrainConfig(steps=3, lr=3e38, optimizer="sgd", log_every=1, ckpt_every=1)
    run = tmp_path / "run"
    with pytest.raises(NonFiniteLossError, match="params are not finite") as err:
        train(linear_loss, zeros_params(), full_batch, cfg, run_dir=run)
    assert err.value.step == 1 and not err.value.params_finite and err.value.checkpoint is None
    assert io.list_checkpoints(run) == []


def test_bad_train_arguments_fail_before_step_0(tmp_path):
    calls = []

    def data(step, key):
        calls.append(step)
        return full_batch(step, key)

    for kwargs, msg in (({"keep": 0}, "keep must be"), ({"keep": -1}, "keep must be"),
                        ({"eval_fn": 3}, "eval_fn must be callable")):
        with pytest.raises(ValueError, match=msg):
            train(linear_loss, zeros_params(), data, TrainConfig(steps=5), run_dir=tmp_path / "r", **kwargs)
    with pytest.raises(ValueError, match="needs an eval_fn"):
        train(linear_loss, zeros_params(), data, TrainConfig(steps=5, eval_every=2))
    with pytest.raises(ValueError, match="data must be"):
        train(linear_loss, zeros_params(), 5, TrainConfig(steps=5))
    assert calls == []
