"""The generic training loop: optax, data parallel over local devices, checkpoints and resume.

A model supplies a pure ``loss_fn(params, batch, key) -> (loss, aux)`` (scalar loss, dict of scalar
aux values). ``train`` runs it under one jitted step.

Determinism. The per-step key is ``k_s = fold_in(PRNGKey(cfg.seed), s)`` for the 0-based update
index ``s``; it is split into a data key and a loss key. A run resumed from a checkpoint at step
``n`` therefore draws exactly the keys, and (with a ``data(step, key)`` function) the batches, of an
uninterrupted run, and reproduces it bit for bit on the same devices. An iterable ``data`` is
re-iterated from the start on resume and its first ``n`` batches are skipped, which is equally
exact only if iterating it again yields the same sequence.

Step numbering. ``TrainState.step`` counts finished updates. A metric record with ``"step": n``
describes the update that produced state ``n`` (it used lr = schedule(n - 1)); the checkpoint
``step_0000000n`` holds that state.

Data parallelism. Batches are placed with ``NamedSharding(mesh, P("data"))`` over a 1-d mesh of
``devices`` (default ``jax.devices()``); the state is replicated. The step function is unchanged:
XLA's SPMD partitioner splits the batch work and inserts the gradient all-reduce.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Int, Key
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm.auto import tqdm

from facejax import io

__all__ = ["TrainConfig", "TrainState", "TrainResult", "NonFiniteLossError", "make_schedule", "check_schedule",
           "make_optimizer", "make_step", "init_state", "shard_batch", "train"]

_SCHEDULES = ("constant", "cosine", "warmup_cosine", "exponential")
_OPTIMIZERS = ("adam", "adamw", "sgd")
# Config fields that change only bookkeeping; a resumed run may change them freely.
_BOOKKEEPING = ("log_every", "eval_every", "ckpt_every")
METRICS_FILE = "metrics.jsonl"
_NUMBER = (int, float)
# (field, accepted types, None allowed): checked before anything else, so a bad value fails at once.
_FIELD_TYPES = (("steps", (int,), False), ("batch_size", (int,), True), ("lr", _NUMBER, False),
                ("schedule", (str,), False), ("warmup_steps", (int,), False), ("final_lr_frac", _NUMBER, False),
                ("clip_norm", _NUMBER, True), ("ema_decay", _NUMBER, True), ("log_every", (int,), False),
                ("eval_every", (int,), False), ("ckpt_every", (int,), False), ("seed", (int,), False),
                ("optimizer", (str,), False), ("weight_decay", _NUMBER, False))


@dataclass(frozen=True)
class TrainConfig:
    """Static training settings.

    steps: total number of updates. batch_size: informational (recorded in checkpoints).
    schedule: "constant" | "cosine" | "warmup_cosine" | "exponential"; any schedule starts with a
    linear warmup from 0 to ``lr`` over ``warmup_steps`` ("warmup_cosine" is "cosine" that requires
    warmup_steps > 0). final_lr_frac: for cosine and exponential, the lr at the last step as a
    fraction of ``lr`` (an addition to the brief: exponential decay needs an end point).
    clip_norm: global-norm gradient clipping, None = off. ema_decay: parameter EMA, None = off.
    log_every / eval_every / ckpt_every: periods in steps (0 = off; the last step is always
    logged, and evaluated / checkpointed when those are on or a run_dir is given).
    optimizer: "adam" | "adamw" | "sgd". weight_decay: decoupled for adamw, L2-equivalent
    ``add_decayed_weights`` for sgd; adam rejects it (use adamw).
    """
    steps: int = 1000
    batch_size: int | None = None
    lr: float = 1e-3
    schedule: str = "constant"
    warmup_steps: int = 0
    final_lr_frac: float = 0.01
    clip_norm: float | None = None
    ema_decay: float | None = None
    log_every: int = 10
    eval_every: int = 0
    ckpt_every: int = 0
    seed: int = 0
    optimizer: str = "adam"
    weight_decay: float = 0.0

    def __post_init__(self):
        for name, kinds, optional in _FIELD_TYPES:
            v = getattr(self, name)
            if (v is None and optional) or (isinstance(v, kinds) and not isinstance(v, bool)):
                continue
            want = " or ".join(k.__name__ for k in kinds) + (" or None" if optional else "")
            raise ValueError(f"TrainConfig.{name} must be {want}, got {v!r}")
        for name in ("lr", "final_lr_frac", "weight_decay", "clip_norm", "ema_decay"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"TrainConfig.{name} must be finite, got {v!r}")
        if self.lr < 0:
            raise ValueError(f"lr must be >= 0, got {self.lr}")
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if self.schedule not in _SCHEDULES:
            raise ValueError(f"schedule must be one of {_SCHEDULES}, got {self.schedule!r}")
        if self.optimizer not in _OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {_OPTIMIZERS}, got {self.optimizer!r}")
        if not 0 <= self.warmup_steps <= self.steps:
            raise ValueError(f"warmup_steps must be in [0, steps={self.steps}], got {self.warmup_steps}")
        if self.schedule == "warmup_cosine" and self.warmup_steps == 0:
            raise ValueError("schedule 'warmup_cosine' needs warmup_steps > 0")
        if self.schedule == "exponential" and not 0 < self.final_lr_frac <= 1:
            raise ValueError(f"exponential decay needs final_lr_frac in (0, 1], got {self.final_lr_frac}")
        if not 0 <= self.final_lr_frac <= 1:
            raise ValueError(f"final_lr_frac must be in [0, 1], got {self.final_lr_frac}")
        if self.clip_norm is not None and not self.clip_norm > 0:
            raise ValueError(f"clip_norm must be > 0 or None, got {self.clip_norm}")
        if self.ema_decay is not None and not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1) or None, got {self.ema_decay}")
        if self.optimizer == "adam" and self.weight_decay:
            raise ValueError("weight_decay with optimizer='adam' would be coupled L2; use optimizer='adamw'")
        for name in ("log_every", "eval_every", "ckpt_every", "weight_decay"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


class TrainState(NamedTuple):
    """params / opt_state / ema_params (None when EMA is off): pytrees; step: updates done;
    key: the run's base PRNG key (per-step keys are folded from it)."""
    params: Any
    opt_state: Any
    step: Int[Array, ""]
    ema_params: Any
    key: Key[Array, ""]


class TrainResult(NamedTuple):
    """history: train metric records (every log_every steps and the last); evals: eval records;
    checkpoint: path of the last checkpoint written or resumed from, or None."""
    state: TrainState
    history: list[dict]
    evals: list[dict]
    checkpoint: Path | None


class NonFiniteLossError(RuntimeError):
    """A step produced a non-finite loss, gradient or params; nothing of that state was saved."""

    def __init__(self, step: int, loss: float, grad_norm: float, checkpoint: Path | None,
                 params_finite: bool = True):
        self.step, self.loss, self.grad_norm, self.checkpoint = step, loss, grad_norm, checkpoint
        self.params_finite = params_finite
        kept = (f"the last good checkpoint at {checkpoint} was kept" if checkpoint is not None
                else "no checkpoint had been written")
        what = "" if params_finite else ", and the updated params are not finite (check the lr)"
        super().__init__(f"non-finite loss, gradient or params at step {step} (loss={loss}, "
                         f"grad_norm={grad_norm}{what}); stopped without saving this state; {kept}")


def make_schedule(cfg: TrainConfig) -> optax.Schedule:
    """The learning-rate schedule ``count -> lr`` (count = updates done so far)."""
    warm, rest = cfg.warmup_steps, max(cfg.steps - cfg.warmup_steps, 1)
    if cfg.schedule == "constant":
        main = optax.constant_schedule(cfg.lr)
    elif cfg.schedule in ("cosine", "warmup_cosine"):
        main = optax.cosine_decay_schedule(cfg.lr, rest, alpha=cfg.final_lr_frac)
    else:
        main = optax.exponential_decay(cfg.lr, transition_steps=rest, decay_rate=cfg.final_lr_frac)
    sched = main if warm == 0 else optax.join_schedules([optax.linear_schedule(0.0, cfg.lr, warm), main], [warm])
    check_schedule(sched, cfg.steps)
    return sched


def check_schedule(schedule: optax.Schedule, steps: int) -> None:
    """Raise ValueError unless ``schedule`` gives a finite, non-negative lr at every update
    ``0 .. steps - 1`` (evaluated on the host, vectorised)."""
    counts = jnp.arange(max(int(steps), 1))
    lrs = np.asarray(jax.vmap(schedule)(counts) if callable(schedule) else schedule)
    bad = ~np.isfinite(lrs) | (lrs < 0)
    if bad.any():
        s = int(np.argmax(bad))
        raise ValueError(f"the lr schedule must be finite and >= 0 at every step; at step {s} it is {lrs[s]}")


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Optional ``clip_by_global_norm(clip_norm)``, then the optimizer driven by ``make_schedule``."""
    sched = make_schedule(cfg)
    if cfg.optimizer == "adam":
        opt = optax.adam(sched)
    elif cfg.optimizer == "adamw":
        opt = optax.adamw(sched, weight_decay=cfg.weight_decay)
    else:
        opt = optax.sgd(sched)
        if cfg.weight_decay:
            opt = optax.chain(optax.add_decayed_weights(cfg.weight_decay), opt)
    parts = [optax.clip_by_global_norm(cfg.clip_norm)] if cfg.clip_norm is not None else []
    return optax.chain(*parts, opt)


def init_state(params, optimizer: optax.GradientTransformation, key, *, ema: bool = False) -> TrainState:
    """Step-0 state; the EMA (when on) starts at the initial params."""
    return TrainState(params=params, opt_state=optimizer.init(params), step=jnp.zeros((), jnp.int32),
                      ema_params=params if ema else None, key=key)


def make_step(loss_fn: Callable, optimizer: optax.GradientTransformation, *, ema_decay: float | None = None,
              lr_schedule: optax.Schedule | None = None) -> Callable:
    """Jitted ``step(state, batch, key) -> (state, metrics)`` for ``loss_fn(params, batch, key) -> (loss, aux)``.

    loss: ``Float[Array, ""]``; aux: dict of scalars; batch: any pytree (leading dim = examples).
    metrics: ``loss``, ``grad_norm`` (global norm of the raw gradient, before clipping),
    ``params_finite`` (every updated param finite), ``finite`` (loss, gradient and updated params
    finite), ``aux``, and ``lr`` when ``lr_schedule`` is given. EMA update:
    ``ema <- d * ema + (1 - d) * params_new``.
    """
    def step(state: TrainState, batch, key):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
        # float32 sums so low-precision gradients do not overflow the norm
        grad_norm = jnp.sqrt(sum(jnp.sum(jnp.square(g.astype(jnp.float32))) for g in jax.tree.leaves(grads)))
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema_params
        if ema_decay is not None:
            ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
        # the new params too: a bad lr turns finite gradients into NaN params
        params_finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(p)) for p in jax.tree.leaves(params)
                                           if jnp.issubdtype(p.dtype, jnp.inexact)] or [jnp.bool_(True)]))
        metrics = {"loss": loss, "grad_norm": grad_norm, "aux": aux, "params_finite": params_finite,
                   "finite": jnp.isfinite(loss) & jnp.isfinite(grad_norm) & params_finite}
        if lr_schedule is not None:
            metrics["lr"] = lr_schedule(state.step)
        return TrainState(params, opt_state, state.step + 1, ema, state.key), metrics

    return jax.jit(step)


def shard_batch(batch, mesh: Mesh):
    """Place every leaf of ``batch`` split along its leading axis over the mesh axis "data"
    (0-d leaves are replicated). Leading dims must be divisible by the number of devices."""
    n = mesh.devices.size
    data, replicated = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())

    def place(path, leaf):
        shape = np.shape(leaf)
        if len(shape) == 0:
            return jax.device_put(leaf, replicated)
        if shape[0] % n:
            raise ValueError(f"batch leaf {jax.tree_util.keystr(path) or '<root>'} has leading dim {shape[0]}, "
                             f"which is not divisible by the {n} devices it is split over")
        return jax.device_put(leaf, data)

    return jax.tree_util.tree_map_with_path(place, batch)


@jax.jit
def _step_keys(base_key, step):
    """(data_key, loss_key) for update ``step``: a split of fold_in(base_key, step)."""
    return jax.random.split(jax.random.fold_in(base_key, step))


def _batch_source(data, start: int) -> Callable:
    if callable(data):
        return data
    it = iter(data)
    for _ in islice(it, start):
        pass

    def get(step, key):
        try:
            return next(it)
        except StopIteration:
            raise ValueError(f"the data iterable ran out at step {step}") from None
    return get


def _scalars(tree, what: str) -> dict:
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = "/".join(str(getattr(e, "key", getattr(e, "idx", getattr(e, "name", e)))) for e in path)
        if np.size(leaf) != 1:
            raise ValueError(f"{what} values must be scalars to be logged; {name!r} has shape {np.shape(leaf)}")
        out[name] = float(np.asarray(leaf).reshape(()))
    return out


def _json_safe(x):
    """Non-finite floats become null: NaN/Infinity are not JSON and break strict readers."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _rewind_log(log: Path, step: int) -> None:
    """Drop records past ``step`` (written by a run that died after its last checkpoint), and a last
    line cut short by a crash; any other unreadable line raises, naming the file and line."""
    if not log.exists():
        return
    lines = log.read_text(errors="replace").splitlines()
    kept = []
    for k, ln in enumerate(lines, 1):
        if not ln.strip():
            continue
        try:
            rec = json.loads(ln)
            rec_step = rec["step"] if isinstance(rec, dict) else None
        except json.JSONDecodeError:
            rec_step = None
        if not isinstance(rec_step, int):
            if k == len(lines):
                break                             # the crash cut the last record short
            raise ValueError(f"{log}: line {k} is not a metrics record with an integer 'step': {ln[:80]!r}; "
                             "repair or remove the file to resume")
        if rec_step <= step:
            kept.append(ln)
    io.atomic.write_file(log, "".join(ln + "\n" for ln in kept).encode())


def _resume(path: Path, state: TrainState, cfg: TrainConfig) -> TrainState:
    meta = io.read_metadata(path)
    # Only a constant schedule (with or without warmup) is independent of the total step count.
    ignore = _BOOKKEEPING + (("steps",) if cfg.schedule == "constant" else ())
    diff = io.first_config_difference(cfg, meta["config"] or {}, ignore=ignore)
    if diff is not None:
        field, ours, theirs = diff
        why = " (the lr schedule depends on it)" if field == "steps" else ""
        raise ValueError(f"cannot resume from {path}: config field {field!r}{why} is {ours!r} here but "
                         f"{theirs!r} in the checkpoint; use another run_dir or resume=False")
    if meta["step"] > cfg.steps:
        raise ValueError(f"cannot resume from {path}: it is at step {meta['step']}, past cfg.steps={cfg.steps}")
    ck = io.load_checkpoint(path, params_template=state.params, opt_state_template=state.opt_state,
                            ema_params_template=state.ema_params)
    return TrainState(ck.params, ck.opt_state, jnp.asarray(ck.step, jnp.int32), ck.ema_params, ck.key)


def train(loss_fn: Callable, params, data, cfg: TrainConfig, *, run_dir=None, eval_fn: Callable | None = None,
          resume: bool = True, devices=None, keep: int | None = 3, progress: bool | None = None) -> TrainResult:
    """Train ``params`` (a pytree) with ``loss_fn(params, batch, key) -> (loss, aux)`` for ``cfg.steps`` updates.

    data: ``data(step, key) -> batch`` (preferred: resume is exact) or an iterable of batches; a batch
    is a pytree whose leaves have a leading batch dim divisible by the device count.
    run_dir: where ``metrics.jsonl`` and ``step_XXXXXXXX`` checkpoints (newest ``keep``) go; with
    ``resume`` the newest valid checkpoint there is continued (its config must match ``cfg`` except
    bookkeeping fields, and ``steps`` for step-dependent schedules). Without ``resume`` the run_dir
    must hold no checkpoint. eval_fn: ``eval_fn(params, step) -> dict`` of scalars, every
    ``cfg.eval_every`` steps. progress: tqdm bar; None shows it only when stderr is a TTY.
    Raises ``NonFiniteLossError`` on a non-finite loss or gradient, without saving that state.
    """
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    if keep is not None and (not isinstance(keep, int) or isinstance(keep, bool) or keep < 1):
        raise ValueError(f"keep must be an integer >= 1 or None, got {keep!r}")
    if not (callable(data) or hasattr(data, "__iter__")):
        raise ValueError(f"data must be a function data(step, key) or an iterable of batches, got {type(data).__name__}")
    if eval_fn is not None and not callable(eval_fn):
        raise ValueError(f"eval_fn must be callable as eval_fn(params, step), got {type(eval_fn).__name__}")
    if cfg.eval_every and eval_fn is None:
        raise ValueError(f"cfg.eval_every={cfg.eval_every} needs an eval_fn")
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty")
    mesh = Mesh(np.array(devices), ("data",))
    schedule, optimizer = make_schedule(cfg), make_optimizer(cfg)
    state = init_state(params, optimizer, jax.random.key(cfg.seed), ema=cfg.ema_decay is not None)

    last_ckpt, log = None, None
    if run_dir is not None:
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        log = run_dir / METRICS_FILE
        last_ckpt = io.latest_checkpoint(run_dir)
        if last_ckpt is not None and not resume:
            raise ValueError(f"run_dir {run_dir} already holds checkpoint {last_ckpt.name}; "
                             "pass resume=True or use an empty run_dir")
        if last_ckpt is not None:
            state = _resume(last_ckpt, state, cfg)
        _rewind_log(log, int(state.step))
    state = jax.device_put(state, NamedSharding(mesh, P()))

    step_fn = make_step(loss_fn, optimizer, ema_decay=cfg.ema_decay, lr_schedule=schedule)
    start = int(state.step)
    get_batch = _batch_source(data, start)
    history, evals, t0 = [], [], time.perf_counter()
    show = sys.stderr.isatty() if progress is None else progress

    def write(record):
        if log is not None:
            with open(log, "a") as f:
                f.write(json.dumps(_json_safe(record), allow_nan=False) + "\n")

    with tqdm(total=cfg.steps, initial=start, disable=not show, desc="train", dynamic_ncols=True) as bar:
        for s in range(start, cfg.steps):
            data_key, loss_key = _step_keys(state.key, s)
            batch = shard_batch(get_batch(s, data_key), mesh)
            new_state, m = step_fn(state, batch, loss_key)
            m = jax.device_get(m)
            n = s + 1
            if not bool(m["finite"]):
                write({"step": n, "loss": float(m["loss"]), "grad_norm": float(m["grad_norm"]), "non_finite": True,
                       "params_finite": bool(m["params_finite"])})
                raise NonFiniteLossError(n, float(m["loss"]), float(m["grad_norm"]), last_ckpt,
                                         bool(m["params_finite"]))
            state = new_state
            last = n == cfg.steps
            if last or (cfg.log_every and n % cfg.log_every == 0):
                rec = {"step": n, "loss": float(m["loss"]), "lr": float(m["lr"]),
                       "grad_norm": float(m["grad_norm"]), "aux": _scalars(m["aux"], "aux"),
                       "wall_time": time.perf_counter() - t0}
                history.append(rec)
                write(rec)
                bar.set_postfix(loss=f"{rec['loss']:.4g}", refresh=False)
            if eval_fn is not None and cfg.eval_every and (last or n % cfg.eval_every == 0):
                rec = {"step": n, "eval": _scalars(eval_fn(state.params, n), "eval_fn"),
                       "wall_time": time.perf_counter() - t0}
                evals.append(rec)
                write(rec)
            if run_dir is not None and (last or (cfg.ckpt_every and n % cfg.ckpt_every == 0)):
                last_ckpt = io.save_step(run_dir, n, params=state.params, opt_state=state.opt_state,
                                         ema_params=state.ema_params, config=cfg, key=state.key,
                                         metadata={"loss": float(m["loss"])}, keep=keep)
            bar.update(1)
    return TrainResult(state, history, evals, last_ckpt)
