"""SIGKILL at any point of a checkpoint save, a database build or ``facejax generate`` never leaves
wrong data that loads, and the rerun resumes and ends byte-identical to an uninterrupted run.

A child process (tests/crash_child.py) forks one grandchild per trial and kills it just before
its k-th file operation (fsync, rename, exchange, unlink, mkdir, memmap flush), for every k or for
random k, or after a random delay. The default suite uses a numpy stand-in for the database
generator (the file protocol is what can break; JAX's compiler would cost seconds per process);
the slow test at the end kills real builds in fresh processes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from facejax import atomic, io
from facejax.data.synthfaces import database as sfdb

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import crash_child  # noqa: E402


class Child:
    """The forking child; ``trial(cmd)`` runs one command in a grandchild and returns its reply."""

    def __init__(self, scratch: Path, *flags: str):
        self.scratch, self.log = scratch, open(scratch / "child.log", "w+")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")])}
        self.proc = subprocess.Popen([sys.executable, str(HERE / "crash_child.py"), *flags], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True, env=env)
        assert json.loads(self.proc.stdout.readline()) == {"ready": True}, self.errors()

    def errors(self) -> str:
        self.log.seek(0)
        return self.log.read()[-3000:]

    def trial(self, **cmd) -> dict:
        self.proc.stdin.write(json.dumps({"scratch": str(self.scratch), **cmd}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, f"the crash child died: {self.errors()}"
        reply = json.loads(line)
        assert reply["killed"] or reply["exit"] == 0, f"{cmd} failed: {self.errors()}"
        return reply

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=30)
        self.log.close()


@pytest.fixture(scope="module")
def child(tmp_path_factory):
    c = Child(tmp_path_factory.mktemp("child"))
    yield c
    c.close()


@pytest.fixture(scope="module")
def fake_child(tmp_path_factory):
    c = Child(tmp_path_factory.mktemp("fake-child"), "--fake")
    yield c
    c.close()


def _flat(tree) -> dict:
    return {k: np.asarray(v) for k, v in io.flatten_tree(tree, "p").items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


# ----------------------------------------------------------------------------- checkpoints


@pytest.mark.parametrize("exchange", [True, False], ids=["rename-exchange", "two-renames"])
def test_checkpoint_save_killed_at_every_operation(child, tmp_path, exchange):
    path, old, new = tmp_path / "runs" / "ck", crash_child.params(1), crash_child.params(2)
    env = {} if exchange else {"FACEJAX_NO_RENAME_EXCHANGE": "1"}
    io.save_checkpoint(path, params=old, step=1)
    n_ops = child.trial(op="ckpt", path=str(path), seed=2, step=2, env=env)["ops"]
    assert _same(_flat(io.load_checkpoint(path).params), _flat(new))
    assert n_ops >= 8                                   # mkdir, 2 file fsyncs, dir fsyncs, the rename(s)
    print(f"\n{n_ops} kill points ({'rename-exchange' if exchange else 'two renames'})")
    saw_missing = 0
    for k in range(n_ops):
        io.save_checkpoint(path, params=old, step=1)        # "the next save": it must clean up after the kill
        assert sorted(os.listdir(path.parent)) == ["ck"], f"leftovers before trial {k}"
        reply = child.trial(op="ckpt", path=str(path), seed=2, step=2, env=env, kill_at=k)
        assert reply["killed"], f"operation {k} of {n_ops} was not reached"
        saw_missing += not path.exists()                    # killed between the two renames
        ck = io.load_checkpoint(path)
        got = _flat(ck.params)
        assert (_same(got, _flat(old)) and ck.step == 1) or (_same(got, _flat(new)) and ck.step == 2), k
    io.save_checkpoint(path, params=old, step=1)
    assert sorted(os.listdir(path.parent)) == ["ck"]
    # Only the two-rename protocol has a moment with no folder at the path, and load repaired it.
    assert (saw_missing > 0) == (not exchange)


def test_save_step_killed_anywhere_keeps_the_run_resumable(child, tmp_path):
    run = tmp_path / "run"
    io.save_step(run, 1, params=crash_child.params(1))
    target = io.checkpoint_path(run, 2)
    n_ops = child.trial(op="ckpt", path=str(target), seed=2, step=2)["ops"]
    rng = np.random.default_rng(0)
    for k in sorted(rng.choice(n_ops, size=min(10, n_ops), replace=False)):
        shutil.rmtree(target, ignore_errors=True)
        assert child.trial(op="ckpt", path=str(target), seed=2, step=2, kill_at=int(k))["killed"]
        latest = io.latest_checkpoint(run)                  # lists, repairs and verifies
        assert latest in (io.checkpoint_path(run, 1), target)
        io.load_checkpoint(latest)
        assert not [p for p in os.listdir(run) if p.startswith(".")], os.listdir(run)


# ----------------------------------------------------------------------------- database builds

TINY = dict(n_identities=4, n_validation=1, resolution=200, n_performance_subjects=2, n_sequences=3,
            frames=(2, 4), store_performance_meshes=True)


def _digests(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _check_after_kill(out: Path, allowed: list[dict]) -> str:
    """``out`` is absent, or loads and is byte for byte one of the ``allowed`` complete builds."""
    if not out.exists():
        with pytest.raises(ValueError, match="manifest.json is missing"):
            sfdb.load_database(out)
        return "absent"
    sfdb.load_database(out, verify=True)
    d = _digests(out)
    assert d in allowed, "a killed build left a folder that loads with other data"
    return f"build {allowed.index(d)}"


def _progress(out: Path) -> int:
    state = out.parent / f".{out.name}.partial" / ".build.json"
    try:
        return json.loads(state.read_text())["identities"]
    except (OSError, ValueError, KeyError):
        return 0


def _kill_campaign(trial, out: Path, refs: list[dict], start, n_kills: int, n_ops: int, seed: int):
    """Kill ``n_kills`` runs at random operations, each resuming what the one before left (a run
    that completes starts the next from ``start()``); then check resume and the final bytes."""
    rng = np.random.default_rng(seed)
    start()
    outcomes = []
    for k in rng.integers(0, n_ops, size=n_kills):
        reply = trial(kill_at=int(k))
        outcomes.append(_check_after_kill(out, refs))
        if not reply["killed"]:
            assert _digests(out) == refs[-1]
            start()
    # A kill mid-way, then an uninterrupted rerun: it makes only the identities not yet recorded.
    for k in range(n_ops):
        start()
        assert trial(kill_at=k)["killed"]
        if 0 < _progress(out) < TINY["n_identities"]:
            break
    done = _progress(out)
    assert 0 < done < TINY["n_identities"]
    reply = trial()
    assert reply["identities"] == TINY["n_identities"] - done
    assert _digests(out) == refs[-1]
    return outcomes


def _build_refs(fake_child, tmp_path, base: dict):
    refs = []
    for name, seed in (("ref_old", 1), ("ref_new", 0)):
        reply = fake_child.trial(op="build", out=str(tmp_path / name), config={**base, "seed": seed})
        refs.append(_digests(tmp_path / name))
    return refs, reply["ops"]


@pytest.mark.parametrize("over_complete", [False, True], ids=["fresh", "over-a-complete-build"])
def test_build_database_killed_at_random_operations(fake_child, tmp_path, over_complete):
    refs, n_ops = _build_refs(fake_child, tmp_path, TINY)
    out = tmp_path / "db"

    def start():
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(tmp_path / ".db.partial", ignore_errors=True)
        if over_complete:
            shutil.copytree(tmp_path / "ref_old", out)

    trial = lambda **kw: fake_child.trial(op="build", out=str(out), config={**TINY, "seed": 0},
                                          overwrite=over_complete, **kw)
    outcomes = _kill_campaign(trial, out, refs if over_complete else refs[1:], start, 10, n_ops, seed=3)
    if over_complete:
        assert "build 0" in outcomes                      # the old database stayed loadable


def test_generate_killed_at_random_times(fake_child, tmp_path):
    argv = lambda out, seed: ["generate", "--out", str(out), "--identities", "4", "--resolution", "5k",
                              "--sequences", "2", "--seed", str(seed), "--overwrite"]
    t0 = time.perf_counter()
    fake_child.trial(op="generate", argv=argv(tmp_path / "ref_old", 1))
    fake_child.trial(op="generate", argv=argv(tmp_path / "ref_new", 0))
    duration = (time.perf_counter() - t0) / 2
    refs = [_digests(tmp_path / "ref_old"), _digests(tmp_path / "ref_new")]
    out = tmp_path / "db"
    rng = np.random.default_rng(5)
    for over_complete in (False, True):
        shutil.rmtree(out, ignore_errors=True)
        if over_complete:
            shutil.copytree(tmp_path / "ref_old", out)
        for delay in rng.uniform(0, duration, size=10):
            fake_child.trial(op="generate", argv=argv(out, 0), kill_after=float(delay))
            _check_after_kill(out, refs if over_complete else refs[1:])
        fake_child.trial(op="generate", argv=argv(out, 0))
        assert _digests(out) == refs[1]
        assert not [p for p in os.listdir(tmp_path) if p.startswith(".db.")], os.listdir(tmp_path)


# ----------------------------------------------------------------------------- the full counts, real generator


@pytest.mark.slow
def test_real_build_and_generate_killed_in_fresh_processes(tmp_path):
    """10 SIGKILLs at random times each for build_database and ``facejax generate``, fresh and over a
    complete build, on the real generator in fresh processes (JAX's compilation cache shared)."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax-cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}
    cfg = dict(n_identities=3, n_validation=1, resolution="5k", n_performance_subjects=1, n_sequences=2)
    build = ("from facejax.data.synthfaces import database as d; import sys; "
             "d.build_database(d.DatabaseConfig(**{cfg!r}, seed=int(sys.argv[2])), sys.argv[1], progress=False, "
             "overwrite=True)").format(cfg=cfg)
    commands = {
        "build_database": lambda out, seed: [sys.executable, "-c", build, str(out), str(seed)],
        "generate": lambda out, seed: [sys.executable, "-m", "facejax", "generate", "--out", str(out), "--identities",
                                       "3", "--sequences", "2", "--seed", str(seed), "--overwrite"],
    }
    rng = np.random.default_rng(11)
    for name, command in commands.items():
        refs, times = [], []
        for seed in (1, 0):
            t0 = time.perf_counter()
            subprocess.run(command(tmp_path / f"{name}-ref{seed}", seed), check=True, env=env,
                           capture_output=True)
            times.append(time.perf_counter() - t0)
            refs.append(_digests(tmp_path / f"{name}-ref{seed}"))
        out = tmp_path / f"{name}-db"
        for over_complete in (False, True):
            shutil.rmtree(out, ignore_errors=True)
            if over_complete:
                shutil.copytree(tmp_path / f"{name}-ref1", out)
            for delay in rng.uniform(0, times[1], size=10):
                proc = subprocess.Popen(command(out, 0), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                try:
                    proc.wait(timeout=float(delay))
                except subprocess.TimeoutExpired:
                    proc.send_signal(signal.SIGKILL)
                    proc.wait()
                _check_after_kill(out, refs if over_complete else refs[1:])
            subprocess.run(command(out, 0), check=True, env=env, capture_output=True)
            assert _digests(out) == refs[1]
