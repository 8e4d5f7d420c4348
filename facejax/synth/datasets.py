"""Dataset builders for Mitsuba renders of any face model (the ICT-FaceKit model by default): landmark images,
projection pairs and calibrated multi-view captures.

**The builder core.** A dataset is a list of :class:`Item` s, deterministic named work units
(``"0003/smile/left_app"``), and a ``render_one(item, seed) -> {file name: data}`` function.
:func:`build` renders the items of one shard into ``out_dir/<item name>/`` and

- writes every file atomically (a temporary file in the same folder, then ``os.replace``), so a
  file that exists is complete; by extension: ``.png`` an 8-bit image (uint8 (H, W), (H, W, 1),
  (H, W, 3) RGB or (H, W, 4) RGBA; see :func:`to_uint8`), ``.npz`` a dict of arrays (compressed;
  equal arrays give equal bytes), ``.json`` a JSON document (numpy
  arrays become lists, NaN is refused);
- skips an item only when a manifest record proves it finished: a line in any ``manifest*.jsonl`` of
  the folder (so other shard layouts count) whose byte size and sha256 of each of the item's files
  match the file on disk. Any other item is rendered again, which gives the same bytes: one never
  started or cut off by a crash, one whose files were truncated or corrupted later, one with files but
  no record (or a record without digests, from an older build). A build is resumable: rerun the same
  call after a crash, and it repairs damaged items; hashing costs one read of each finished file;
- with ``shard=(i, n)`` takes items ``i, i + n, i + 2n, ...`` of the list, so ``n`` processes (or
  machines sharing the folder) split a build without coordination;
- appends a line to the shard's ``manifest.jsonl`` (``manifest-<i>-of-<n>.jsonl`` when ``n > 1``) when
  an item is finished: ``name``, ``index``, ``seed``, ``files`` (``{file: {"bytes": size, "sha256": hex}}``
  of the encoded bytes written) and ``seconds``. An item re-rendered gets a fresh line (the later line
  wins in :func:`read_manifest`); one found finished under another shard layout is listed in this
  shard's manifest too (without ``seconds``);
- seeds ``render_one`` with :func:`item_seed` ``(seed, item.index)``. The dataset builders number
  their items canonically (subject, expression in the face model's ``expressions`` order, view), not by their position in this call's list, so an item renders bit-identically
  whether it is built alone, in a shard or in the full set;
- writes ``shared`` files (``dataset.json`` with the settings, ``cameras.json``, ...) once at the
  root and refuses (ValueError) to continue a folder whose shared files differ, i.e. a build with
  other settings. Subjects and expressions are not settings: a folder can be extended with more.

Rendering is Mitsuba's (:func:`facejax.render.skin.render`); with a fixed seed it is deterministic
on a given machine and software stack (Mitsuba's variant and version are recorded in
``dataset.json``).

**Face models.** Every builder takes ``face_model=``: a :class:`facejax.data.face_model.FaceModel`, or a
name (``"ict"``, ``"synthfaces"``), default the ICT-FaceKit model
(:func:`facejax.data.face_models.get_face_model`), and uses only that interface: identities,
blendweights of named expressions, the surface and albedo at UV points, landmark UV points.
``vertices=None`` is the model's own default mesh (ICT: its 14,062-vertex skin; SynthFaceDB: the 5k
grid, so pass ``"50k"`` for SynthFaceDB renders at 1024 px).

**Subjects** are integers: subject ``s`` is the face model's identity from key
``split(split(PRNGKey(seed), 3)[0], s + 1)[s]`` (:func:`subject_identity`); for SynthFaceDB that is
identity ``s`` of a database built with the same seed, so a render can be matched to
``build_database`` ground truth.

**Pixel convention.** Points in ``landmarks.json`` are :func:`facejax.render.camera.project`
coordinates (pixel centres at integer + 0.5); the alignment transforms of :func:`projection_pairs`
act on OpenCV coordinates (pixel centres at integers), like :mod:`facejax.render.align`.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import jax
import numpy as np
from jaxtyping import Float
from tqdm.auto import tqdm

from facejax import atomic
from facejax import checks
from facejax import io as _fio
from facejax.data.face_model import FaceModel
from facejax.data.face_models import get_face_model
from facejax.geometry import contour as _contour
from facejax.render import _mitsuba
from facejax.render import align as _align
from facejax.render import camera as _camera
from facejax.render import diffusion as _diffusion
from facejax.render import lighting as _lighting
from facejax.render import skin as _skin
from facejax.synth.contour_landmarks import camera_centre_of

__all__ = ["Item", "BuildResult", "item_seed", "build", "to_uint8", "read_png", "read_npz", "read_manifest",
           "subject_identity", "split_subjects", "landmark_visibility", "aligned_camera", "landmark_images",
           "projection_pairs", "multiview", "LANDMARK_RESOLUTIONS", "LAYOUTS", "FORMATS"]

LANDMARK_RESOLUTIONS = (256, 512, 1024, 2048, 4096)   # the thesis's per-resolution experiments (Sec. 2.3.3)
LAYOUTS = ("ibug68", "studio89")
FORMATS = (".png", ".npz", ".json")
_PROJECTION_SIZES = (64, 128, 256, 512, 1024)         # StyleGAN2 output sizes
_NAME = re.compile(r"[A-Za-z0-9_.\-]+")
_PNG_LEVEL = 3                                        # zlib level: close to the smallest files, far faster than 9


# ------------------------------------------------------------------------------------------- the core

class Item(NamedTuple):
    """One unit of work: ``name`` the item's folder under ``out_dir`` ("/"-separated segments of
    letters, digits, ``_ . -``), ``files`` the file names ``render_one`` returns (plain names ending in
    ``.png``, ``.npz`` or ``.json``), ``index`` the non-negative integer its seed derives from (unique in
    a build), ``params`` whatever ``render_one`` needs."""
    name: str
    files: tuple[str, ...]
    index: int
    params: Any = None


class BuildResult(NamedTuple):
    """What one :func:`build` call did: the item names it ``rendered`` and ``skipped`` (already
    complete), in order, and the shard's ``manifest`` path."""
    rendered: tuple[str, ...]
    skipped: tuple[str, ...]
    manifest: Path


def item_seed(seed: int, index: int) -> int:
    """The 32-bit render seed of item ``index`` of a build seeded with ``seed`` (numpy's SeedSequence
    hash of the pair, so neighbouring items get unrelated streams)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0])


def _check_shard(shard) -> tuple[int, int]:
    try:
        i, n = shard
    except (TypeError, ValueError):
        raise ValueError(f"shard must be a pair (i, n) with 0 <= i < n, got {shard!r}") from None
    n = checks.integer(n, "shard count n", 1)
    i = checks.integer(i, "shard index i", 0)
    if i >= n:
        raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {shard!r}")
    return i, n


def _check_items(items) -> list[Item]:
    items = list(items)
    names, indices = set(), set()
    for it in items:
        if not isinstance(it, Item):
            raise ValueError(f"items must be Item tuples, got {type(it).__name__}")
        segs = it.name.split("/") if isinstance(it.name, str) else [""]
        if not all(_NAME.fullmatch(s) and s not in (".", "..") for s in segs):
            raise ValueError(f"item name {it.name!r} must be '/'-separated segments of letters, digits, '_', '.', '-'")
        if not it.files or len(set(it.files)) != len(it.files):
            raise ValueError(f"item {it.name!r} needs a non-empty tuple of distinct file names, got {it.files!r}")
        for f in it.files:
            if not (isinstance(f, str) and _NAME.fullmatch(f) and not f.startswith(".")
                    and os.path.splitext(f)[1] in FORMATS):
                raise ValueError(f"item {it.name!r}: file {f!r} must be a plain name ending in one of {FORMATS}")
        checks.integer(it.index, f"item {it.name!r} index")
        if it.name in names:
            raise ValueError(f"duplicate item name {it.name!r}")
        if it.index in indices:
            raise ValueError(f"duplicate item index {it.index} (item {it.name!r}): items would share a seed")
        names.add(it.name)
        indices.add(it.index)
    return items


def to_uint8(x) -> np.ndarray:
    """Values in [0, 1] (clipped) to 8-bit, rounding to nearest: ``round(255 x)``."""
    return np.round(np.clip(np.asarray(x, np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def _json_bytes(doc) -> bytes:
    try:
        return (json.dumps(_fio.jsonable(doc), indent=1, allow_nan=False) + "\n").encode()
    except ValueError:
        raise ValueError("a .json cannot hold NaN or infinite values") from None


def _png_bytes(a) -> bytes:
    a = np.asarray(a)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (1, 3, 4))):
        raise ValueError(f"a .png needs uint8 (H, W), (H, W, 1), (H, W, 3) or (H, W, 4); got {a.dtype} {a.shape} "
                         "(convert floats in [0, 1] with to_uint8)")
    if a.ndim == 3 and a.shape[2] >= 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR if a.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), [cv2.IMWRITE_PNG_COMPRESSION, _PNG_LEVEL])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {a.shape} PNG")
    return buf.tobytes()


def _npz_bytes(arrays) -> bytes:
    if not isinstance(arrays, Mapping) or not arrays:
        raise ValueError("a .npz needs a non-empty dict of arrays")
    arrays = {k: np.asarray(a) for k, a in arrays.items()}
    for k, a in arrays.items():
        if not (isinstance(k, str) and _NAME.fullmatch(k)) or a.dtype == object:
            raise ValueError(f"npz entry {k!r}: needs a plain name and a numeric array, got dtype {a.dtype}")
    # numpy writes its zip entries with zipfile's fixed default date (1980), so equal arrays give equal
    # bytes (the tests check this against a shifted clock).
    buf = io.BytesIO()
    np.savez_compressed(buf, allow_pickle=False, **arrays)
    return buf.getvalue()


def _encode(fname: str, data) -> bytes:
    ext = os.path.splitext(fname)[1]
    return {".png": _png_bytes, ".npz": _npz_bytes, ".json": _json_bytes}[ext](data)


def _write_shared(out: Path, name: str, data) -> None:
    """Write a root file once; an existing one must hold the same bytes (the same build settings)."""
    path = out / name
    blob = _encode(name, data)
    if path.exists():
        if path.read_bytes() != blob:
            raise ValueError(f"{path} exists with different content: {out} holds a build with other settings "
                             "(use another out_dir, or the settings it was built with)")
        return
    atomic.write_file(path, blob)


def _manifest_path(out: Path, i: int, n: int) -> Path:
    return out / ("manifest.jsonl" if n == 1 else f"manifest-{i}-of-{n}.jsonl")


def _manifests(out: Path) -> list[Path]:
    """The manifests of every shard layout in ``out``, least recently written first."""
    return sorted(out.glob("manifest*.jsonl"), key=lambda p: (p.stat().st_mtime_ns, p.name))


def _manifest_records(path: Path) -> list[dict]:
    """The records of one manifest in the order written, less lines cut short by a crash."""
    recs = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("name"), str) and isinstance(rec.get("index"), int):
            recs.append(rec)
    return recs


def _digest(blob: bytes) -> dict:
    return {"bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}


def _digests_on_disk(folder: Path, files: Sequence[str]) -> dict | None:
    """``{file: digest}`` of an item's files as they are on disk; None if one is missing."""
    paths = [folder / f for f in files]
    if not all(p.is_file() for p in paths):
        return None
    return {f: _digest(p.read_bytes()) for f, p in zip(files, paths)}


def read_manifest(out_dir) -> list[dict]:
    """Every finished item listed in the manifests of ``out_dir`` (all shards), sorted by index; of an
    item listed more than once (re-rendered after damage, or under several shard layouts) the latest
    record: the last line of the most recently written manifest."""
    seen: dict[str, dict] = {}
    for path in _manifests(Path(out_dir)):
        for rec in _manifest_records(path):
            seen[rec["name"]] = rec
    return sorted(seen.values(), key=lambda r: r["index"])


def read_png(path) -> np.ndarray:
    """A PNG written by :func:`build` as uint8 (H, W) or (H, W, 3) RGB / (H, W, 4) RGBA."""
    a = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise ValueError(f"cannot read a PNG at {path}")
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGR2RGB if a.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    return a


def read_npz(path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` written by :func:`build`."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def build(items: Sequence[Item], render_one: Callable[[Item, int], Mapping[str, Any]], out_dir, *,
          seed: int = 0, shared: Mapping[str, Any] | None = None, shard: tuple[int, int] = (0, 1),
          progress: bool = True, desc: str = "render") -> BuildResult:
    """Render shard ``shard = (i, n)`` of ``items`` into ``out_dir`` (see the module docstring).

    ``render_one(item, seed)`` returns ``{file: data}`` with exactly ``item.files`` as keys; ``seed`` is
    :func:`item_seed` ``(seed, item.index)``. All of an item's files are encoded before any is
    written, then each is written atomically; the item is finished (and listed in the manifest with
    each file's size and sha256) when the last one is in place. On a rerun an item counts as finished
    only when a manifest record's digests match its files on disk; otherwise it renders again.
    ``shared``: root files (same formats) written once; an existing one with other content raises
    ValueError before anything renders. An exception in ``render_one`` stops the build; finished items
    stay, and rerunning resumes. Returns a :class:`BuildResult`.
    """
    i, n = _check_shard(shard)
    seed = checks.integer(seed, "seed")
    items = _check_items(items)
    if not callable(render_one):
        raise ValueError("render_one must be callable as render_one(item, seed)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, data in (shared or {}).items():
        if not (_NAME.fullmatch(name) and os.path.splitext(name)[1] in FORMATS) or name.startswith("manifest"):
            raise ValueError(f"shared file {name!r} must be a plain .png/.npz/.json name, not a manifest")
        _write_shared(out, name, data)
    manifest = _manifest_path(out, i, n)
    records: dict[str, list[tuple[Path, dict]]] = {}      # item name -> (manifest, record) of every layout
    for path in _manifests(out):
        for r in _manifest_records(path):
            records.setdefault(r["name"], []).append((path, r))
    rendered, skipped = [], []
    # A crash mid-line leaves no newline at the end: start a fresh line so the next record stays parseable.
    cut = [False]
    if manifest.exists() and manifest.stat().st_size:
        with open(manifest, "rb") as fh:
            fh.seek(-1, os.SEEK_END)
            cut[0] = fh.read(1) != b"\n"

    def note(rec: dict) -> None:
        with open(manifest, "a") as fh:
            fh.write(("\n" if cut[0] else "") + json.dumps(rec) + "\n")
        cut[0] = False

    bar = tqdm(items[i::n], desc=desc, unit="item", disable=not progress)
    for it in bar:
        folder = out / it.name
        s = item_seed(seed, it.index)
        recs = records.get(it.name, [])
        disk = _digests_on_disk(folder, it.files) if recs else None
        proofs = [path for path, r in recs if disk is not None and r.get("files") == disk]
        if proofs:
            skipped.append(it.name)
            if manifest not in proofs:      # finished under another shard layout: list it here too
                note({"name": it.name, "index": it.index, "seed": s, "files": disk})
            continue
        t0 = time.perf_counter()
        result = render_one(it, s)
        if not isinstance(result, Mapping) or set(result) != set(it.files):
            got = sorted(result) if isinstance(result, Mapping) else type(result).__name__
            raise ValueError(f"render_one({it.name!r}) must return exactly the files {sorted(it.files)}, got {got}")
        blobs = {}
        for f in it.files:
            try:
                blobs[f] = _encode(f, result[f])
            except ValueError as e:
                raise ValueError(f"item {it.name!r}, file {f!r}: {e}") from None
        folder.mkdir(parents=True, exist_ok=True)
        for f in it.files:
            atomic.write_file(folder / f, blobs[f])
        rendered.append(it.name)
        note({"name": it.name, "index": it.index, "seed": s, "files": {f: _digest(blobs[f]) for f in it.files},
              "seconds": round(time.perf_counter() - t0, 3)})
        bar.set_postfix(rendered=len(rendered), skipped=len(skipped))
    return BuildResult(tuple(rendered), tuple(skipped), manifest)


# ------------------------------------------------------------------------------------------- subjects

def subject_identity(subject: int, seed: int = 0, face_model: FaceModel | str | None = None):
    """The face model's identity of ``subject`` (SynthFaceDB: identity ``subject`` of ``build_database``
    with this ``seed``)
    (``split(split(PRNGKey(seed), 3)[0], n)[subject]``; JAX's partitionable threefry makes ``split``
    prefix-consistent, so splitting ``subject + 1`` keys gives the same key as any larger ``n``)."""
    subject, seed = checks.integer(subject, "subject"), checks.integer(seed, "seed")
    key_id = jax.random.split(jax.random.PRNGKey(seed), 3)[0]
    return get_face_model(face_model).sample_identity(jax.random.split(key_id, subject + 1)[subject])


def split_subjects(n: int = 47, train: int = 24, seed: int = 0) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The thesis's random subject split of its in-house 4K landmark set (Sec. 2.3.3, "Training Data": 47
    subjects, 24 for training, 23 for testing): a permutation of ``range(n)`` drawn with ``seed``;
    returns the sorted ``(train ids, test ids)``."""
    n, train = checks.integer(n, "n", 2), checks.integer(train, "train", 1)
    if train >= n:
        raise ValueError(f"need 1 <= train < n, got train={train}, n={n}")
    order = np.random.default_rng(checks.integer(seed, "seed")).permutation(n)
    return tuple(sorted(int(s) for s in order[:train])), tuple(sorted(int(s) for s in order[train:]))


# ------------------------------------------------------------------------------------ shared settings

def _check_subjects(subjects) -> tuple[int, ...]:
    if isinstance(subjects, (int, np.integer, str)) or subjects is None:
        raise ValueError(f"subjects must be a sequence of non-negative integers, got {subjects!r}")
    s = tuple(checks.integer(x, "subject") for x in subjects)
    if not s or len(set(s)) != len(s):
        raise ValueError(f"subjects must be a non-empty sequence of distinct integers, got {subjects!r}")
    return s


def _check_expressions(expressions, fm) -> tuple[str, ...]:
    if expressions is None:
        return tuple(fm.expressions)
    if isinstance(expressions, str):
        raise ValueError(f"expressions must be a sequence of names, got the string {expressions!r}")
    e = tuple(expressions)
    bad = [x for x in e if x not in fm.expressions]
    if not e or bad or len(set(e)) != len(e):
        raise ValueError(f"expressions must be distinct names from the face model's expressions; bad or repeated: "
                         f"{bad or e}")
    return e


def _resized(cam: _camera.Camera, size: int) -> _camera.Camera:
    """The same camera with a ``size`` x ``size`` image: K scales with the image (pixel coordinates with
    centres at +0.5 scale exactly)."""
    if int(cam.width) != int(cam.height):
        raise ValueError(f"cannot rescale a {cam.width}x{cam.height} camera to a square resolution; "
                         "pass resolution=None to keep the cameras' own sizes")
    k = np.asarray(cam.K, np.float64).copy()
    k[:2] *= size / int(cam.width)
    return _camera.Camera(np.asarray(k, np.float32), np.asarray(cam.world_to_camera, np.float32), size, size)


def _views(views, resolution: int | None) -> dict[str, tuple[str, _camera.Camera]]:
    """stem -> (view name, camera): a rig kind (built at ``resolution``) or a dict name -> Camera."""
    if isinstance(views, str):
        if resolution is None:
            raise ValueError("a rig name needs a resolution (resolution=None keeps given cameras' sizes)")
        cams = _camera.rig(views, width=resolution, height=resolution)
    elif isinstance(views, Mapping) and views:
        cams = {}
        for name, cam in views.items():
            cam = _camera.check_camera(cam)
            cams[name] = cam if resolution is None else _resized(cam, resolution)
    else:
        raise ValueError(f"views must be a rig name {_camera.RIGS} or a non-empty dict name -> Camera, got {views!r}")
    out = {}
    for name, cam in cams.items():
        stem = str(name).replace("/", "_")
        if not _NAME.fullmatch(stem) or stem in out:
            raise ValueError(f"view name {name!r} must be letters, digits, '_ . - /' and distinct after '/' -> '_'")
        out[stem] = (str(name), cam)
    return out


@functools.lru_cache(maxsize=1)
def _studio() -> np.ndarray:
    env = _lighting.studio()
    env.flags.writeable = False                       # shared by every build of the process
    return env


def _render_settings(spp, irradiance_samples, envmap, light_yaw_deg, specular, exposure) -> tuple[np.ndarray, dict]:
    spp = checks.integer(spp, "spp", 1)
    irradiance_samples = checks.integer(irradiance_samples, "irradiance_samples", 2)
    for name, x, lo, hi in (("light_yaw_deg", light_yaw_deg, 0.0, 180.0), ("specular", specular, 0.0, 1.0),
                            ("exposure", exposure, 1e-12, math.inf)):
        if isinstance(x, bool) or not (isinstance(x, (int, float, np.floating, np.integer)) and math.isfinite(x)
                                       and lo <= x <= hi):
            raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {x!r}")
    env = _studio() if envmap is None else np.ascontiguousarray(envmap, np.float32)
    if env.ndim != 3 or env.shape[2] != 3 or not np.isfinite(env).all() or env.min() < 0:
        raise ValueError(f"envmap must be a finite, non-negative (H, W, 3) lat-long map, got shape {env.shape}")
    return env, {"spp": spp, "irradiance_samples": irradiance_samples,
                 "envmap_sha256": hashlib.sha256(env.tobytes() + str(env.shape).encode()).hexdigest(),
                 "light_yaw_deg": float(light_yaw_deg), "specular": float(specular), "exposure": float(exposure)}


def _camera_doc(cam: _camera.Camera) -> dict:
    return {"K": np.asarray(cam.K, np.float64), "world_to_camera": np.asarray(cam.world_to_camera, np.float64),
            "width": int(cam.width), "height": int(cam.height)}


def _settings(kind: str, seed: int, fm, top, **kw) -> dict:
    mi = _mitsuba.mi()
    return {"dataset": kind, "format_version": 1, "seed": seed, "face_model": fm.name, "generator_version": fm.version,
            "mitsuba": f"{mi.__version__} {_mitsuba.variant()}", "n_vertices": int(len(top.uv)),
            "n_faces": int(len(top.faces)), "topology_sha256": hashlib.sha256(
                np.ascontiguousarray(top.uv, np.float32).tobytes()
                + np.ascontiguousarray(top.faces, np.int64).tobytes()).hexdigest(), **kw}


def _fn_name(fn) -> str | None:
    if fn is None:
        return None
    if not callable(fn):
        raise ValueError(f"extras_fn must be a callable extras_fn(ident, b) -> dict of Mitsuba shapes, got {fn!r}")
    if isinstance(fn, functools.partial):   # e.g. partial(head.scene, hair="strands"): keep the settings
        args = [*map(repr, fn.args), *(f"{k}={v!r}" for k, v in sorted(fn.keywords.items()))]
        return f"{_fn_name(fn.func)}({', '.join(args)})"
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"


def _uv_barycentrics(top, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh triangle (n,) (-1 outside) holding each UV point of ``q`` (n, 2), and its barycentric
    weights (n, 3). The UV layout is a planar triangulation (SynthFaceDB's grids and Delaunay
    samplings), so matplotlib's trapezoid map finds the triangles."""
    import matplotlib.tri as mtri

    uv, f = np.asarray(top.uv, np.float64), np.asarray(top.faces, np.int64)
    try:
        tri = np.asarray(mtri.Triangulation(uv[:, 0], uv[:, 1], f).get_trifinder()(q[:, 0], q[:, 1]))
    except (ValueError, RuntimeError):          # not a valid planar triangulation: no mesh points
        return np.full(len(q), -1), np.zeros((len(q), 3))
    a, b, c = (uv[f[np.maximum(tri, 0), k]] for k in range(3))
    m = np.stack([b - a, c - a], -1)                                   # (n, 2, 2)
    lam = np.linalg.solve(m, (q - a)[..., None])[..., 0]
    return tri, np.c_[1.0 - lam.sum(1), lam]


class _Faces:
    """Per-process cache of one subject-expression's geometry (items come grouped by subject and
    expression, so consecutive views reuse the mesh and its diffusion factorisation)."""

    def __init__(self, fm, seed: int, top, diffusion: bool, layouts: tuple[str, ...]):
        self.fm, self.seed, self.top, self.diffusion, self.layouts = fm, seed, top, diffusion, layouts
        self.get = functools.lru_cache(maxsize=2)(self._get)
        self.ident = functools.lru_cache(maxsize=8)(lambda subject: subject_identity(subject, self.seed, fm))
        self.bary = functools.lru_cache(maxsize=2)(
            lambda layout: _uv_barycentrics(top, np.asarray(fm.landmark_uv(layout), np.float64)))

    def _get(self, subject: int, expression: str) -> dict:
        fm = self.fm
        ident, b = self.ident(subject), fm.blendweights(expression)
        v = np.asarray(fm.surface(ident, self.top.uv, b), np.float64)
        lms = {lay: np.asarray(fm.surface(ident, fm.landmark_uv(lay), b), np.float64) for lay in self.layouts}
        on_mesh = {}
        for lay, p in lms.items():
            # The same UV points on the rendered (piecewise-linear) mesh: the exact landmarks can sit a
            # chord error (up to ~2 mm on a 5k grid's lips) off it, which the occlusion test must not
            # mistake for occlusion.
            tri, w = self.bary(lay)
            corners = v[np.asarray(self.top.faces)[np.maximum(tri, 0)]]          # (n, 3, 3)
            on_mesh[lay] = np.where((tri >= 0)[:, None], np.einsum("nk,nkd->nd", w, corners), p)
        return {"ident": ident, "b": b, "verts": v,
                "albedo": np.asarray(fm.albedo(ident, self.top.uv, b), np.float64),
                "landmarks": lms, "landmarks_on_mesh": on_mesh,
                "diffusion": _diffusion.prepare(v, self.top.faces) if self.diffusion else False}


def _render(face: dict, top, cam, env: np.ndarray, yaw: float, seed: int, st: dict, extras) -> _skin.SkinRender:
    envmap = _lighting.envmap_emitter(_lighting.rotate(env, yaw) if yaw else env)
    return _skin.render(face["verts"], top.faces, cam, albedo=face["albedo"], uv=top.uv, specular=st["specular"],
                        envmap=envmap, spp=st["spp"], irradiance_samples=st["irradiance_samples"],
                        diffusion=face["diffusion"], seed=seed, exposure=st["exposure"], extras=extras)


def _yaw(seed: int, max_deg: float) -> float:
    return float(np.random.default_rng(seed).uniform(-max_deg, max_deg)) if max_deg else 0.0


# ---------------------------------------------------------------------------------------- visibility

def landmark_visibility(pixels: Float[np.ndarray, "n 2"], distance_mm: Float[np.ndarray, " n"],
                        in_view, depth: Float[np.ndarray, "h w"], focal_px: float,
                        tol_mm: float = 1.5) -> np.ndarray:
    """Occlusion-aware visibility (n,) bool of points seen by a camera whose render has ``depth``.

    ``pixels`` (n, 2) are :func:`facejax.render.camera.project` coordinates, ``distance_mm`` (n,) each
    point's distance from the camera centre (the render's depth is a distance along the ray, not
    camera z), ``in_view`` (n,) the in-image and in-front test of ``project``, ``depth`` (H, W) the
    render's depth image in mm (0 where nothing is hit), ``focal_px`` the focal length in pixels.

    A point is visible when it is in view and not behind the rendered surface:
    ``distance <= max(depth over the 2 x 2 pixels around it) + tol``, with
    ``tol = max(tol_mm, distance / focal_px)``. Why: a pixel's depth averages the surface over the
    pixel, so on a slope a visible point can be up to about a pixel footprint (``distance / focal_px``
    mm) deeper than its own pixel; the largest of the four pixels whose centres surround the point
    brackets it, and the footprint term keeps low resolutions from hiding visible points (1.5 mm is
    the floor at high resolutions). Occluders in front by more than ``tol`` hide the point; the
    decision can flip within about a pixel of an occluding contour.
    """
    px = np.asarray(pixels, np.float64)
    d = np.asarray(distance_mm, np.float64)
    dep = np.asarray(depth, np.float64)
    ok = np.asarray(in_view, bool)
    if px.ndim != 2 or px.shape[1] != 2 or d.shape != (len(px),) or ok.shape != (len(px),) or dep.ndim != 2:
        raise ValueError(f"need pixels (n, 2), distance_mm (n,), in_view (n,) and depth (H, W); got "
                         f"{px.shape}, {d.shape}, {ok.shape}, {dep.shape}")
    if not (np.isfinite(px).all() and np.isfinite(d).all() and np.isfinite(dep).all()):
        raise ValueError("pixels, distance_mm and depth must be finite")
    if not (math.isfinite(focal_px) and focal_px > 0 and math.isfinite(tol_mm) and tol_mm >= 0):
        raise ValueError(f"need focal_px > 0 and tol_mm >= 0, got {focal_px}, {tol_mm}")
    h, w = dep.shape
    c0 = np.floor(px - 0.5).astype(np.int64)               # the pixel centres left of / above the point
    cols = np.clip(c0[:, :1] + np.array([0, 1, 0, 1]), 0, w - 1)
    rows = np.clip(c0[:, 1:] + np.array([0, 0, 1, 1]), 0, h - 1)
    surface = dep[rows, cols].max(axis=1)
    tol = np.maximum(tol_mm, d / focal_px)
    return ok & (d <= surface + tol)


def _landmarks_2d(points3d: np.ndarray, cam: _camera.Camera):
    px, z, in_view = (np.asarray(a) for a in _camera.project(points3d, cam))
    w2c = np.asarray(cam.world_to_camera, np.float64)
    dist = np.linalg.norm(points3d @ w2c[:3, :3].T + w2c[:3, 3], axis=1)
    return px, z, in_view, dist


# ---------------------------------------------------------------------------------------- (a) landmarks

def landmark_images(out_dir, *, subjects: Sequence[int], expressions: Sequence[str] | None = None,
                    views: str | Mapping[str, _camera.Camera] = "thesis", resolution: int | None = 1024,
                    layout: str = "ibug68", spp: int = 64, irradiance_samples: int = 128,
                    vertices=None, envmap: np.ndarray | None = None, light_yaw_deg: float = 0.0,
                    specular: float = 0.5, exposure: float = 1.0, diffusion: bool = True,
                    extras_fn: Callable[[dict, Any], dict] | None = None, occlusion_tol_mm: float = 1.5,
                    save_depth: bool = False, face_model: FaceModel | str | None = None, seed: int = 0,
                    shard: tuple[int, int] = (0, 1),
                    progress: bool = True) -> BuildResult:
    """Landmark-detection images: every subject x expression x view, with exact 2-D landmarks.

    Items ``"<subject:04d>/<expression>/<view>"`` (``/`` in view names becomes ``_``), each with
    ``image.png`` (sRGB, resolution^2), ``mask.png`` (8-bit visible-skin coverage), ``landmarks.json``
    and, with ``save_depth``, ``depth.npz`` (``depth`` (H, W) float32 mm along the ray, 0 off the
    surface). ``landmarks.json`` holds ``points`` (N, 2): :func:`facejax.render.camera.project` of the
    exact 3-D landmarks ``face_model.surface(ident, face_model.landmark_uv(layout), b)`` (pixel centres at +0.5),
    ``points3d`` (N, 3) mm, ``camera_z_mm`` and ``distance_mm`` (N,), ``in_view`` (N,) (inside the image,
    in front of the camera), ``visible`` (N,) (in view and not occluded: :func:`landmark_visibility`
    against the render's depth with ``occlusion_tol_mm``, tested at the landmark's UV point on the
    rendered mesh so that a coarse mesh's chord error is not taken for occlusion), the camera (``K``,
    ``world_to_camera``, ``width``, ``height``) and the subject, expression, view and layout.

    views: a rig kind of :func:`facejax.render.camera.rig` (default the 12-camera ``"thesis"`` rig; its
    8 ``"geometry"`` cameras match the thesis's 8 views per subject) or a dict name -> Camera.
    resolution: one of :data:`LANDMARK_RESOLUTIONS` (square; given cameras are rescaled, which needs
    square cameras) or None to keep the cameras' own sizes (e.g. small test renders). The thesis's
    train/test subjects: :func:`split_subjects`. face_model: any :class:`~facejax.data.face_model.FaceModel`
    or a name (default the ICT model); expressions: names of its expressions (None: all). vertices: the mesh,
    anything the face model's ``mesh`` takes (None: its default; SynthFaceDB: a grid name, a vertex count or a
    ``Topology``; ICT: ``"native"``, ``"face"`` or a vertex count). envmap: (H, W, 3) linear lat-long map
    (default ``lighting.studio()``), turned by a per-item random yaw in ``[-light_yaw_deg, light_yaw_deg]``. extras_fn: optional
    ``extras_fn(ident, b) -> dict`` of Mitsuba shapes (hair, eyes, ...) rendered with the skin; they
    occlude landmarks. Other settings go to :func:`facejax.render.skin.render`.
    """
    if layout not in LAYOUTS or layout not in get_face_model(face_model).landmark_layouts:
        raise ValueError(f"unknown landmark layout {layout!r}; expected one of "
                         f"{tuple(x for x in LAYOUTS if x in get_face_model(face_model).landmark_layouts)}")
    if resolution is not None and resolution not in LANDMARK_RESOLUTIONS:
        raise ValueError(f"resolution must be one of {LANDMARK_RESOLUTIONS} (or None for the cameras' own sizes), "
                         f"got {resolution!r}")
    _check_shard(shard)
    fm = get_face_model(face_model)
    subjects, expressions = _check_subjects(subjects), _check_expressions(expressions, fm)
    if not (isinstance(occlusion_tol_mm, (int, float)) and math.isfinite(occlusion_tol_mm) and occlusion_tol_mm >= 0):
        raise ValueError(f"occlusion_tol_mm must be >= 0, got {occlusion_tol_mm!r}")
    seed, extras_name = checks.integer(seed, "seed"), _fn_name(extras_fn)
    env, st = _render_settings(spp, irradiance_samples, envmap, light_yaw_deg, specular, exposure)
    cams = _views(views, resolution)
    top = fm.mesh(vertices)
    files = ("image.png", "mask.png", "landmarks.json") + (("depth.npz",) if save_depth else ())
    stems = list(cams)
    items = [Item(f"{s:04d}/{e}/{stem}", files, (s * len(fm.expressions) + fm.expressions.index(e)) * len(stems) + k, (s, e, stem))
             for s in subjects for e in expressions for k, stem in enumerate(stems)]
    faces = _Faces(fm, seed, top, diffusion, (layout,))

    def render_one(item: Item, item_seed_: int) -> dict:
        s, e, stem = item.params
        view, cam = cams[stem]
        face = faces.get(s, e)
        extras = extras_fn(face["ident"], face["b"]) if extras_fn is not None else None
        r = _render(face, top, cam, env, _yaw(item_seed_, st["light_yaw_deg"]), item_seed_, st, extras)
        p3 = face["landmarks"][layout]
        px, z, in_view, dist = _landmarks_2d(p3, cam)
        dist_mesh = _landmarks_2d(face["landmarks_on_mesh"][layout], cam)[3]
        visible = landmark_visibility(px, dist_mesh, in_view, r.depth, float(cam.K[0, 0]), occlusion_tol_mm)
        labels = {"subject": s, "expression": e, "view": view, "layout": layout,
                  "pixel_convention": "camera.project: pixel centres at integer + 0.5",
                  "points": px, "points3d": p3, "camera_z_mm": z, "distance_mm": dist,
                  "in_view": in_view, "visible": visible, "camera": _camera_doc(cam)}
        if layout == "ibug68":
            # the manual-annotation convention beside the surface points: the jaw line (0-16) on the
            # occluding contour of this view (facejax.geometry.contour.jaw_contour)
            jaw = _contour.jaw_contour(face["verts"], top.faces, face["landmarks_on_mesh"][layout][:17],
                                       camera_centre_of(cam))
            on_contour = np.where(jaw.moved[:, None], _landmarks_2d(jaw.points, cam)[0], px[:17])   # kept: exact
            labels["points_contour"] = np.concatenate([on_contour, px[17:]])
            labels["contour_moved"] = jaw.moved
        out = {"image.png": to_uint8(r.srgb), "mask.png": to_uint8(r.mask), "landmarks.json": labels}
        if save_depth:
            out["depth.npz"] = {"depth": r.depth.astype(np.float32)}
        return out

    shared = {"dataset.json": _settings(
        "landmark_images", seed, fm, top, resolution=resolution, layout=layout, **st, diffusion=bool(diffusion),
        extras_fn=extras_name, occlusion_tol_mm=float(occlusion_tol_mm), save_depth=bool(save_depth),
        views={stem: {"name": n, **_camera_doc(c)} for stem, (n, c) in cams.items()})}
    return build(items, render_one, out_dir, seed=seed, shared=shared, shard=shard, progress=progress,
                 desc="landmark images")


# ------------------------------------------------------------------------------- (b) projection pairs

def aligned_camera(cam: _camera.Camera, transform: Float[np.ndarray, "3 3"], size: int) -> _camera.Camera:
    """The camera whose ``size`` x ``size`` image *is* the aligned crop: rendering it equals warping
    ``cam``'s image by ``transform`` (a similarity on OpenCV pixels, e.g. :func:`align.ffhq_transform`),
    without resampling.

    With ``A = s Rot`` and offset ``t`` of the transform and centres-at-+0.5 pixels ``p`` of
    :func:`camera.project`: ``q = A (p - 0.5) + t + 0.5 = s f Rot (x, y) / z + A (c - 0.5) + t + 0.5``, so
    the camera turns about its optical axis by ``Rot``, its focal length scales by ``s`` and its principal
    point moves to ``A (c - 0.5) + t + 0.5``. Needs square pixels without skew and a transform without
    reflection or shear."""
    cam = _camera.check_camera(cam)
    t = np.asarray(transform, np.float64)
    if t.shape != (3, 3) or not np.isfinite(t).all():
        raise ValueError(f"transform must be a finite (3, 3) matrix, got {t.shape}")
    a, off = t[:2, :2], t[:2, 2]
    s = math.sqrt(abs(np.linalg.det(a)))
    if not (np.allclose(t[2], [0, 0, 1]) and s > 0 and np.linalg.det(a) > 0
            and np.allclose(a @ a.T, s * s * np.eye(2), atol=1e-9 * s * s)):
        raise ValueError("transform must be a similarity (rotation, uniform scale, translation; no reflection)")
    k = np.asarray(cam.K, np.float64)
    if abs(k[0, 1]) > 1e-9 * k[0, 0] or abs(k[0, 0] - k[1, 1]) > 1e-6 * k[0, 0]:
        raise ValueError("aligned_camera needs square pixels without skew (fx == fy)")
    size = checks.integer(size, "size", 1)
    rot = a / s
    c = a @ (k[:2, 2] - 0.5) + off + 0.5
    k2 = np.array([[s * k[0, 0], 0.0, c[0]], [0.0, s * k[0, 0], c[1]], [0.0, 0.0, 1.0]])
    turn = np.eye(4)
    turn[:2, :2] = rot
    w2c = turn @ np.asarray(cam.world_to_camera, np.float64)
    return _camera.Camera(np.asarray(k2, np.float32), np.asarray(w2c, np.float32), size, size)


def projection_pairs(out_dir, *, subjects: Sequence[int], expressions: Sequence[str] | None = None,
                     views: str | Mapping[str, _camera.Camera] = "frontal", resolution: int = 256,
                     extras_fn: Callable[[dict, Any], dict] | None = None, spp: int = 64,
                     irradiance_samples: int = 128, vertices=None, envmap: np.ndarray | None = None,
                     light_yaw_deg: float = 0.0, specular: float = 0.5, exposure: float = 1.0,
                     diffusion: bool = True, face_model: FaceModel | str | None = None, seed: int = 0,
                     shard: tuple[int, int] = (0, 1), progress: bool = True) -> BuildResult:
    """FFHQ-aligned render pairs for StyleGAN2 projection (thesis Sec. 5.3.3): the complete head and
    the skin alone, same head, lighting, camera and seed.

    The FFHQ transform comes from the ibug68 landmarks projected into the source camera (``views``: a
    rig kind, built at ``resolution``, default the frontal camera, or a dict name -> Camera used as
    given); both renders are made directly in :func:`aligned_camera` (no resampling). Items
    ``"<subject:04d>/<expression>/<view>"`` with ``complete.png`` (sRGB; with ``extras_fn(ident, b)`` the
    extra shapes of a full head, e.g. ``facejax.synth.head.scene``; without it the skin-only render),
    ``skin.png`` (sRGB, skin only), ``mask.png`` (the aligned skin mask M_k of the skin-only render,
    8-bit coverage), ``complete_mask.png`` (the skin still visible in the complete render) and
    ``alignment.json``: ``transform`` (3, 3) from source-camera to aligned pixels (OpenCV convention, for
    ``align.warp_image`` / ``align.unwarp_image`` to warp a composite back: ``unwarp_image(img,
    transform, (source height, source width))``), its ``inverse``, the ``source`` and ``aligned`` cameras,
    ``landmarks_source`` / ``landmarks_aligned`` (68, 2) (OpenCV pixels), ``light_yaw_deg`` and the
    subject, expression and view. resolution: a StyleGAN2 size in {64, ..., 1024}.

    For the full heads of :mod:`facejax.synth.head` pass ``extras_fn=head.scene`` (strand hair:
    ``functools.partial(head.scene, hair="strands")``) and
    ``vertices=head.open_topology(sf.topology.grid_for("50k"))``: the closed SynthFaceDB sheet covers
    the eyes and the mouth, the open one lets them show, and its skin mask then leaves them out (thesis
    Sec. 5.3.3: eyes and inner mouth are not skin). ``extras_fn`` is only called, never imported here.
    """
    if resolution not in _PROJECTION_SIZES:
        raise ValueError(f"resolution must be one of {_PROJECTION_SIZES}, got {resolution!r}")
    _check_shard(shard)
    fm = get_face_model(face_model)
    subjects, expressions = _check_subjects(subjects), _check_expressions(expressions, fm)
    seed, extras_name = checks.integer(seed, "seed"), _fn_name(extras_fn)
    env, st = _render_settings(spp, irradiance_samples, envmap, light_yaw_deg, specular, exposure)
    cams = _views(views, resolution if isinstance(views, str) else None)
    top = fm.mesh(vertices)
    files = ("complete.png", "skin.png", "mask.png", "complete_mask.png", "alignment.json")
    stems = list(cams)
    items = [Item(f"{s:04d}/{e}/{stem}", files, (s * len(fm.expressions) + fm.expressions.index(e)) * len(stems) + k, (s, e, stem))
             for s in subjects for e in expressions for k, stem in enumerate(stems)]
    faces = _Faces(fm, seed, top, diffusion, ("ibug68",))

    def render_one(item: Item, item_seed_: int) -> dict:
        s, e, stem = item.params
        view, src = cams[stem]
        face = faces.get(s, e)
        px, _, in_view, _ = _landmarks_2d(face["landmarks"]["ibug68"], src)
        lm_src = px.astype(np.float64) - 0.5                # camera.project -> OpenCV pixel centres
        transform = _align.ffhq_transform(lm_src, resolution)
        cam = aligned_camera(src, transform, resolution)
        yaw = _yaw(item_seed_, st["light_yaw_deg"])
        skin_only = _render(face, top, cam, env, yaw, item_seed_, st, None)
        complete = skin_only if extras_fn is None else _render(face, top, cam, env, yaw, item_seed_, st,
                                                               extras_fn(face["ident"], face["b"]))
        return {"complete.png": to_uint8(complete.srgb), "skin.png": to_uint8(skin_only.srgb),
                "mask.png": to_uint8(skin_only.mask), "complete_mask.png": to_uint8(complete.mask),
                "alignment.json": {"subject": s, "expression": e, "view": view, "light_yaw_deg": yaw,
                                   "pixel_convention": "OpenCV: pixel centres at integers (facejax.render.align)",
                                   "transform": transform, "inverse": _align.invert(transform),
                                   "source": _camera_doc(src), "aligned": _camera_doc(cam),
                                   "landmarks_source": lm_src, "landmarks_source_in_view": in_view,
                                   "landmarks_aligned": _align.warp_points(lm_src, transform)}}

    shared = {"dataset.json": _settings(
        "projection_pairs", seed, fm, top, resolution=resolution, **st, diffusion=bool(diffusion), extras_fn=extras_name,
        views={stem: {"name": n, **_camera_doc(c)} for stem, (n, c) in cams.items()})}
    return build(items, render_one, out_dir, seed=seed, shared=shared, shard=shard, progress=progress,
                 desc="projection pairs")


# ------------------------------------------------------------------------------------- (c) multi-view

def multiview(out_dir, *, subjects: Sequence[int], expressions: Sequence[str] | None = None,
              rig: str | Mapping[str, _camera.Camera] = "thesis", resolution: int | None = 1024, spp: int = 64,
              irradiance_samples: int = 128, vertices=None, envmap: np.ndarray | None = None,
              specular: float = 0.5, exposure: float = 1.0, diffusion: bool = True,
              extras_fn: Callable[[dict, Any], dict] | None = None, seed: int = 0,
              face_model: FaceModel | str | None = None, shard: tuple[int, int] = (0, 1),
              progress: bool = True) -> BuildResult:
    """Calibrated multi-view captures for registration: one item per subject x expression, every camera.

    Root files: ``cameras.json`` (per camera, keyed by file stem: ``name``, ``K`` (3, 3),
    ``world_to_camera`` (4, 4) OpenCV convention, mm, ``width``, ``height``), ``topology.npz`` (``uv``,
    ``faces`` of the rendered mesh) and ``dataset.json``. Items ``"<subject:04d>/<expression>"`` with, per
    camera stem (``"left/geo0"`` -> ``"left_geo0"``), ``<stem>.png`` (sRGB) and ``<stem>_mask.png``, plus
    ``depth.npz`` (one (H, W) float32 depth map in mm along the ray per stem) and ``geometry.npz``
    (ground truth: ``verts`` (V, 3) float32 mm and ``landmarks_ibug68`` (68, 3), the layout whose 51
    inner points registration uses; other layouts follow from :func:`subject_identity`). All cameras
    of an item share its seed and lighting, so the skin's shading (irradiance and diffusion) is
    identical in every view, like a synchronised capture.

    rig: a rig kind of :func:`facejax.render.camera.rig` (at ``resolution``) or a dict name -> Camera
    (rescaled to a square ``resolution``, or kept as given with None). Other settings as in
    :func:`landmark_images`.
    """
    if resolution is not None:
        checks.integer(resolution, "resolution", 1)
    _check_shard(shard)
    fm = get_face_model(face_model)
    subjects, expressions = _check_subjects(subjects), _check_expressions(expressions, fm)
    seed, extras_name = checks.integer(seed, "seed"), _fn_name(extras_fn)
    env, st = _render_settings(spp, irradiance_samples, envmap, 0.0, specular, exposure)
    cams = _views(rig, resolution)
    top = fm.mesh(vertices)
    files = tuple(f for stem in cams for f in (f"{stem}.png", f"{stem}_mask.png")) + ("depth.npz", "geometry.npz")
    items = [Item(f"{s:04d}/{e}", files, s * len(fm.expressions) + fm.expressions.index(e), (s, e))
             for s in subjects for e in expressions]
    faces = _Faces(fm, seed, top, diffusion, ("ibug68",))

    def render_one(item: Item, item_seed_: int) -> dict:
        s, e = item.params
        face = faces.get(s, e)
        extras = extras_fn(face["ident"], face["b"]) if extras_fn is not None else None
        out, depth = {}, {}
        for stem, (_, cam) in cams.items():
            r = _render(face, top, cam, env, 0.0, item_seed_, st, extras)
            out[f"{stem}.png"], out[f"{stem}_mask.png"] = to_uint8(r.srgb), to_uint8(r.mask)
            depth[stem] = r.depth.astype(np.float32)
        out["depth.npz"] = depth
        out["geometry.npz"] = {"verts": face["verts"].astype(np.float32),
                               **{f"landmarks_{k}": v.astype(np.float32) for k, v in face["landmarks"].items()}}
        return out

    shared = {"cameras.json": {stem: {"name": n, **_camera_doc(c)} for stem, (n, c) in cams.items()},
              "topology.npz": {"uv": np.asarray(top.uv, np.float32), "faces": np.asarray(top.faces, np.int32)},
              "dataset.json": _settings("multiview", seed, fm, top, resolution=resolution, **st,
                                        diffusion=bool(diffusion), extras_fn=extras_name)}
    return build(items, render_one, out_dir, seed=seed, shared=shared, shard=shard, progress=progress,
                 desc="multiview")
