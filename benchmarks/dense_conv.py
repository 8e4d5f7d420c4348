"""Throughput of the jitted dense and conv2d layers against XLA's own ops called directly.

facejax.nn.dense (x W + b) vs ``jnp.dot(x, W) + b``, and facejax.nn.conv (NHWC, 3x3, SAME) vs
``lax.conv_general_dilated(...) + b``: the same arithmetic, so a ratio near 1 shows the wrappers add
no overhead. Reported as GFLOP/s (2 multiply-adds counted per weight use; the bias add is ignored).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from benchmarks import _harness
from facejax.nn import conv, dense

NAME = "dense_conv"
# (rows, d_in, d_out) and (batch, H, W, C_in, k, C_out)
DENSE = [(4096, 1024, 1024)]
CONV = [(8, 64, 64, 64, 3, 64)]
DENSE_QUICK = [(512, 256, 256)]
CONV_QUICK = [(2, 32, 32, 16, 3, 16)]


def main(argv: list[str] | None = None):
    p = _harness.parser(NAME, __doc__)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--max-seconds", type=float, default=5.0, help="timing budget per function and size")
    args = p.parse_args(argv)
    timing = dict(repeats=args.repeats, max_seconds=args.max_seconds)
    key = jax.random.PRNGKey(0)
    rows = []

    ours = jax.jit(dense.apply)
    peer = jax.jit(lambda prm, x: jnp.dot(x, prm["w"]) + prm["b"])
    for n, d_in, d_out in (DENSE_QUICK if args.quick else DENSE):
        kp, kx = jax.random.split(key)
        prm = dense.init(kp, d_in, d_out)
        x = jax.random.normal(kx, (n, d_in))
        rows.append(_compare("dense", {"rows": n, "d_in": d_in, "d_out": d_out}, 2.0 * n * d_in * d_out,
                             ours, peer, "jnp.dot", (prm, x), timing))

    ours = jax.jit(conv.apply)
    peer = jax.jit(lambda prm, x: jax.lax.conv_general_dilated(
        x, prm["w"], (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")) + prm["b"])
    for b, h, w, c_in, k, c_out in (CONV_QUICK if args.quick else CONV):
        kp, kx = jax.random.split(key)
        prm = conv.init(kp, c_in, c_out, k)
        x = jax.random.normal(kx, (b, h, w, c_in))
        flops = 2.0 * b * h * w * c_in * c_out * k * k
        rows.append(_compare("conv2d", {"batch": b, "height": h, "width": w, "in_ch": c_in, "kernel": k,
                                        "out_ch": c_out}, flops, ours, peer, "lax.conv_general_dilated",
                             (prm, x), timing))
    return _harness.write_record(NAME, {"settings": {"repeats": args.repeats, "max_seconds": args.max_seconds,
                                                     "quick": args.quick}, "rows": rows}, args.out)


def _compare(name, sizes, flops, ours, peer, peer_name, args, timing):
    t = _harness.time_fn(ours, *args, **timing)
    tp = _harness.time_fn(peer, *args, **timing)
    r = _harness.row(name, sizes, t, peer_name=peer_name, peer_timing=tp, flops=flops,
                     gflops_per_s=flops / t["median_s"] / 1e9)
    r["peer"]["gflops_per_s"] = flops / tp["median_s"] / 1e9
    print(f"{name:>7} {sizes}: {r['gflops_per_s']:.1f} GFLOP/s, {peer_name} {r['peer']['gflops_per_s']:.1f} "
          f"GFLOP/s, time ratio {r['ratio']:.3f}", flush=True)
    return r


if __name__ == "__main__":
    main()
