"""Where DynamicGlue's forward spends its time: stage shares and the top operators.

    python bench/profile_dynamicglue.py                        # 2048 and 4096, fast path
    python bench/profile_dynamicglue.py --sizes 1024 --variant pyg --inputs random

Stages are the ``record_function`` scopes of :meth:`DynamicGlue.match`: ``self_graph`` (pixel
kNN), ``cross_graph`` (descriptor top-k, lightweight mutual matching, weighted 8-point, epipolar
edge features), ``layers`` (attention, PairNorm, residual) and ``head`` (similarity, log
assignment, mutual-maximum filter); ``other`` is the rest (input checks, normalisation, input
projection). Inputs as in ``bench/bench.py``. One warm-up, then ``--repeats`` profiled calls; times
are the profiler's CPU totals per call (the profiler adds a few per cent).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/bench.py, not the bench/ folder

import bench  # noqa: E402
import bench_inputs  # noqa: E402
import bench_matchers  # noqa: E402

STAGES = ("self_graph", "cross_graph", "layers", "head")


def profile_forward(n: int, variant: str, inputs: str, cache: Path, repeats: int,
                    threads: int) -> tuple[dict[str, float], str]:
    """Milliseconds per call of each stage (and ``total``, ``other``) and the operator table."""
    torch.set_num_threads(threads)
    model, run = bench_matchers.build_matcher("dynamicglue", variant,
                                     bench_inputs.SIFT_DIM if inputs == "street" else bench_inputs.DESCRIPTOR_DIM)
    model.eval()
    pair = bench_inputs.make_pair(n, 0, inputs, cache)
    with torch.inference_mode():
        run(pair)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(repeats):
                run(pair)
    events = prof.key_averages()
    per_call = {stage: 0.0 for stage in STAGES}
    for event in events:
        name = event.key.removeprefix("dynamicglue.")
        if name in per_call:
            per_call[name] = event.cpu_time_total / 1e3 / repeats
    top_level = [e for e in prof.events() if e.cpu_parent is None]
    per_call["total"] = sum(e.cpu_time_total for e in top_level) / 1e3 / repeats
    per_call["other"] = per_call["total"] - sum(per_call[s] for s in STAGES)
    table = events.table(sort_by="self_cpu_time_total", row_limit=12)
    return per_call, table


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2048, 4096])
    parser.add_argument("--variant", default="fast", choices=("fast", "torch", "compiled", "pyg"))
    parser.add_argument("--inputs", default="street", choices=("street", "random"))
    parser.add_argument("--cache", type=Path, default=Path("logs/bench/cache"))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--ops", action="store_true", help="also print the operator tables")
    args = parser.parse_args(argv)
    print(f"| N | total ms | " + " | ".join(f"{s} ms (%)" for s in STAGES + ("other",)) + " |")
    print("|" + "---|" * (len(STAGES) + 3))
    tables = []
    for n in args.sizes:
        stages, table = profile_forward(n, args.variant, args.inputs, args.cache, args.repeats,
                                        args.threads)
        total = stages["total"]
        cells = [f"{stages[s]:.0f} ({100 * stages[s] / total:.0f})" for s in STAGES + ("other",)]
        print(f"| {n} | {total:.0f} | " + " | ".join(cells) + " |", flush=True)
        tables.append((n, table))
    if args.ops:
        for n, table in tables:
            print(f"\nN = {n}, {args.variant}\n{table}")


if __name__ == "__main__":
    main()
