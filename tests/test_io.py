import json
import subprocess
import sys

import MDAnalysis as mda
import numpy as np
import pytest
from conftest import wrinkled_bundle

from lmpbundle.errors import InputError
from lmpbundle.lammps_io import read_bundle, read_topology, write_bundle


@pytest.mark.fast
def test_data_file_round_trips_through_mdanalysis(tmp_path):
    b = wrinkled_bundle("5", R=3)
    data, topo = write_bundle(b, tmp_path / "b.data")
    u = mda.Universe(str(data), atom_style="id resid type x y z", format="DATA")
    nf, nv = b.n_filaments, b.n_layers
    assert len(u.atoms) == nf * nv
    assert len(u.bonds) == nf * (nv - 1)
    assert len(u.angles) == nf * (nv - 2)
    assert len(u.atoms.fragments) == nf
    np.testing.assert_allclose(u.atoms.positions, b.positions3d().reshape(-1, 3), atol=1e-4)  # float32
    # molecule ID = filament, atom ID = (i-1) N_v + n + 1
    assert np.array_equal(u.atoms.resids, np.repeat(np.arange(1, nf + 1), nv))
    assert np.array_equal(u.atoms.ids, np.arange(1, nf * nv + 1))
    back = read_bundle(data)
    np.testing.assert_array_equal(back.xy, b.xy)
    assert back.l0 == pytest.approx(b.l0, rel=1e-14)
    np.testing.assert_array_equal(back.pairs, b.pairs)


@pytest.mark.fast
def test_topology_file_format(tmp_path):
    b = wrinkled_bundle("7", R=2)
    _, topo = write_bundle(b, tmp_path / "b.data")
    lines = [ln for ln in topo.read_text().splitlines() if not ln.startswith("#")]
    assert lines[0].split() == [str(b.n_filaments), str(b.n_layers)]
    pairs = np.array([ln.split() for ln in lines[1:]], int)
    assert np.all(pairs[:, 0] < pairs[:, 1]) and pairs.min() == 1
    nf, nv, p = read_topology(topo)
    assert (nf, nv) == (b.n_filaments, b.n_layers)


@pytest.mark.fast
def test_hand_written_topology_and_mismatch(tmp_path):
    b = wrinkled_bundle("5", R=2)
    data, topo = write_bundle(b, tmp_path / "b.data")
    bad = tmp_path / "bad.topology"
    bad.write_text(f"# by hand\n{b.n_filaments + 1} {b.n_layers}\n1 2\n")
    with pytest.raises(InputError, match="atoms but topology"):
        read_bundle(data, bad)
    bad.write_text(f"{b.n_filaments} {b.n_layers}\n1 {b.n_filaments + 5}\n")
    with pytest.raises(InputError, match="outside"):
        read_bundle(data, bad)
    bad.write_text("garbage here\n")
    with pytest.raises(InputError, match="garbled"):
        read_bundle(data, bad)


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "lmpbundle.cli", *args], cwd=cwd, capture_output=True, text=True
    )


def test_cli_build_and_reference_energy(tmp_path):
    r = _cli("build", "--defect", "5", "--R", "3", "--length-ratio", "2", "--l0", "0.2",
             "--seed-n", "1", "--seed-A", "0.2", "-o", "b.data", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _cli("energy", "b.data", "--gamma", "50", "--R", "3", "--json", cwd=tmp_path)
    out = json.loads(r.stdout)
    b = read_bundle(tmp_path / "b.data")
    from lmpbundle.model import Model
    from lmpbundle.reference import energy

    e = energy(b.xy, b.pairs, Model.from_gamma(50, 3, l0=0.2))
    assert out["E_total"] == pytest.approx(e.E_total, rel=1e-14)
    assert out["N_f"] == b.n_filaments and out["engine"] == "reference"
    assert out["E_total"] == pytest.approx(out["E_bend"] + out["E_coh"], rel=1e-14)


@pytest.mark.parametrize("args,message", [
    (["--R", "0.5"], "R = 0.5"), (["--length-ratio", "0"], "L/R"), (["--l0", "0"], "l0"),
    (["--l0", "1.5"], "l0"), (["--rd", "3"], "r_d"), (["--defect", "4"], "defect")])
def test_cli_bad_input_writes_nothing(tmp_path, args, message):
    r = _cli("build", "--R", "3", *args, "-o", "x.data", cwd=tmp_path)
    assert r.returncode != 0
    assert message in r.stderr
    assert list(tmp_path.iterdir()) == []
