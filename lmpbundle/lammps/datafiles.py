"""LAMMPS data files and ``.topology`` side files.

Data file layout (``atom_style molecular``, read by OVITO, VMD/topotools and MDAnalysis):
atom ID = (i - 1) N_v + n + 1 for filament i = 1..N_f and layer n = 0..N_v-1, molecule ID = i,
one atom type, bonds (type 1) along each filament, one angle (type 1) per interior vertex
ordered (n-1, n, n+1), so the first bond of the angle is the segment whose length enters the
``paper`` bending form. Lengths in units of Delta0 (LAMMPS ``units lj``).

Topology file: ``#`` lines are comments; the first other line is ``N_f N_v``; then one line
``i j`` (1-based filament IDs, i < j) per unordered neighbour pair.

Both files record their bundle in ``#`` comment lines (the data file's after its title line;
LAMMPS, OVITO and MDAnalysis skip them): ``# lmpbundle bundle: {JSON}`` (the
:class:`~lmpbundle.geometry.bundle.BundleInfo`: defects, R, L/R, l0, r_d, seed) and ``# lmpbundle
topology fingerprint: HEX`` (:func:`topology_fingerprint` of the neighbour pairs). Reading a data
file with a topology file (:func:`read_bundle`) refuses a pair that does not belong together: a
topology whose fingerprint is not the data file's, records of two different bundles, a topology
edited after its fingerprint was written, or (for data files without records, such as LAMMPS
``write_data`` output) neighbour pairs farther than :data:`MAX_PAIR_DISTANCE` apart at every
layer.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, require
from ..geometry.bundle import Bundle, BundleInfo

BOX_MARGIN = 5.0  # Delta0 of room around the bundle in x and y
MAX_PAIR_DISTANCE = 2.0  # Delta0: twice the rest distance; a neighbour pair is never farther at every layer
_INFO_TAG = "# lmpbundle bundle:"
_FINGERPRINT_TAG = "# lmpbundle topology fingerprint:"
_SECTIONS = ("Atoms", "Velocities", "Masses", "Bonds", "Angles", "Dihedrals", "Impropers")


def topology_path(data_path: str | Path) -> Path:
    return Path(data_path).with_suffix(".topology")


def topology_fingerprint(n_filaments: int, n_layers: int, pairs: np.ndarray) -> str:
    """Names a topology: the first 16 hex digits of the sha256 of ``N_f N_v`` and the sorted
    pairs (0-based input, order and orientation of the pairs do not matter)."""
    p = np.unique(np.sort(np.asarray(pairs, np.int64).reshape(-1, 2), axis=1), axis=0)
    h = hashlib.sha256(f"{int(n_filaments)} {int(n_layers)}\n".encode())
    h.update(p.astype("<i8").tobytes())
    return h.hexdigest()[:16]


def _record_lines(info: BundleInfo | None, fingerprint: str) -> list[str]:
    lines = [] if info is None else [f"{_INFO_TAG} {json.dumps(info.as_dict())}"]
    return lines + [f"{_FINGERPRINT_TAG} {fingerprint}"]


def _records(lines, source: str) -> tuple[BundleInfo | None, str | None]:
    """The bundle info and the topology fingerprint recorded in comment ``lines`` (None if absent)."""
    info = fingerprint = None
    for ln in lines:
        ln = ln.strip()
        if ln.startswith(_INFO_TAG):
            try:
                record = json.loads(ln[len(_INFO_TAG) :])
            except json.JSONDecodeError:
                raise InputError(f"{source}: the line '{_INFO_TAG} ...' is not JSON") from None
            require(isinstance(record, dict), f"{source}: bundle record", record, "a JSON object")
            info = BundleInfo.from_dict(record, source)
        elif ln.startswith(_FINGERPRINT_TAG):
            fingerprint = ln[len(_FINGERPRINT_TAG) :].strip()
    return info, fingerprint


def format_topology(
    n_filaments: int, n_layers: int, pairs: np.ndarray, info: BundleInfo | None = None
) -> str:
    lines = [
        "# lmpbundle neighbour topology: N_f N_v, then 1-based filament pairs i < j",
        *_record_lines(info, topology_fingerprint(n_filaments, n_layers, pairs)),
        f"{n_filaments} {n_layers}",
    ]
    p = np.sort(np.asarray(pairs), axis=1) + 1
    lines += [f"{a} {b}" for a, b in p]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Topology:
    """A topology file: N_f, N_v, 0-based pairs (i < j), and what it records of its bundle."""

    n_filaments: int
    n_layers: int
    pairs: np.ndarray
    info: BundleInfo | None
    fingerprint: str


def _read_topology(path: Path) -> Topology:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"topology file {path} does not exist")
    lines = path.read_text().splitlines()
    rows = [ln.split() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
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
    info, recorded = _records((ln for ln in lines if ln.lstrip().startswith("#")), f"topology file {path}")
    fingerprint = topology_fingerprint(nf, nv, pairs - 1)
    if recorded is not None and recorded != fingerprint:
        raise InputError(
            f"topology file {path}: its pairs have fingerprint {fingerprint}, not the recorded "
            f"{recorded} (edited after it was written); allowed: the topology as lmpbundle wrote it"
        )
    return Topology(nf, nv, pairs - 1, info, fingerprint)


def read_topology(path: str | Path) -> tuple[int, int, np.ndarray]:
    """Read a topology file: returns N_f, N_v and 0-based pairs (i < j)."""
    t = _read_topology(Path(path))
    return t.n_filaments, t.n_layers, t.pairs


def _atom_rows(bundle: Bundle) -> list[str]:
    """``id mol type x y z`` per vertex in ID order (17 digits), as data files and dumps hold them."""
    nf, nv = bundle.n_filaments, bundle.n_layers
    mol = np.repeat(np.arange(1, nf + 1), nv)
    return [
        f"{i} {m} 1 {x:.17g} {y:.17g} {z:.17g}"
        for i, m, (x, y, z) in zip(range(1, nf * nv + 1), mol, bundle.positions3d().reshape(-1, 3))
    ]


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
    out = [
        f"{title} (N_f={nf} N_v={nv} l0={bundle.l0:.17g})",
        *_record_lines(bundle.info, topology_fingerprint(nf, nv, bundle.pairs)),
        "",
        f"{nf * nv} atoms",
        f"{len(bonds)} bonds",
        f"{len(angles)} angles",
        "",
        "1 atom types",
        "1 bond types",
        "1 angle types",
        "",
        f"{lo[0]:.17g} {hi[0]:.17g} xlo xhi",
        f"{lo[1]:.17g} {hi[1]:.17g} ylo yhi",
        f"{zlo:.17g} {zhi:.17g} zlo zhi",
        "",
        "Masses",
        "",
        "1 1.0",
        "",
        "Atoms # molecular",
        "",
    ]
    out += _atom_rows(bundle)
    out += ["", "Bonds", ""]
    out += [f"{k} 1 {a} {b}" for k, (a, b) in enumerate(bonds, 1)]
    out += ["", "Angles", ""]
    out += [f"{k} 1 {a} {b} {c}" for k, (a, b, c) in enumerate(angles, 1)]
    return "\n".join(out) + "\n"


def require_writable(path: str | Path, field: str = "output") -> None:
    """Refuse, before any work, an output file that cannot be written: a directory, a path
    under a file, or one in a directory where no file can be created (tried with a temporary
    file in the nearest existing directory, which also catches read-only file systems)."""
    path = Path(path)
    require(not path.is_dir(), field, str(path), "a file path, not a directory")
    where = next(p for p in path.absolute().parents if p.exists())
    require(where.is_dir(), field, str(path), f"a path in a directory ({where} is a file)")
    try:
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as exc:
        raise InputError(
            f"{field} = {str(path)!r} is invalid: no file can be written in {where} "
            f"({exc.strerror}); allowed: a writable location"
        ) from None
    require(not path.exists() or os.access(path, os.W_OK), field, str(path), "a writable file")


def write_bundle(bundle: Bundle, data_path: str | Path, title: str = "lmpbundle bundle") -> tuple[Path, Path]:
    """Write PATH.data and PATH.topology; both texts are formed, and the location checked,
    before anything is written."""
    data_path = Path(data_path)
    require_writable(data_path)
    require_writable(topology_path(data_path))
    data = format_data(bundle, title)
    topo = format_topology(bundle.n_filaments, bundle.n_layers, bundle.pairs, bundle.info)
    data_path.parent.mkdir(parents=True, exist_ok=True)
    data_path.write_text(data)
    topology_path(data_path).write_text(topo)
    return data_path, topology_path(data_path)


@dataclass(frozen=True)
class DataFile:
    """What :func:`read_data` reads of a LAMMPS data file: atom IDs and positions (N, 3)
    sorted by ID, and the records of its bundle (None if absent)."""

    ids: np.ndarray
    positions: np.ndarray
    info: BundleInfo | None
    fingerprint: str | None


def _section_rows(lines: list[str], start: int, count: int) -> list[str]:
    """The first ``count`` data rows after line ``start`` (comments stripped, blanks skipped),
    stopping at the next section keyword."""
    body = (ln.split("#")[0] for ln in lines[start + 1 :])
    rows = (ln for ln in body if ln.strip())
    return list(itertools.islice(itertools.takewhile(lambda ln: ln.split()[0] not in _SECTIONS, rows), count))


def read_data(data_path: str | Path) -> DataFile:
    """Read a LAMMPS data file (molecular style, as written here or by ``write_data``). Refuses
    a file whose Atoms, Bonds or Angles section holds fewer rows (or fields per row) than its
    header declares (a truncated file) and non-finite coordinates."""
    data_path = Path(data_path)
    if not data_path.is_file():
        raise InputError(f"data file {data_path} does not exist")
    lines = data_path.read_text().splitlines()
    counts = {}
    for ln in lines[1:]:
        parts = ln.split("#")[0].split()
        if parts and parts[0] in _SECTIONS:
            break
        if len(parts) == 2 and parts[1] in ("atoms", "bonds", "angles"):
            try:
                counts[parts[1]] = int(parts[0])
            except ValueError:
                raise InputError(f"data file {data_path}: header line '{ln.strip()}' is garbled") from None
    starts = {
        ln.split()[0]: k for k, ln in enumerate(lines) if k and ln.split()[:1] and ln.split()[0] in _SECTIONS
    }
    if "atoms" not in counts or "Atoms" not in starts:
        raise InputError(f"data file {data_path} has no atom count or Atoms section")
    for section, fields in (("Atoms", 6), ("Bonds", 4), ("Angles", 5)):
        n = counts.get(section.lower(), 0)
        rows = _section_rows(lines, starts[section], n) if section in starts else []
        complete = len(rows) - int(bool(rows) and len(rows[-1].split()) < fields)  # a cut ends a row short
        if complete < n:
            raise InputError(
                f"data file {data_path} is truncated: its {section} section holds {complete} "
                f"complete rows of the {n} its header declares"
            )
        if section == "Atoms":
            try:
                arr = np.loadtxt(rows, usecols=range(6), ndmin=2)
            except ValueError as exc:
                raise InputError(f"data file {data_path}: its Atoms section is garbled ({exc})") from None
    finite = np.isfinite(arr[:, 3:6]).all(axis=1)
    if not finite.all():
        k = int(np.argmin(finite))
        raise InputError(
            f"data file {data_path}: atom {int(arr[k, 0])} has coordinates {arr[k, 3:6].tolist()}; "
            "allowed: finite numbers"
        )
    head = [ln for ln in lines[1 : min(starts.values())] if ln.lstrip().startswith("#")]
    info, fingerprint = _records(head, f"data file {data_path}")
    order = np.argsort(arr[:, 0])
    return DataFile(arr[order, 0].astype(np.int64), arr[order, 3:6], info, fingerprint)


def format_dump_frame(bundle: Bundle, timestep: int = 0) -> str:
    """A LAMMPS custom dump frame (``id mol type x y z``, sorted by ID) of a bundle, as
    ``write_dump`` writes it; OVITO, VMD and MDAnalysis read it."""
    nf, nv = bundle.n_filaments, bundle.n_layers
    pos = bundle.positions3d().reshape(-1, 3)
    lo = pos.min(axis=0) - [BOX_MARGIN, BOX_MARGIN, 0.5 * bundle.l0]
    hi = pos.max(axis=0) + [BOX_MARGIN, BOX_MARGIN, 0.5 * bundle.l0]
    head = [
        "ITEM: TIMESTEP",
        str(timestep),
        "ITEM: NUMBER OF ATOMS",
        str(nf * nv),
        "ITEM: BOX BOUNDS ss ss ff",
    ]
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
            raise InputError(
                f"dump file {path} lacks one of the columns id x y z (has {' '.join(cols)})"
            ) from None
        arr = np.loadtxt(fh, usecols=use, max_rows=natoms, ndmin=2)
    if len(arr) != natoms:
        raise InputError(f"dump file {path} is truncated: {len(arr)} of {natoms} atoms")
    order = np.argsort(arr[:, 0])
    return int(lines[1]), arr[order, 1:]


def _pair_distances(xy: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Each pair's smallest in-plane distance over the layers (Delta0)."""
    return (
        np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=-1).min(axis=1) if len(pairs) else np.zeros(0)
    )


def read_bundle(data_path: str | Path, topology: str | Path | None = None) -> Bundle:
    """Bundle from a data file with the lmpbundle ID layout and its topology file (refused
    unless they belong together: module docstring). ``info`` and l0 come from the records when
    the files have them."""
    data_path = Path(data_path)
    topology = topology_path(data_path) if topology is None else Path(topology)
    data = read_data(data_path)
    topo = _read_topology(topology)
    nf, nv, pairs = topo.n_filaments, topo.n_layers, topo.pairs
    ids, pos = data.ids, data.positions
    if len(ids) != nf * nv:
        raise InputError(
            f"data file {data_path} has {len(ids)} atoms but topology {topology} "
            f"says N_f * N_v = {nf} * {nv} = {nf * nv}"
        )
    if not np.array_equal(ids, np.arange(1, nf * nv + 1)):
        raise InputError(f"data file {data_path}: atom IDs are not 1..{nf * nv}")
    if data.fingerprint is not None and data.fingerprint != topo.fingerprint:
        raise InputError(
            f"topology file {topology} does not belong to data file {data_path}: its pairs have "
            f"fingerprint {topo.fingerprint}, the data file records {data.fingerprint}; allowed: "
            "the topology written with the data file"
        )
    if data.info is not None and topo.info is not None and data.info != topo.info:
        raise InputError(
            f"topology file {topology} does not belong to data file {data_path}: it records the "
            f"bundle {topo.info.as_dict()}, the data file {data.info.as_dict()}"
        )
    pos = pos.reshape(nf, nv, 3)
    z = pos[..., 2]
    l0 = (z[:, -1] - z[:, 0]).mean() / (nv - 1)
    if l0 <= 0 or np.max(np.abs(z - np.arange(nv)[None, :] * l0 - z[:, :1])) > 1e-6 * max(1.0, l0 * nv):
        raise InputError(
            f"data file {data_path}: z of atom (i-1)*N_v+n+1 is not n*l0 for N_v = {nv}; "
            "allowed: the lmpbundle layout of fixed z-layers"
        )
    info = data.info or topo.info
    if info is not None:
        require(
            abs(l0 - info.l0) <= 1e-9 * info.l0,
            f"data file {data_path}: layer spacing",
            float(l0),
            f"the recorded l0 = {info.l0:g}",
        )
        l0 = info.l0
    xy = pos[..., :2].copy()
    far = _pair_distances(xy, pairs) > MAX_PAIR_DISTANCE
    if far.any():
        i, j = pairs[np.argmax(far)] + 1
        raise InputError(
            f"topology file {topology} does not belong to data file {data_path}: {int(far.sum())} "
            f"of its {len(pairs)} neighbour pairs, e.g. filaments {i} and {j}, are farther than "
            f"{MAX_PAIR_DISTANCE:g} Delta0 apart at every layer; allowed: neighbours within "
            f"{MAX_PAIR_DISTANCE:g} Delta0 (twice the rest distance) somewhere"
        )
    return Bundle(xy, pairs, float(l0), info)
