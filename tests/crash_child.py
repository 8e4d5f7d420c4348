"""A child process for the crash tests (tests/test_crash_safety.py): it forks one grandchild per trial,
which runs a save or a build and is killed with SIGKILL at a chosen point.

Forking is cheap and safe here because this process never starts JAX's backend (no XLA threads to
lose in the fork): checkpoints are saved from numpy arrays, and with ``--fake`` the database
generator is replaced by a deterministic numpy stand-in, so builds run only the real file protocol.

Protocol: one JSON command per stdin line, one JSON reply per stdout line.
  {"op": "ckpt", "path": P, "seed": s, "step": n}             save_checkpoint(P, params(s), step=n)
  {"op": "build", "out": O, "config": {...}, "overwrite": b}   build_database
  {"op": "generate", "argv": [...]}                             facejax.cli.main(argv)
plus "kill_at": k (SIGKILL just before the k-th file operation, counted from 0) or
"kill_after": seconds (SIGKILL from this process after that long), and "env": {...}.
Reply: {"killed": bool, "exit": code or null} and, when it finished, "ops" (file operations
counted) and "identities" (identities the build generated).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

import numpy as np

from facejax import atomic, io


_IDENTITIES_MADE = [0]      # how many identities a build generated (to see that it resumed)


def params(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"enc": {"w": rng.standard_normal((64, 32)).astype(np.float32), "b": np.zeros(32, np.float32)},
            "blocks": [{"w": rng.standard_normal((32, 32)).astype(np.float32)} for _ in range(3)]}


def fake_generator() -> dict:
    """Stand-ins for the database module's ``_inputs``, ``_per_identity`` and ``_sequence_meshes``:
    numpy functions of (seed, identity). The file protocol is what these tests are about, and JAX's
    compiler would cost seconds per process."""
    from facejax.data.synthfaces import database as d
    from facejax.data.synthfaces import topology

    def inputs(cfg):
        rng = np.random.default_rng(cfg.seed)
        top = topology.grid_for(cfg.resolution)
        n, seqs = cfg.n_identities, cfg.n_sequences
        lengths = rng.integers(cfg.frames[0], cfg.frames[1] + 1, seqs)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        t = int(offsets[-1])
        perfs = {"weights": rng.random((t, d.sf.N_EXPRESSIONS), dtype=np.float32),
                 "rotvec": rng.random((t, 3), dtype=np.float32), "translation": rng.random((t, 3), dtype=np.float32),
                 "offsets": offsets, "subject": np.arange(seqs, dtype=np.int64) % min(n, cfg.n_performance_subjects),
                 "kind": np.asarray(["talk"] * seqs, dtype="U16")}
        idents = {"scale": rng.random(n, dtype=np.float32) + 1, "shift": rng.random((n, 3), dtype=np.float32)}
        return d._Inputs(idents, top, top.uv, np.eye(d.sf.N_EXPRESSIONS), None, None, perfs, rng.permutation(n))

    def per_identity(ident, uv, l68, l89, bs):
        _IDENTITIES_MADE[0] += 1
        e, v = d.sf.N_EXPRESSIONS, len(uv)
        base = np.concatenate([uv, np.zeros((v, 1))], 1) * ident["scale"] + ident["shift"]
        verts = (base[None] + np.arange(e)[:, None, None]).astype(np.float32)
        return (verts, verts.astype(np.float16), verts[:, :68].copy(), np.repeat(verts[:, :1], 89, 1),
                base.astype(np.float32), base[:, 0].astype(np.float32))

    def sequence_meshes(ident, uv, weights, rotvec, translation):
        base = np.concatenate([uv, np.zeros((len(uv), 1))], 1) * ident["scale"] + ident["shift"]
        return (base[None] + weights[:, :1, None] + translation[:, None]).astype(np.float32)

    return {"_inputs": inputs, "_per_identity": per_identity, "_sequence_meshes": sequence_meshes}


_COUNTED = [(os, "fsync"), (os, "rename"), (os, "replace"), (os, "unlink"), (os, "rmdir"), (os, "mkdir"),
            (atomic, "_exchange"), (np.memmap, "flush")]


def count_operations(kill_at: int | None) -> list[int]:
    """Wrap the file operations; SIGKILL this process just before operation ``kill_at``."""
    counter = [0]
    for owner, name in _COUNTED:
        fn = getattr(owner, name)

        def wrapped(*a, _fn=fn, **k):
            if counter[0] == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            counter[0] += 1
            return _fn(*a, **k)
        setattr(owner, name, wrapped)
    return counter


def run(cmd: dict) -> None:
    os.environ.update(cmd.get("env", {}))
    counter = count_operations(cmd.get("kill_at"))
    if cmd["op"] == "ckpt":
        io.save_checkpoint(cmd["path"], params=params(cmd["seed"]), step=cmd["step"])
    elif cmd["op"] == "build":
        from facejax.data.synthfaces import database as d
        cfg = d.DatabaseConfig(**cmd["config"])
        d.build_database(cfg, cmd["out"], progress=False, overwrite=cmd.get("overwrite", False))
    elif cmd["op"] == "generate":
        from facejax import cli
        with open(os.devnull, "w") as null:
            sys.stdout = null
            cli.main(cmd["argv"])
    with open(cmd["ops_file"], "w") as f:
        json.dump({"ops": counter[0], "identities": _IDENTITIES_MADE[0]}, f)


def main() -> None:
    if "--fake" in sys.argv:
        from facejax.data.synthfaces import database
        for name, fn in fake_generator().items():
            setattr(database, name, fn)
    from facejax import cli  # noqa: F401  (imported before forking, like the database module)
    from facejax.data.synthfaces import database  # noqa: F401
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        ops_file = f"{cmd.get('scratch', '/tmp')}/ops-{os.getpid()}.txt"
        cmd["ops_file"] = ops_file
        pid = os.fork()
        if pid == 0:
            try:
                run(cmd)
                code = 0
            except BaseException as e:  # noqa: BLE001 - report, then leave without cleanup handlers
                print(json.dumps({"error": f"{type(e).__name__}: {e}"}), file=sys.stderr, flush=True)
                code = 1
            os._exit(code)
        if cmd.get("kill_after") is not None:
            time.sleep(cmd["kill_after"])
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        _, status = os.waitpid(pid, 0)
        killed = os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
        ops = None
        if not killed and os.path.exists(ops_file):
            with open(ops_file) as f:
                ops = json.load(f)
            os.unlink(ops_file)
        print(json.dumps({"killed": killed, "exit": None if killed else os.WEXITSTATUS(status), **(ops or {})}),
              flush=True)


if __name__ == "__main__":
    main()
