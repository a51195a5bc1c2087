"""LAMMPS data files and ``.topology`` side files.

Data file layout (``atom_style molecular``, read by OVITO, VMD/topotools and MDAnalysis):
atom ID = (i - 1) N_v + n + 1 for filament i = 1..N_f and layer n = 0..N_v-1, molecule ID = i,
one atom type, bonds (type 1) along each filament, one angle (type 1) per interior vertex
ordered (n-1, n, n+1), so the first bond of the angle is the segment whose length enters the
``paper`` bending form. Lengths in units of Delta0 (LAMMPS ``units lj``).

Topology file: ``#`` lines are comments; the first other line is ``N_f N_v``; then one line
``i j`` (1-based filament IDs, i < j) per unordered neighbour pair.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from .bundle import Bundle
from .errors import InputError

BOX_MARGIN = 5.0  # Delta0 of room around the bundle in x and y


def topology_path(data_path: str | Path) -> Path:
    return Path(data_path).with_suffix(".topology")


def format_topology(n_filaments: int, n_layers: int, pairs: np.ndarray) -> str:
    lines = ["# lmpbundle neighbour topology: N_f N_v, then 1-based filament pairs i < j",
             f"{n_filaments} {n_layers}"]
    p = np.sort(np.asarray(pairs), axis=1) + 1
    lines += [f"{a} {b}" for a, b in p]
    return "\n".join(lines) + "\n"


def read_topology(path: str | Path) -> tuple[int, int, np.ndarray]:
    """Read a topology file: returns N_f, N_v and 0-based pairs (i < j)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"topology file {path} does not exist")
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    try:
        nf, nv = (int(v) for v in rows[0])
        pairs = np.array([[int(a), int(b)] for a, b in rows[1:]], dtype=np.int64).reshape(-1, 2)
    except (ValueError, IndexError):
        raise InputError(f"topology file {path} is garbled: expected 'N_f N_v' then lines 'i j'") from None
    if nf < 1 or nv < 3:
        raise InputError(f"topology file {path}: N_f = {nf}, N_v = {nv}; allowed N_f >= 1, N_v >= 3")
    bad = (pairs < 1) | (pairs > nf)
    if bad.any():
        k = int(np.argmax(bad.any(axis=1)))
        raise InputError(f"topology file {path}: pair {pairs[k].tolist()} names a filament outside 1..{nf}")
    if np.any(pairs[:, 0] >= pairs[:, 1]):
        k = int(np.argmax(pairs[:, 0] >= pairs[:, 1]))
        raise InputError(f"topology file {path}: pair {pairs[k].tolist()} must have i < j")
    return nf, nv, pairs - 1


def _atom_rows(bundle: Bundle) -> list[str]:
    """``id mol type x y z`` per vertex in ID order (17 digits), as data files and dumps hold them."""
    nf, nv = bundle.n_filaments, bundle.n_layers
    mol = np.repeat(np.arange(1, nf + 1), nv)
    return [f"{i} {m} 1 {x:.17g} {y:.17g} {z:.17g}"
            for i, m, (x, y, z) in zip(range(1, nf * nv + 1), mol, bundle.positions3d().reshape(-1, 3))]


def format_data(bundle: Bundle, title: str = "lmpbundle bundle") -> str:
    """The LAMMPS data file text of a bundle."""
    nf, nv = bundle.n_filaments, bundle.n_layers
    pos = bundle.positions3d().reshape(-1, 3)
    ids = np.arange(1, nf * nv + 1)
    lo = pos[:, :2].min(axis=0) - BOX_MARGIN
    hi = pos[:, :2].max(axis=0) + BOX_MARGIN
    zlo, zhi = -0.5 * bundle.l0, bundle.length + 0.5 * bundle.l0
    grid = ids.reshape(nf, nv)
    bonds = np.stack([grid[:, :-1].ravel(), grid[:, 1:].ravel()], axis=1)
    angles = np.stack([grid[:, :-2].ravel(), grid[:, 1:-1].ravel(), grid[:, 2:].ravel()], axis=1)
    out = [f"{title} (N_f={nf} N_v={nv} l0={bundle.l0:.17g})", "",
           f"{nf * nv} atoms", f"{len(bonds)} bonds", f"{len(angles)} angles", "",
           "1 atom types", "1 bond types", "1 angle types", "",
           f"{lo[0]:.17g} {hi[0]:.17g} xlo xhi", f"{lo[1]:.17g} {hi[1]:.17g} ylo yhi",
           f"{zlo:.17g} {zhi:.17g} zlo zhi", "", "Masses", "", "1 1.0", "", "Atoms # molecular", ""]
    out += _atom_rows(bundle)
    out += ["", "Bonds", ""]
    out += [f"{k} 1 {a} {b}" for k, (a, b) in enumerate(bonds, 1)]
    out += ["", "Angles", ""]
    out += [f"{k} 1 {a} {b} {c}" for k, (a, b, c) in enumerate(angles, 1)]
    return "\n".join(out) + "\n"


def write_bundle(bundle: Bundle, data_path: str | Path, title: str = "lmpbundle bundle") -> tuple[Path, Path]:
    """Write PATH.data and PATH.topology; both texts are formed before anything is written."""
    data_path = Path(data_path)
    data = format_data(bundle, title)
    topo = format_topology(bundle.n_filaments, bundle.n_layers, bundle.pairs)
    data_path.parent.mkdir(parents=True, exist_ok=True)
    data_path.write_text(data)
    topology_path(data_path).write_text(topo)
    return data_path, topology_path(data_path)


def read_positions(data_path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Atom IDs and positions (N, 3) from the Atoms section of a LAMMPS data file (molecular
    style, as written here or by ``write_data``), sorted by ID."""
    data_path = Path(data_path)
    if not data_path.is_file():
        raise InputError(f"data file {data_path} does not exist")
    lines = data_path.read_text().splitlines()
    natoms = None
    for ln in lines[1:]:
        parts = ln.split()
        if len(parts) == 2 and parts[1] == "atoms":
            natoms = int(parts[0])
            break
    start = next((k for k, ln in enumerate(lines) if ln.split()[:1] == ["Atoms"]), None)
    if natoms is None or start is None:
        raise InputError(f"data file {data_path} has no atom count or Atoms section")
    body = (ln.split("#")[0] for ln in lines[start + 1:])
    rows = itertools.islice((ln for ln in body if ln.strip()), natoms)
    arr = np.loadtxt(rows, usecols=range(6), ndmin=2)
    order = np.argsort(arr[:, 0])
    return arr[order, 0].astype(np.int64), arr[order, 3:6]


def format_dump_frame(bundle: Bundle, timestep: int = 0) -> str:
    """A LAMMPS custom dump frame (``id mol type x y z``, sorted by ID) of a bundle, as
    ``write_dump`` writes it; OVITO, VMD and MDAnalysis read it."""
    nf, nv = bundle.n_filaments, bundle.n_layers
    pos = bundle.positions3d().reshape(-1, 3)
    lo = pos.min(axis=0) - [BOX_MARGIN, BOX_MARGIN, 0.5 * bundle.l0]
    hi = pos.max(axis=0) + [BOX_MARGIN, BOX_MARGIN, 0.5 * bundle.l0]
    head = ["ITEM: TIMESTEP", str(timestep), "ITEM: NUMBER OF ATOMS", str(nf * nv), "ITEM: BOX BOUNDS ss ss ff"]
    head += [f"{a:.17g} {b:.17g}" for a, b in zip(lo, hi)] + ["ITEM: ATOMS id mol type x y z"]
    return "\n".join(head + _atom_rows(bundle)) + "\n"


def read_dump_positions(path: str | Path) -> tuple[int, np.ndarray]:
    """Timestep and positions (N, 3) sorted by ID from a one-frame custom dump with columns
    ``id ... x y z`` (any order; x, y, z located by name)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"dump file {path} does not exist")
    with path.open() as fh:
        lines = [fh.readline() for _ in range(9)]
        if not lines[0].startswith("ITEM: TIMESTEP") or not lines[8].startswith("ITEM: ATOMS"):
            raise InputError(f"dump file {path} is not a LAMMPS custom dump frame")
        cols = lines[8].split()[2:]
        natoms = int(lines[3])
        try:
            use = [cols.index(c) for c in ("id", "x", "y", "z")]
        except ValueError:
            raise InputError(f"dump file {path} lacks one of the columns id x y z (has {' '.join(cols)})") from None
        arr = np.loadtxt(fh, usecols=use, max_rows=natoms, ndmin=2)
    if len(arr) != natoms:
        raise InputError(f"dump file {path} is truncated: {len(arr)} of {natoms} atoms")
    order = np.argsort(arr[:, 0])
    return int(lines[1]), arr[order, 1:]


def read_bundle(data_path: str | Path, topology: str | Path | None = None) -> Bundle:
    """Bundle from a data file with the lmpbundle ID layout and its topology file."""
    data_path = Path(data_path)
    topology = topology_path(data_path) if topology is None else Path(topology)
    nf, nv, pairs = read_topology(topology)
    ids, pos = read_positions(data_path)
    if len(ids) != nf * nv:
        raise InputError(f"data file {data_path} has {len(ids)} atoms but topology {topology} "
                         f"says N_f * N_v = {nf} * {nv} = {nf * nv}")
    if not np.array_equal(ids, np.arange(1, nf * nv + 1)):
        raise InputError(f"data file {data_path}: atom IDs are not 1..{nf * nv}")
    pos = pos.reshape(nf, nv, 3)
    z = pos[..., 2]
    l0 = (z[:, -1] - z[:, 0]).mean() / (nv - 1)
    if l0 <= 0 or np.max(np.abs(z - np.arange(nv)[None, :] * l0 - z[:, :1])) > 1e-6 * max(1.0, l0 * nv):
        raise InputError(f"data file {data_path}: z of atom (i-1)*N_v+n+1 is not n*l0 for N_v = {nv}; "
                         "allowed: the lmpbundle layout of fixed z-layers")
    return Bundle(pos[..., :2].copy(), pairs, float(l0))
