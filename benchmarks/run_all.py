"""Benchmark driver: every benchmark of lmpbundle in one run, JSON and a markdown table.

    python benchmarks/run_all.py [--out benchmarks/results] [--minimize-size small|medium|paper]

Writes ``<out>/bench_<size>.json`` for the force evaluation at the three sizes (the scaling
series with the paper size, the time-to-minimum comparison with ``--minimize-size``, default
small) and ``<out>/RESULTS.md`` with the tables the README shows. About 20 minutes with the
default; the time to a minimum at paper size takes hours (fire and scipy L-BFGS on the numpy
reference are the slow part). Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lmpbundle.bench import markdown, run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    ap.add_argument("--minimize-size", choices=("small", "medium", "paper"), default="small")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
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
