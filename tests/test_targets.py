"""Target files, analytic targets, patch cutting, shipped assets, smoothed surfaces."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import solver
from solver.geometry import targets as st
from solver.geometry.smooth import filled_surface, harmonic_fill, smoothed_surface
from snagstudio.targets import cut_patch, load_target, save_mesh

sys.path.insert(0, str(Path(__file__).parent))
from test_deviation import stand_in_shape  # noqa: E402
from oracles import harmonic_fill_reference

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "targets"


# ---------------------------------------------------------------------------- analytic targets
def test_analytic_targets_lie_on_their_surfaces():
    T = st.sphere_cap(radius=100.0, size=94.5, resolution=21)
    np.testing.assert_allclose(np.linalg.norm(T.vertices - [0, 0, -100.0], axis=1), 100.0, atol=1e-9)
    assert T.area == pytest.approx(94.5**2, rel=0.1)
    C = st.cylinder(radius=50.0, size=94.5, resolution=21)
    np.testing.assert_allclose(np.hypot(C.vertices[:, 0], C.vertices[:, 2] + 50.0), 50.0, atol=1e-9)
    assert C.area == pytest.approx(94.5**2, rel=2e-3)  # arc length along the wrap is kept
    S = st.saddle(80.0, 120.0, resolution=21)
    x, y, z = S.vertices.T
    np.testing.assert_allclose(z, x**2 / 160 - y**2 / 240, atol=1e-12)
    for bad in (
        lambda: st.sphere_cap(radius=-1),
        lambda: st.cylinder(radius=10, size=100),
        lambda: st.saddle(resolution=1),
        lambda: st.plane(size=float("nan")),
    ):
        with pytest.raises(ValueError):
            bad()


# ------------------------------------------------------------------------------ loading files
@pytest.mark.parametrize("ext", ["stl", "ply", "obj"])
def test_load_roundtrip_and_units(tmp_path, ext):
    C = st.cylinder(radius=0.05, size=0.09, resolution=9)  # in metres
    p = tmp_path / f"c.{ext}"
    save_mesh(p, C.vertices, C.faces)
    T = load_target(p, units="m")
    assert T.n_faces == C.n_faces
    assert T.area == pytest.approx(C.area * 1e6, rel=1e-6)
    with pytest.raises(ValueError, match="units='m'"):
        load_target(p)  # 0.1 m read as mm is absurdly small


def test_largest_piece(tmp_path):
    a, b = st.plane(size=50.0, resolution=5), st.plane(size=2.0, resolution=3)
    V = np.vstack([a.vertices, b.vertices + [100, 0, 0]])
    F = np.vstack([a.faces, b.faces + len(a.vertices)])
    p = tmp_path / "two.ply"
    save_mesh(p, V, F)
    assert load_target(p).n_faces == len(F)
    assert load_target(p, largest=True).n_faces == len(a.faces)


BAD_FILES = [
    ("empty.stl", "", "empty"),
    ("junk.obj", "this is not a mesh\n", "no triangles"),
    (
        "cloud.ply",
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n",
        "no triangles",
    ),
    ("nan.obj", "v 0 0 0\nv 10 0 0\nv nan 10 0\nf 1 2 3\n", "non-finite"),
    ("huge.obj", "v 0 0 0\nv 1e9 0 0\nv 0 1e9 0\nf 1 2 3\n", "mm across"),
    ("garbage.ply", "garbage\n", "not a PLY mesh that trimesh or meshio can read"),  # meshio prints, sys.exit
]


@pytest.mark.parametrize("name, text, message", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_files(tmp_path, capfd, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_target(path)
    assert capfd.readouterr() == ("", "")  # the one line is the caller's to print, nothing else reaches the console


def test_missing_file_and_unknown_units(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_target(tmp_path / "missing.stl")
    good = tmp_path / "good.obj"
    good.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 3\n")
    assert load_target(good).n_faces == 1
    with pytest.raises(ValueError, match="units"):
        load_target(good, units="furlong")


# ---------------------------------------------------------------------------------- patches
def test_cut_patch_unrolls_a_cylinder():
    T = st.cylinder(radius=30.0, size=150.0, length=150.0, resolution=101)
    P = cut_patch(T, [0.0, 0.0, 4.0], size=60.0, axis=[0, 1, 0])
    np.testing.assert_allclose(P.center, [0, 0, 0], atol=1e-9)
    assert P.target().area == pytest.approx(60.0**2, rel=0.05)
    # the unrolled coordinates are the arc length and the axial coordinate
    arc = 30.0 * np.arctan2(P.vertices[:, 0], P.vertices[:, 2] + 30.0)
    np.testing.assert_allclose(P.uv[:, 0], P.vertices[:, 1], atol=0.05)
    np.testing.assert_allclose(np.abs(P.uv[:, 1]), np.abs(arc), atol=0.05)
    with pytest.raises(ValueError, match="size"):
        cut_patch(T, [0, 0, 0], size=-1)
    with pytest.raises(ValueError, match="parallel"):
        cut_patch(T, [0, 0, 0], axis=P.normal)


def test_shipped_assets_have_notes_and_load():
    info = json.loads((ASSETS / "patches.json").read_text())
    readme = (ASSETS / "README.md").read_text()
    assert "CC-BY-SA-4.0" in readme and "MIT" in readme
    for name in ("calf", "knee", "forearm"):
        for sheet, n in (("9x9", 9), ("13x13", 13)):
            f = ASSETS / f"{name}_{sheet}.ply"
            assert f.is_file() and f.name in readme
            T = load_target(f)
            size = n * solver.Material().a
            assert info["patches"][f.stem]["size_mm"] == pytest.approx(size)
            assert 0.8 * size**2 < T.area < 1.2 * size**2
            assert f.stat().st_size < 2_000_000
    for lic in ("OpenLimbTT_DATA-LICENSE_CC-BY-SA-4.0.txt", "MeshTBD_LICENSE_MIT.txt"):
        assert (ASSETS / "licenses" / lic).is_file()


# -------------------------------------------------------------------------- smoothed surface
def test_smoothed_surface_keeps_substrate_only():
    pattern = np.zeros((6, 6), int)
    pattern[1:4, 1:4] = 1
    shape = stand_in_shape(pattern)
    s = smoothed_surface(shape)
    sub = shape.triangle_kind == 0
    assert len(s.triangles) == sub.sum()
    np.testing.assert_array_equal(s.nodes[s.triangles], shape.nodes[shape.triangles[sub]])
    # no top node survives; every substrate corner node on the lattice does
    assert set(s.node_index) <= set(np.unique(shape.triangles[sub]).tolist())
    top_nodes = np.unique(shape.triangles[shape.triangle_kind == 1])
    assert not np.isin(s.node_index, top_nodes).any()


def test_filled_surface_and_harmonic_fill():
    pattern = np.zeros((7, 7), int)
    pattern[2:5, 2:5] = 1  # the 2 x 2 inner lattice points of the block have no substrate node
    shape = stand_in_shape(pattern)
    pp = shape.point_positions
    assert np.isnan(pp).any(axis=1).sum() == 4
    X = harmonic_fill(shape.weave, pp)
    np.testing.assert_allclose(X, harmonic_fill_reference(shape.weave, pp), atol=1e-9)
    known = ~np.isnan(pp).any(axis=1)
    np.testing.assert_array_equal(X[known], pp[known])
    f = filled_surface(shape)
    s = smoothed_surface(shape)
    assert f.filled.sum() == 4 * pattern.sum()
    assert len(f.triangles) == len(s.triangles) + 4 * pattern.sum()
    # the filled display surface is a closed-over sheet: every edge is shared by at most two triangles
    # and only the sheet border is open
    e = np.sort(np.concatenate([f.triangles[:, [0, 1]], f.triangles[:, [1, 2]], f.triangles[:, [2, 0]]]), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    assert count.max() == 2
    assert (count == 1).sum() == 4 * 7  # border edges: 7 cells per side, each the edge of one triangle


def test_harmonic_fill_needs_a_boundary():
    w = solver.sheet(2)
    pp = np.full((9, 3), np.nan)
    with pytest.raises(ValueError, match="no substrate"):
        harmonic_fill(w, pp)
    with pytest.raises(ValueError, match=r"\(9, 3\)"):
        harmonic_fill(w, np.zeros((4, 3)))
