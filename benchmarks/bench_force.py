"""Force-evaluation benchmark: the numpy reference and the LAMMPS plugin (1 and 2 ranks).

Run: python benchmarks/bench_force.py [--size small|medium|paper] [--out DIR]
Writes DIR/force_<size>.json and prints a markdown table. All numbers come from one run.
Plugin cost: LAMMPS ``run N`` with no integrator (positions fixed, so every step is one
evaluation of bending + cohesion, no re-neighbouring), time from LAMMPS's "Loop time".
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import time
from pathlib import Path

import numpy as np

from lmpbundle import reference
from lmpbundle.bundle import apply_seed, extrude
from lmpbundle.crosssection import disclination
from lmpbundle.decks import communication_cutoff, render_deck
from lmpbundle.lammps_io import write_bundle
from lmpbundle.model import Model
from lmpbundle.runner import run_deck

SIZES = {"small": (5.0, 8.0), "medium": (7.0, 8.0), "paper": (10.0, 8.0)}


def make(size):
    R, lr = SIZES[size]
    b = apply_seed(extrude(disclination(R, "5"), R, lr, 0.2), R, 1, 0.2)
    return R, b, Model.from_gamma(100, R, l0=0.2)


def bench_reference(b, m, repeats=5):
    reference.energy(b.xy, b.pairs, m)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        reference.energy(b.xy, b.pairs, m)
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def bench_plugin(b, m, workdir: Path, np_ranks: int, steps=200):
    workdir.mkdir(parents=True, exist_ok=True)
    data, topo = write_bundle(b, workdir / "bench.data")
    deck = render_deck(data_file=data.name, topology_file=topo.name, model=m,
                       comm_cutoff=communication_cutoff(b), mode="energy", title="benchmark")
    deck += f"thermo {steps}\nrun {steps}\n"
    (workdir / "bench.in").write_text(deck)
    log = run_deck(workdir / "bench.in", workdir, np_ranks)
    loop = float(re.findall(r"Loop time of ([0-9.eE+-]+) on", log)[-1])
    return 1e3 * loop / steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", choices=SIZES, default="paper")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    R, b, m = make(args.size)
    contacts = 2 * len(b.pairs) * b.n_layers
    out = Path(args.out)
    ref_ms = bench_reference(b, m)
    p1 = bench_plugin(b, m, out / f"work_{args.size}_np1", 1)
    p2 = bench_plugin(b, m, out / f"work_{args.size}_np2", 2)
    res = {
        "size": args.size, "R": R, "N_f": b.n_filaments, "N_v": b.n_layers,
        "vertices": b.n_filaments * b.n_layers, "contacts": contacts,
        "machine": f"{platform.machine()} {platform.processor() or ''} {__import__('os').cpu_count()} cores".strip(),
        "engines": {
            "lammps": {"ms_per_eval": p1, "ns_per_contact": 1e6 * p1 / contacts},
            "reference": {"ms_per_eval": ref_ms, "ns_per_contact": 1e6 * ref_ms / contacts},
        },
        "mpi": {"1": p1, "2": p2},
        "ratios": {"reference/lammps": ref_ms / p1, "mpi_speedup_2": p1 / p2},
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / f"force_{args.size}.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    print(f"\n| engine | ms/eval | ns/contact |\n|---|---|---|")
    for k, v in res["engines"].items():
        print(f"| {k} | {v['ms_per_eval']:.2f} | {v['ns_per_contact']:.1f} |")
    print(f"| lammps, 2 ranks | {p2:.2f} | {1e6 * p2 / contacts:.1f} |")


if __name__ == "__main__":
    main()
