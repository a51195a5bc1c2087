import json
import subprocess
import sys

import MDAnalysis as mda
import numpy as np
import pytest
from conftest import wrinkled_bundle

from lmpbundle.errors import InputError
from lmpbundle.lammps.datafiles import read_bundle, read_topology, write_bundle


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
    r = _cli(
        "build",
        "--defect",
        "5",
        "--R",
        "3",
        "--length-ratio",
        "2",
        "--l0",
        "0.2",
        "--seed-n",
        "1",
        "--seed-A",
        "0.2",
        "-o",
        "b.data",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    r = _cli("energy", "b.data", "--gamma", "50", "--R", "3", "--json", cwd=tmp_path)
    out = json.loads(r.stdout)
    b = read_bundle(tmp_path / "b.data")
    from lmpbundle.energy.model import Model
    from lmpbundle.energy.reference import energy

    e = energy(b.xy, b.pairs, Model.from_gamma(50, 3, l0=0.2))
    assert out["E_total"] == pytest.approx(e.E_total, rel=1e-14)
    assert out["N_f"] == b.n_filaments and out["engine"] == "reference"
    assert out["E_total"] == pytest.approx(out["E_bend"] + out["E_coh"], rel=1e-14)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--R", "0.5"], "R = 0.5"),
        (["--length-ratio", "0"], "L/R"),
        (["--l0", "0"], "l0"),
        (["--l0", "1.5"], "l0"),
        (["--rd", "3"], "r_d"),
        (["--defect", "4"], "defect"),
    ],
)
def test_cli_bad_input_writes_nothing(tmp_path, args, message):
    r = _cli("build", "--R", "3", *args, "-o", "x.data", cwd=tmp_path)
    assert r.returncode != 0
    assert message in r.stderr
    assert list(tmp_path.iterdir()) == []


# ---- the step record and its files (lmpbundle.minimize.record) ---------------------------------------

LBFGS_JSON = """{
 "E_total": 5.036468978991166,
 "E_bend": 0.03348884362475822,
 "E_coh": 5.002980135366408,
 "stop_criterion": "energy tolerance",
 "converged": true,
 "fnorm": 0.004928247634085636,
 "fmax": 0.0007365789039197753,
 "iterations": 276,
 "evaluations": 283,
 "E_initial": 19.775489585987252,
 "stage_criteria": "energy tolerance",
 "gamma": 25000.0,
 "B": 0.0064
}
"""
RIGID_JSON = """{"gamma": 0.0, "B": Infinity, "E_bend": 0.0, "E_coh": 1.0437919732781131,
 "E_total": 1.0437919732781131, "E_initial": 6.675841690120104,
 "stop_criterion": "CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH",
 "stage_criteria": "CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH", "converged": true,
 "fnorm": 3.0302158891485502e-05, "fmax": 8.917467836854973e-06, "iterations": 108, "evaluations": 114,
 "checks": {"start_energies": [1.0438378122324543, 1.0437919732781131], "kicks": [1.0437920006613066],
            "rng_seed": 0, "saddle_escapes": 0}}
"""
# a deck's step log (cg, then the hftn polish), as LAMMPS writes it, thermo lines left out
DECK_LOG = """print           "LMPBUNDLE_STEP index=1 gamma=316.2277660168379 B=0.12649110640673517"
LMPBUNDLE_STEP index=1 gamma=316.2277660168379 B=0.12649110640673517
Minimization stats:
  Stopping criterion = linesearch alpha is zero
  Energy initial, next-to-last, final = 
           1.9255652703470569        1.7690886134806012        1.7690886134805996
  Search direction = conjugate gradient
  Iterations, force evaluations = 226 534

  Force two-norm initial, final = 0.81992103879244727 0.00089466311776072822
  Force max component initial, final = 0.16768688715291435 0.00056441372171367465
  Final line search alpha = 0.25
Minimization stats:
  Stopping criterion = energy tolerance
  Energy initial, next-to-last, final = 
           1.7690886134805996        1.7690886134805990        1.7690886134805980
  Search direction = Hessian-free truncated Newton
  Iterations, force evaluations = 3 40

  Force two-norm initial, final = 0.00089466311776072822 1.25e-07
  Force max component initial, final = 0.00056441372171367465 5e-08
print           "LMPBUNDLE_RESULT E_total=$(pe:%.17g) E_bend=$(c_ebend:%.17g) E_coh=$(f_coh:%.17g)"
LMPBUNDLE_RESULT E_total=1.7690886134805999 E_bend=0.43571274689554773 E_coh=1.3333758665850521
"""


def test_step_records_of_every_back_end_read_back_and_lbfgs_json_round_trips(tmp_path):
    from lmpbundle.errors import LammpsError
    from lmpbundle.minimize.record import StepFiles, StepRecord, complete_steps, result_print, step_header

    d = tmp_path / "task"
    d.mkdir()
    lbfgs, rigid, deck = StepFiles(d, 0), StepFiles(d, 1), StepFiles(d, 2)
    assert (lbfgs.dump.name, rigid.record.name, deck.done.name) == (
        "step_0000.dump",
        "step_0001.json",
        "step_0002.done",
    )
    lbfgs.record.write_text(LBFGS_JSON)
    rigid.record.write_text(RIGID_JSON)
    deck.log.write_text(DECK_LOG.replace("index=1", "index=2"))
    # the session's record: every field back, and written again byte for byte
    rec = StepRecord.read(lbfgs)
    assert rec.as_dict() == json.loads(LBFGS_JSON) and rec.converged is True and rec.iterations == 276
    rec.write(lbfgs)
    assert lbfgs.record.read_text() == LBFGS_JSON
    # the rigid protocol's: B = inf and its checks kept as an extra of the JSON
    rec = StepRecord.read(rigid)
    assert rec.B == float("inf") and rec.extra["checks"]["rng_seed"] == 0
    assert rec.as_dict() == json.loads(RIGID_JSON)
    # a LAMMPS deck's: the step log (stop of the last stage, counts summed, E_initial of the first)
    rec = StepRecord.read(deck)
    assert (rec.gamma, rec.B, rec.E_total) == (316.2277660168379, 0.12649110640673517, 1.7690886134805999)
    assert rec.stop_criterion == "energy tolerance" and rec.converged
    assert rec.stage_criteria == "linesearch alpha is zero; energy tolerance"
    assert (rec.iterations, rec.evaluations, rec.E_initial, rec.fnorm) == (
        229,
        574,
        1.9255652703470569,
        1.25e-07,
    )
    with pytest.raises(LammpsError, match="does not record step 1"):
        StepRecord.from_log(DECK_LOG.replace("index=1", "index=2"), 1)
    # a saddle check: the record describes the minimum kept, the counts cover both
    first, result = DECK_LOG.split('print           "LMPBUNDLE_RESULT')
    kicked = "LMPBUNDLE_KICK kick=0.050000000000000003\n" + first.split(
        "LMPBUNDLE_STEP index=1 gamma=316.2277660168379 B=0.12649110640673517\n"
    )[1].replace("energy tolerance", "max iterations").replace("1.25e-07", "0.003")
    for lower, stop, fnorm in ((0, "energy tolerance", 1.25e-07), (1, "max iterations", 0.003)):
        verdict = f"LMPBUNDLE_KICK lower={lower} first=1.7690886134805999\n"
        checked = StepRecord.from_log(first + kicked + verdict + 'print           "LMPBUNDLE_RESULT' + result)
        assert (checked.stop_criterion, checked.converged, checked.fnorm) == (stop, lower == 0, fnorm)
        assert checked.stage_criteria == (
            "linesearch alpha is zero; energy tolerance; kick: linesearch alpha is zero; kick: max iterations"
        )
        assert (checked.iterations, checked.evaluations, checked.E_initial) == (458, 1148, 1.9255652703470569)
    with pytest.raises(LammpsError, match="unfinished saddle check"):
        StepRecord.from_log(first + kicked + 'print           "LMPBUNDLE_RESULT' + result)
    # stored rows need what the driver adds
    with pytest.raises(ValueError, match="eps, mean_tilt, max_run"):
        rec.stored()
    assert rec.with_(eps=1.0, mean_tilt=0.1, max_run=0.2).stored()["mean_tilt"] == 0.1
    # the driver's verdict on the resolution: within the limit the stop decides, beyond it not
    xy = np.zeros((1, 3, 2))
    xy[0, 2, 0] = 0.5  # one segment running 0.5 Delta0 over its layer
    assert rec.resolved(xy, 1.0).max_run == 0.5 and rec.resolved(xy, 1.0).converged
    assert not rec.resolved(xy, 0.4).converged
    assert rec.resolved(xy, 0.4).why_not_converged(0.4) == (
        "energy tolerance, but a segment runs 0.5 Delta0 over its layer (minimizer.max_run = 0.4)"
    )
    assert rec.with_(stop_criterion="max iterations").why_not_converged(0.4) == "max iterations"
    # the printed lines are the ones the decks have always printed
    assert (
        result_print() == "LMPBUNDLE_RESULT E_total=$(pe:%.17g) E_bend=$(c_ebend:%.17g) E_coh=$(f_coh:%.17g)"
    )
    assert step_header(3, 0.1, 2.0) == "LMPBUNDLE_STEP index=3 gamma=0.10000000000000001 B=2"
    # completeness: the markers in a row from step 0; remove() clears an interrupted step
    assert complete_steps(d, 3) == 0
    lbfgs.mark_done()
    rigid.mark_done()
    assert complete_steps(d, 3) == 2 and lbfgs.done.read_text() == "0\n"
    rigid.remove()
    assert complete_steps(d, 3) == 1 and not rigid.record.exists()
