"""Benchmark driver: every benchmark of lmpbundle in one run, JSON and a markdown table.

    python benchmarks/run_all.py [--out benchmarks/results] [--minimize-size small|medium|paper|none]
    python benchmarks/run_all.py --time-to-minimum SIZE --case 5-fold|7-fold
        [--scipy-wall S] [--maxiter --maxeval]

Writes ``<out>/bench_<size>.json`` for the force evaluation at the three sizes (the scaling
series with the paper size, the time-to-minimum comparison with ``--minimize-size``, default
small) and ``<out>/RESULTS.md`` with the tables docs/benchmarks.md shows. The time to a minimum
at paper size is the long part (the arms on the numpy reference are the slowest). Run it on an
idle machine. The second form runs one
time-to-minimum case alone (``<out>/time_to_minimum_<size>_<case>.json`` and its table), so that
the two cases can run side by side, one per core; ``--scipy-wall`` caps the scipy arm.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench import (  # benchmarks/bench.py
    markdown,
    run,
    time_to_minimum,
    ttm_cases,
    ttm_markdown,
    ttm_minimizer,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    ap.add_argument(
        "--minimize-size",
        choices=("small", "medium", "paper", "none"),
        default="small",
        help="size of the time-to-minimum comparison (none: skip it)",
    )
    ap.add_argument(
        "--time-to-minimum", choices=("small", "medium", "paper"), help="one time-to-minimum case only"
    )
    ap.add_argument("--case", choices=("5-fold", "7-fold"), default="5-fold")
    ap.add_argument("--scipy-wall", type=float, default=None, help="wall-time cap of the scipy arm (s)")
    ap.add_argument("--maxiter", type=int, default=30000, help="iteration cap of every arm")
    ap.add_argument("--maxeval", type=int, default=60000, help="force-evaluation cap of every arm")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.time_to_minimum:
        size = args.time_to_minimum
        t = time_to_minimum(
            ttm_cases(size)[args.case],
            args.out / f"work_ttm_{size}_{args.case}",
            minimizer=ttm_minimizer(args.maxiter, args.maxeval),
            scipy_wall_s=args.scipy_wall,
        )
        (args.out / f"time_to_minimum_{size}_{args.case}.json").write_text(json.dumps(t, indent=2) + "\n")
        print(ttm_markdown(t), flush=True)
        return
    minimize_at = args.minimize_size
    sections = []
    for size in ("small", "medium", "paper"):
        result = run(size, minimize=size == minimize_at, scale=size == "paper")
        (args.out / f"bench_{size}.json").write_text(json.dumps(result, indent=2) + "\n")
        sections.append(f"## {size}\n\n{markdown(result)}")
        print(sections[-1], flush=True)
    (args.out / "RESULTS.md").write_text("# lmpbundle benchmarks\n\n" + "\n".join(sections))


if __name__ == "__main__":
    main()
