"""The ``facejax`` command: ``doctor``, ``demo``, ``generate``."""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys

__all__ = ["main", "doctor"]

from facejax.data.face_models import DEFAULT_FACE_MODEL, FACE_MODELS   # names only: loads no model

_PACKAGES = ("jax", "jaxlib", "optax", "optimistix", "lineax", "jaxopt", "numpy", "scipy", "trimesh", "igl",
             "cv2", "mitsuba", "drjit", "cholespy", "safetensors", "tqdm", "matplotlib", "jaxtyping")


def _mitsuba_variant() -> str:
    """The Mitsuba variant rendering uses here: ``llvm_ad_rgb`` if it renders a tiny scene in a
    subprocess (a broken LLVM aborts the process rather than raising), else ``scalar_rgb``."""
    from facejax.render import _mitsuba

    for variant in (_mitsuba.PREFERRED, _mitsuba.FALLBACK):
        if _mitsuba.probe(variant):
            return variant
    return "none"


def doctor() -> dict:
    """Versions, devices, the Mitsuba variant that works, and missing optional pieces."""
    report = {"python": platform.python_version(), "platform": platform.platform(), "packages": {}, "missing": []}
    for name in _PACKAGES:
        try:
            mod = importlib.import_module(name)
            report["packages"][name] = getattr(mod, "__version__", "installed")
        except Exception as exc:  # noqa: BLE001 - report whatever stops an import
            report["missing"].append(f"{name}: {exc.__class__.__name__}: {exc}")
    try:
        import jax
        report["devices"] = [str(d) for d in jax.devices()]
    except Exception as exc:  # noqa: BLE001
        report["devices"] = [f"unavailable: {exc}"]
    report["mitsuba_variant"] = _mitsuba_variant() if "mitsuba" in report["packages"] else "none"
    if report["mitsuba_variant"] != "llvm_ad_rgb":
        report["missing"].append("Mitsuba llvm_ad_rgb does not run (install Debian's libllvm19); "
                                 "rendering falls back to scalar_rgb")
    return report


def _int_at_least(lo: int, why: str = ""):
    """An argparse ``type``: a decimal integer >= ``lo``, else argparse's usage error (exit code 2)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}{why}, got {text!r}")
        return value
    return parse


positive_int, non_negative_int = _int_at_least(1), _int_at_least(0)


def resolution(text: str) -> str:
    """An argparse ``type``: a SynthFaceDB grid name (:data:`facejax.data.synthfaces.topology.RESOLUTIONS`)."""
    from facejax.data.synthfaces.topology import RESOLUTIONS   # here, so doctor and demo need not import it

    if text not in RESOLUTIONS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(RESOLUTIONS)}, got {text!r}")
    return text


def face_model_name(text: str) -> str:
    """An argparse ``type``: a face model the package ships (:data:`facejax.data.face_models.FACE_MODELS`)."""
    if text not in FACE_MODELS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(FACE_MODELS)}, got {text!r}")
    return text


def folder(text: str) -> str:
    """An argparse ``type``: a non-empty path."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a folder path, got an empty string")
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="facejax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("doctor", help="report versions, devices and the working Mitsuba variant")
    p_demo = sub.add_parser("demo", help="sample faces of the default face model, draw and render them, train a tiny model")
    p_demo.add_argument("--out", type=folder, default="out/demo")
    p_demo.add_argument("--face-model", type=face_model_name, default=DEFAULT_FACE_MODEL,
                        help="ict (real anatomy, the default) or synthfaces (procedural)")
    p_demo.add_argument("--identities", type=_int_at_least(2, " (one is held out for validation)"), default=8)
    p_demo.add_argument("--steps", type=positive_int, default=300)
    p_gen = sub.add_parser("generate", help="build a SynthFaceDB database")
    p_gen.add_argument("--out", type=folder, default=None, help="folder (default: the cache's default database)")
    p_gen.add_argument("--identities", type=positive_int, default=224)
    p_gen.add_argument("--resolution", type=resolution, default="5k", help="mesh grid (topology.RESOLUTIONS)")
    p_gen.add_argument("--seed", type=non_negative_int, default=0)
    p_gen.add_argument("--sequences", type=non_negative_int, default=100)
    p_gen.add_argument("--store-performance-meshes", action="store_true")
    p_gen.add_argument("--overwrite", action="store_true",
                       help="replace a complete database in --out that was built with another config")
    args = parser.parse_args(argv)
    if args.command == "generate" and args.overwrite and args.out is None:
        p_gen.error("argument --overwrite: needs --out (the cache's default database is never replaced)")
    if args.command == "doctor":
        print(json.dumps(doctor(), indent=1))
    elif args.command == "demo":
        from facejax import demo
        print(json.dumps(demo.run(args.out, n_identities=args.identities, steps=args.steps,
                                  face_model=args.face_model), indent=1))
    elif args.command == "generate":
        from facejax.data.synthfaces import database as sfdb
        cfg = sfdb.DatabaseConfig(n_identities=args.identities, resolution=args.resolution, seed=args.seed,
                                  n_validation=min(24, args.identities - 1), n_sequences=args.sequences,
                                  store_performance_meshes=args.store_performance_meshes)
        db = sfdb.default_database(cfg) if args.out is None else sfdb.load_database(
            sfdb.build_database(cfg, args.out, overwrite=args.overwrite))
        print(json.dumps({"path": str(db.path), "verts": list(db.verts.shape), "sequences": db.n_sequences}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
