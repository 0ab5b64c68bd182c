"""Smoothing, deviation (registration), export and the fabrication sheet on 3D weaves."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh

import solver
from solver.model import weaves3d as W3
from solver.geometry.target import Target
from solver.measure.deviation import shape_deviation
from solver.geometry.registration import initial_poses, rotation_matrix
from solver.geometry.smooth import filled_surface, harmonic_fill, smoothed_surface
from oracles import harmonic_fill_reference
from snagstudio.design_file import Design, load_design, save_design
from snagstudio.export import SHAPE_SUFFIXES, read_mesh, smoothed_export


def cells_at(weave, *addresses):
    """Cell numbers of (face, row, col) addresses."""
    return [int(np.flatnonzero((weave.address == a).all(axis=1))[0]) for a in addresses]


@pytest.fixture(scope="module")
def cone():
    """Cone n = 4 with the paper's three sparse snags plus a 2 x 2 block on the apex fold (a filled point)."""
    w = W3.cone(4)
    th = np.zeros(w.n_cells, bool)
    th[cells_at(w, (0, 2, 1), (1, 3, 2), (2, 1, 3))] = True
    th[cells_at(w, (0, 0, 0), (1, 0, 0), (2, 0, 0))] = True  # the three cells at the apex: one block
    return solver.solve(th, weave=w, preset="preview")


@pytest.fixture(scope="module")
def column():
    """Closed 3 x 3 x 3 column (all spreads alike: the hard registration case), a block over an edge."""
    w = W3.column(3, 3, 3)
    th = np.zeros(w.n_cells, bool)
    th[cells_at(w, (0, 1, 1), (1, 1, 0), (1, 1, 1), (5, 2, 0))] = True
    return solver.solve(th, weave=w, preset="preview")


def boundary_edges(triangles):
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    return u[c == 1]


# -------------------------------------------------------------------------------------- smoothing
@pytest.mark.parametrize("name", ["cone", "column"])
def test_smoothed_surface_has_only_substrate(name, request):
    shape = request.getfixturevalue(name)
    sm = smoothed_surface(shape)
    assert (shape.node_kind[sm.node_index] == solver.SUBSTRATE).all()
    # exactly the rest shape's substrate triangles, nothing of the tops and walls
    assert len(sm.triangles) == int((shape.triangle_kind == solver.SUBSTRATE).sum())
    np.testing.assert_array_equal(sm.nodes, shape.nodes[sm.node_index])


def test_filled_cone_has_the_weave_boundary(cone):
    f = filled_surface(cone)
    w, pn = cone.weave, cone.trivial.point_node
    assert np.isnan(cone.point_positions).any()  # the apex lies inside the block: really filled
    assert trimesh.Trimesh(f.nodes, f.triangles, process=False).is_winding_consistent
    # boundary of the filled surface = boundary of the weave, lattice point by lattice point
    node_point = np.full(len(cone.nodes), -1)
    node_point[pn[pn >= 0]] = np.flatnonzero(pn >= 0)
    b = boundary_edges(f.triangles)
    assert (f.node_index[b] >= 0).all()
    got = np.sort(node_point[f.node_index[b]], axis=1)
    quads = w.cells
    want = boundary_edges(np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))
    assert {tuple(e) for e in got.tolist()} == {tuple(e) for e in want.tolist()}


def test_filled_column_is_watertight(column):
    f = filled_surface(column)
    m = trimesh.Trimesh(f.nodes, f.triangles, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert not trimesh.Trimesh(
        *(lambda s: (s.nodes, s.triangles))(smoothed_surface(column)), process=False
    ).is_watertight  # the holes are really there before filling


def test_harmonic_fill_matches_reference_across_folds(cone):
    X = cone.point_positions
    np.testing.assert_allclose(harmonic_fill(cone.weave, X), harmonic_fill_reference(cone.weave, X), atol=1e-9)


# -------------------------------------------------------------------------------------- deviation
@pytest.mark.parametrize("name", ["cone", "column"])
def test_deviation_against_itself_moved_is_zero(name, request):
    shape = request.getfixturevalue(name)
    rng = np.random.default_rng(7)
    for _ in range(3):
        R = rotation_matrix(rng.normal(size=3) * 1.5)
        target = Target(shape.nodes @ R.T + rng.normal(size=3) * 30, shape.triangles)
        dev = shape_deviation(shape, target)
        assert dev.hausdorff < 1e-6 * shape.material.a
        np.testing.assert_allclose(dev.rotation, R, atol=1e-6)


def test_column_registration_tries_every_axis_order(column):
    # all three spreads of a cube-like column are alike: the candidates include axis permutations
    x = smoothed_surface(column).nodes
    R, _ = initial_poses(x, Target(column.nodes, column.triangles))
    assert len(R) == 48
    np.testing.assert_allclose(np.einsum("aji,ajk->aik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert (np.linalg.det(R) > 0).all()


# -------------------------------------------------------------------------------- export, fabrication
@pytest.fixture(scope="module")
def cone_design(cone):
    return Design(weave_spec={"kind": "cone", "n": 4}, theta=cone.theta, material=cone.material, name="cone4", preset="preview")


def test_cone_export_files_reload(tmp_path, cone, cone_design):
    from snagstudio.cmd_export import export_design

    target = Target(cone.nodes + [5.0, 0.0, 0.0], cone.triangles, name="self")
    formats = [s[1:] for s in SHAPE_SUFFIXES]
    files = export_design(cone_design, tmp_path, shape=cone, shape_formats=formats, target=target, log=lambda m: None)
    tol = {"ply": 1e-4, "stl": 1e-4, "glb": 1e-4}
    expected = {"rest-shape": (cone.nodes, cone.triangles)}
    for name, filled in (("smoothed", False), ("smoothed-filled", True)):
        surf, fields, _, _ = smoothed_export(cone, filled=filled, target=target)
        assert np.isfinite(fields["deviation"]).all()
        expected[name] = (surf.nodes, surf.triangles)
    for name, (nodes, tris) in expected.items():
        for fmt in formats:
            v, t = read_mesh(tmp_path / f"{name}.{fmt}")
            np.testing.assert_allclose(v[t], nodes[tris], atol=tol.get(fmt, 1e-7))
    assert (tmp_path / "deviation.csv") in files
    # the design and its per-face pattern come back the same
    back = load_design(tmp_path / "design.json")
    assert back.weave_spec == {"kind": "cone", "n": 4} and np.array_equal(back.theta, cone.theta)
    from snagstudio.patterns3d import read_face_pattern

    assert np.array_equal(read_face_pattern(tmp_path / "pattern.txt", cone.weave), cone.theta)
    # the exported pattern names its weave, so it reads back without being told the weave
    from snagstudio.patterns3d import read_weave_pattern

    weave, theta, spec = read_weave_pattern(tmp_path / "pattern.txt")
    assert spec == {"kind": "cone", "n": 4} and weave.n_cells == cone.weave.n_cells
    assert np.array_equal(theta, cone.theta)


def test_cone_fabrication_sheet(tmp_path, cone, cone_design):
    from snagstudio.fabrication import cut_list, face_ribbon_labels, write_fabrication

    files = write_fabrication(cone_design, tmp_path, shape=cone)
    assert files[0].read_bytes().startswith(b"%PDF")
    svg = ET.parse(files[1]).getroot()
    gids = {el.get("id") for el in svg.iter()}
    assert {"face-0", "face-1", "face-2", "block-1", "rest-shape"} <= gids
    # every cone ribbon crosses one fold, so it is labelled on exactly two faces
    labels = cut_list(cone.weave, cone.theta, cone.material).label
    faces_of = {}
    for f, _, _, lab in face_ribbon_labels(cone.weave, labels):
        faces_of.setdefault(lab, set()).add(f)
    assert set(faces_of) == set(labels) and len(labels) == 12
    assert all(len(v) == 2 for v in faces_of.values())


def test_3d_design_with_target_round_trips(tmp_path, cone_design):
    from dataclasses import replace

    from snagstudio.design_file import TargetRef

    (tmp_path / "t.ply").write_bytes(b"")
    d = replace(cone_design, target=TargetRef(path=tmp_path / "t.ply", scale=2.0))
    back = load_design(save_design(d, tmp_path / "sub.json"))
    assert back.target.path.resolve() == (tmp_path / "t.ply").resolve() and back.target.scale == 2.0
    assert back.weave.name == "cone" and back.weave.n_cells == 48
