import numpy as np
import pytest

from lmpbundle.errors import InputError
from lmpbundle.geometry.crosssection import disclination, from_points, hexagonal_disk, multi_disclination


@pytest.mark.fast
@pytest.mark.parametrize("defect,charge,z", [("none", 0, None), ("5", 1, 5), ("7", -1, 7)])
@pytest.mark.parametrize("rd", [0.0, 2.5])
def test_coordination_and_charge(defect, charge, z, rd):
    cs = disclination(8, defect, rd)
    content = cs.defect_content()
    assert content["net_charge"] == charge
    interior = ~cs.boundary_mask()
    coord = cs.coordination()
    if z is None:
        assert np.all(coord[interior] == 6)
    else:
        (d,) = content["defects"]
        assert d["coordination"] == z
        assert np.hypot(d["x"] - rd, d["y"]) < 1e-12  # the defect sits where asked
        others = np.delete(np.flatnonzero(interior), np.flatnonzero(np.flatnonzero(interior) == d["site"]))
        assert np.all(coord[others] == 6)
    assert np.all(np.linalg.norm(cs.positions, axis=1) <= 8 + 1e-9)
    assert coord.max() <= 7


@pytest.mark.fast
def test_perfect_lattice_neighbours_are_unit_distance():
    cs = hexagonal_disk(6)
    d = np.linalg.norm(cs.positions[cs.pairs[:, 0]] - cs.positions[cs.pairs[:, 1]], axis=1)
    np.testing.assert_allclose(d, 1.0, atol=1e-12)


@pytest.mark.fast
def test_disclination_keeps_radius_and_rescales_angle():
    # Volterra map: radius unchanged, so the defect's 5 neighbours sit at distance 1, 72 deg apart
    cs = disclination(5, "5")
    (d,) = cs.defect_content()["defects"]
    nb = np.concatenate([cs.pairs[cs.pairs[:, 0] == d["site"], 1], cs.pairs[cs.pairs[:, 1] == d["site"], 0]])
    rel = cs.positions[nb] - cs.positions[d["site"]]
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), 1.0, atol=1e-12)
    ang = np.sort(np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2 * np.pi))
    np.testing.assert_allclose(np.diff(ang), 2 * np.pi / 5, atol=1e-12)


def test_filament_count_grows_with_area():
    for R in (5, 10, 20):
        n = hexagonal_disk(R).n_filaments
        expected = 2 * np.pi / np.sqrt(3) * R**2  # area / area per site
        assert abs(n - expected) < 4 * 2 * np.pi * R / np.sqrt(3)  # boundary-sized deviation
    # a 5-fold removes about a sixth of the sites, a 7-fold adds about a sixth
    n0, n5, n7 = (disclination(10, d).n_filaments for d in ("none", "5", "7"))
    assert abs(n5 / n0 - 5 / 6) < 0.03 and abs(n7 / n0 - 7 / 6) < 0.03


def test_two_disclinations():
    cs = multi_disclination(10, [(-3, 0, 1), (3, 0, -1)])
    content = cs.defect_content()
    assert content["net_charge"] == 0
    assert sorted(d["coordination"] for d in content["defects"]) == [5, 7]
    cs2 = multi_disclination(10, [(0, -3, 1), (0, 3, 1)])
    assert cs2.defect_content()["net_charge"] == 2
    assert sorted(d["coordination"] for d in cs2.defect_content()["defects"]) == [5, 5]


@pytest.mark.fast
def test_from_points_reads_defect_content():
    cs5 = disclination(6, "5")
    cs = from_points(cs5.positions)
    assert cs.defect_content()["net_charge"] == 1
    assert set(map(tuple, cs.pairs)) == set(map(tuple, cs5.pairs))


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(R=0.5, defect="5"), "R"),
        (dict(R=5, defect="6"), "defect"),
        (dict(R=5, defect="5", rd=5), "r_d"),
        (dict(R=5, defect="5", rd=-1), "r_d"),
    ],
)
@pytest.mark.fast
def test_bad_geometry(kwargs, field):
    with pytest.raises(InputError, match=field):
        disclination(**kwargs)


@pytest.mark.fast
def test_duplicate_points_rejected():
    pts = hexagonal_disk(3).positions
    with pytest.raises(InputError, match="duplicate or overlapping"):
        from_points(np.vstack([pts, pts[:1] + 0.01]))
