"""XCA (facejax.nn.xca) vs standard multi-head self-attention (facejax.nn.attention): jitted forward.

Width 128, 4 heads, batch 1, N = 1k ... 64k tokens: time and compiled peak memory of both (thesis
Sec. 3.3.1: XCA memory grows linearly in N, attention quadratically). Attention sizes whose (B, heads, N, N)
float32 matrix exceeds ``--budget-gib``, or whose compiled peak exceeds 60% of the memory available
now, are recorded as skipped with the reason. Ratios are XCA / attention (< 1: XCA is cheaper).
"""

from __future__ import annotations

from functools import partial

import jax

from benchmarks import _harness
from facejax.nn import attention, xca

NAME = "xca_vs_attention"
SIZES = [1024, 2048, 4096, 8192, 16384, 32768, 65536]
QUICK_SIZES = [1024, 2048, 4096]


def main(argv: list[str] | None = None):
    p = _harness.parser(NAME, __doc__)
    p.add_argument("--sizes", default=None, help="comma-separated token counts (overrides --quick)")
    p.add_argument("--dim", type=int, default=128)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--budget-gib", type=float, default=4.0, help="largest attention matrix to run")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--max-seconds", type=float, default=5.0, help="timing budget per function and size")
    args = p.parse_args(argv)
    sizes = _harness.sizes(args.sizes, SIZES, QUICK_SIZES, args.quick)

    k_att, k_xca, k_x = jax.random.split(jax.random.PRNGKey(0), 3)
    p_att = attention.init(k_att, args.dim, heads=args.heads)
    p_xca = xca.init(k_xca, args.dim, heads=args.heads)
    f_att = jax.jit(partial(attention.apply, heads=args.heads))
    f_xca = jax.jit(partial(xca.apply, heads=args.heads))
    timing = dict(repeats=args.repeats, max_seconds=args.max_seconds, warmup=1)  # compiled ahead: 1 warm-up

    rows = []
    print(f"{'N':>7} {'xca ms':>9} {'attn ms':>9} {'t ratio':>8} {'xca MiB':>9} {'attn MiB':>9} {'m ratio':>8}")
    for n in sizes:
        sizes_row = {"tokens": n, "dim": args.dim, "heads": args.heads, "batch": args.batch}
        x = jax.random.normal(k_x, (args.batch, n, args.dim))
        c_xca = f_xca.lower(p_xca, x).compile()
        mem_xca = _harness.peak_memory(c_xca)
        t_xca = _harness.time_fn(c_xca, p_xca, x, **timing)

        matrix = args.batch * args.heads * n * n * 4
        reason, c_att, mem_att = None, None, None
        if matrix > args.budget_gib * 2 ** 30:
            reason = f"attention matrix {matrix / 2 ** 30:.1f} GiB exceeds the {args.budget_gib} GiB budget"
        else:
            c_att = f_att.lower(p_att, x).compile()
            mem_att = _harness.peak_memory(c_att)
            avail = _harness.available_memory_bytes()
            if mem_att and avail and mem_att["total_bytes"] > 0.6 * avail:
                reason = (f"compiled attention needs {mem_att['total_bytes'] / 2 ** 30:.1f} GiB, "
                          f"over 60% of the {avail / 2 ** 30:.1f} GiB available")
        if reason is None:
            t_att = _harness.time_fn(c_att, p_att, x, **timing)
            mem_ratio = mem_xca["total_bytes"] / mem_att["total_bytes"] if mem_xca and mem_att else None
            rows.append(_harness.row("xca", sizes_row, t_xca, peer_name="attention", peer_timing=t_att,
                                     memory=mem_xca, peer_memory=mem_att, memory_ratio=mem_ratio))
            print(f"{n:>7} {t_xca['median_s'] * 1e3:>9.2f} {t_att['median_s'] * 1e3:>9.2f} "
                  f"{rows[-1]['ratio']:>8.4f} {_mib(mem_xca):>9.1f} {_mib(mem_att):>9.1f} {mem_ratio:>8.4f}",
                  flush=True)
        else:
            rows.append(_harness.row("xca", sizes_row, t_xca, peer_name="attention", peer_skipped=reason,
                                     memory=mem_xca, peer_memory=mem_att))
            print(f"{n:>7} {t_xca['median_s'] * 1e3:>9.2f} {'skipped':>9} {'':>8} {_mib(mem_xca):>9.1f}"
                  f"   attention skipped: {reason}", flush=True)
    settings = {"sizes": sizes, "dim": args.dim, "heads": args.heads, "batch": args.batch,
                "budget_gib": args.budget_gib, "repeats": args.repeats, "max_seconds": args.max_seconds,
                "memory": "XLA compiled memory analysis: argument + output + temp - alias bytes"}
    return _harness.write_record(NAME, {"settings": settings, "rows": rows}, args.out)


def _mib(mem):
    return float("nan") if mem is None else mem["total_bytes"] / 2 ** 20


if __name__ == "__main__":
    main()
