"""Shape export: every format re-loads with the same vertices; VTU carries the per-node fields."""

from __future__ import annotations

import types

import numpy as np
import pytest

import solver
from snagstudio.export import SHAPE_SUFFIXES, read_mesh, write_shape


def _stand_in(pattern, pitch=10.5, seed=0):
    """A RestShape-like object from the trivial shape (same array contract, perturbed nodes)."""
    tr = solver.trivial_shape(solver.sheet(*pattern.shape), pattern, pitch)
    q, n0 = tr.quads, len(tr.nodes)
    centre = tr.nodes[q].mean(axis=1)
    trivial = np.concatenate([tr.nodes, centre])
    c = np.arange(len(q)) + n0
    tris = np.stack([np.stack([q[:, k], q[:, (k + 1) % 4], c], axis=1) for k in range(4)], axis=1).reshape(-1, 3)
    kind = np.concatenate([tr.node_kind, tr.quad_kind]).astype(np.int8)
    rng = np.random.default_rng(seed)
    return types.SimpleNamespace(
        nodes=trivial + rng.normal(0, 0.5, trivial.shape),
        trivial_nodes=trivial,
        triangles=tris,
        triangle_kind=np.repeat(tr.quad_kind, 4).astype(np.int8),
        node_kind=kind,
    )


@pytest.fixture(scope="module")
def shape():
    p = np.zeros((4, 5), dtype=bool)
    p[1, 1] = p[2, 3] = p[2, 2] = True
    return _stand_in(p)


@pytest.mark.parametrize("suffix", SHAPE_SUFFIXES)
def test_round_trip_same_vertices(tmp_path, shape, suffix):
    f = write_shape(shape, tmp_path / f"s{suffix}")
    v, t = read_mesh(f)
    # PLY/STL/GLB store float32
    tol = 1e-4 if suffix in (".ply", ".stl", ".glb") else 1e-7
    assert len(t) == len(shape.triangles)
    np.testing.assert_allclose(v[t], shape.nodes[shape.triangles], atol=tol)
    if suffix != ".stl":  # STL has no shared vertices
        np.testing.assert_allclose(v, shape.nodes, atol=tol)
        assert np.array_equal(t, shape.triangles)


def test_vtu_fields(tmp_path, shape):
    import meshio

    dev = np.linspace(0, 1, len(shape.nodes))
    write_shape(shape, tmp_path / "s.vtu", fields={"deviation": dev})
    m = meshio.read(tmp_path / "s.vtu")
    assert np.array_equal(m.point_data["node_kind"], shape.node_kind)
    np.testing.assert_allclose(m.point_data["displacement"], shape.nodes - shape.trivial_nodes)
    np.testing.assert_allclose(m.point_data["deviation"], dev)
    assert np.array_equal(m.cell_data["kind"][0], shape.triangle_kind)


def test_npz_keeps_everything(tmp_path, shape):
    write_shape(shape, tmp_path / "s.npz")
    with np.load(tmp_path / "s.npz") as z:
        np.testing.assert_array_equal(z["node_trivial"], shape.trivial_nodes)
        np.testing.assert_array_equal(z["triangle_kind"], shape.triangle_kind)


def test_bad_input_writes_nothing(tmp_path, shape):
    with pytest.raises(ValueError, match="unknown suffix '.xyz'"):
        write_shape(shape, tmp_path / "s.xyz")
    with pytest.raises(ValueError, match="deviation.*shape"):
        write_shape(shape, tmp_path / "s.vtu", fields={"deviation": np.zeros(3)})
    with pytest.raises(ValueError, match="clash"):
        write_shape(shape, tmp_path / "s.vtu", fields={"node_kind": np.zeros(len(shape.nodes))})
    bad = types.SimpleNamespace(**{**vars(shape), "nodes": shape.nodes.copy()})
    bad.nodes[4, 1] = np.nan
    with pytest.raises(ValueError, match="node 4"):
        write_shape(bad, tmp_path / "s.obj")
    with pytest.raises(ValueError, match="does not exist"):
        write_shape(shape, tmp_path / "nope" / "s.ply")
    assert list(tmp_path.iterdir()) == []


def test_real_rest_shape(tmp_path):
    p = np.zeros((3, 3), dtype=int)
    p[1, 1] = 1
    try:
        rest = solver.solve(p, preset="preview")
    except solver.SolverError as exc:  # the solver is someone else's; do not hide export tests behind it
        pytest.skip(f"solver did not converge: {exc}")
    for suffix in (".vtu", ".glb"):
        v, t = read_mesh(write_shape(rest, tmp_path / f"r{suffix}"))
        np.testing.assert_allclose(v, rest.nodes, atol=1e-4)
        assert np.array_equal(t, rest.triangles)


# ------------------------------------------------------------------------------------ smoothed surface
@pytest.fixture(scope="module")
def block_rest():
    """A real rest shape whose 2 x 2 snag block has a lattice point inside it (filled by the export)."""
    p = np.zeros((4, 4), dtype=int)
    p[1:3, 1:3] = 1
    return solver.solve(p, preset="preview")


@pytest.fixture(scope="module")
def block_target(block_rest):
    from solver.geometry.target import Target
    from solver.geometry.registration import rotation_matrix

    R = rotation_matrix([0.4, -0.3, 0.9])
    return Target(block_rest.nodes @ R.T + [12.0, -4.0, 7.0], block_rest.triangles, name="moved")


@pytest.mark.parametrize("filled", [False, True])
@pytest.mark.parametrize("suffix", SHAPE_SUFFIXES)
def test_smoothed_round_trip_same_vertices(tmp_path, block_rest, suffix, filled):
    from snagstudio.export import smoothed_export, write_smoothed

    surf, _, _, _ = smoothed_export(block_rest, filled=filled)
    v, t = read_mesh(write_smoothed(block_rest, tmp_path / f"s{suffix}", filled=filled))
    tol = 1e-4 if suffix in (".ply", ".stl", ".glb") else 1e-7
    assert len(t) == len(surf.triangles)
    np.testing.assert_allclose(v[t], surf.nodes[surf.triangles], atol=tol)
    if suffix != ".stl":
        np.testing.assert_allclose(v, surf.nodes, atol=tol)
        assert np.array_equal(t, surf.triangles)


def test_smoothed_fields_and_deviation(tmp_path, block_rest, block_target):
    import meshio

    from solver.measure.deviation import shape_deviation
    from oracles import harmonic_fill_reference
    from solver.geometry.smooth import smoothed_surface

    sm = smoothed_surface(block_rest)
    write_smoothed = __import__("snagstudio.export", fromlist=["write_smoothed"]).write_smoothed
    m = meshio.read(write_smoothed(block_rest, tmp_path / "s.vtu", target=block_target))
    np.testing.assert_allclose(m.points, sm.nodes)
    assert np.array_equal(m.point_data["node_kind"], np.zeros(len(sm.nodes)))  # substrate only
    np.testing.assert_allclose(m.point_data["displacement"], block_rest.nodes[sm.node_index] - block_rest.trivial_nodes[sm.node_index])
    d = m.point_data["deviation"]
    assert d.shape == (len(sm.nodes),) and np.isfinite(d).all()
    assert d.max() < 1e-6  # the target is the shape itself, moved
    assert np.isfinite(m.point_data["deviation_normalized"]).all()

    # filled surface: made nodes get kind FILLED, and their displacement is the harmonic fill of the
    # lattice displacements (slow Gauss-Seidel reference), cell centres the mean of their corners
    m = meshio.read(write_smoothed(block_rest, tmp_path / "f.vtu", filled=True, target=block_target))
    kind = m.point_data["node_kind"]
    made = kind == 3
    assert made.sum() == 1 + 4  # the inner lattice point and 4 cell centres
    d = m.point_data["deviation"]
    assert np.isfinite(d).all() and d[~made].max() < 1e-6
    # filled nodes sit in the snag's hole, the target has the snag: about a pitch away, same pose
    dev = shape_deviation(block_rest, block_target)
    np.testing.assert_allclose(d[made], block_target.distance(m.points[made] @ dev.rotation.T + dev.translation))
    assert d[made].min() > 0.3 * block_rest.material.a
    w, tr = block_rest.weave, block_rest.trivial
    pn = tr.point_node
    disp = np.where((pn >= 0)[:, None], (block_rest.nodes - block_rest.trivial_nodes)[np.maximum(pn, 0)], np.nan)
    filled_disp = harmonic_fill_reference(w, disp)
    inner = np.flatnonzero(pn < 0)
    marked = np.flatnonzero(block_rest.theta)
    expect = np.concatenate([filled_disp[inner], filled_disp[w.cells[marked]].mean(axis=1)])
    np.testing.assert_allclose(m.point_data["displacement"][made], expect, atol=1e-8)
    assert m.cell_data["filled"][0].sum() == 4 * len(marked)


def test_smoothed_in_target_frame_lies_on_the_target(block_rest, block_target):
    from snagstudio.export import smoothed_export

    surf, fields, _, dev = smoothed_export(block_rest, target=block_target, frame="target")
    assert block_target.distance(surf.nodes).max() < 1e-6
    np.testing.assert_allclose(fields["deviation"], dev.distance)


def test_smoothed_bad_input_writes_nothing(tmp_path, block_rest, block_target):
    from solver.measure.deviation import shape_deviation
    from solver.geometry.smooth import smoothed_surface
    from snagstudio.export import write_smoothed

    other = solver.solve(np.eye(3, dtype=int), preset="preview")
    dev = shape_deviation(other, block_target)
    with pytest.raises(ValueError, match="another shape"):
        write_smoothed(block_rest, tmp_path / "s.vtu", deviation=dev)
    with pytest.raises(ValueError, match="pass target"):
        write_smoothed(block_rest, tmp_path / "s.vtu", filled=True, deviation=shape_deviation(block_rest, block_target))
    with pytest.raises(ValueError, match="frame"):
        write_smoothed(block_rest, tmp_path / "s.vtu", frame="world")
    with pytest.raises(ValueError, match="needs a target"):
        write_smoothed(block_rest, tmp_path / "s.vtu", frame="target")
    with pytest.raises(ValueError, match="clash"):
        write_smoothed(block_rest, tmp_path / "s.vtu", fields={"rest_node": np.zeros(len(smoothed_surface(block_rest).nodes))})
    with pytest.raises(ValueError, match="shape"):
        write_smoothed(block_rest, tmp_path / "s.vtu", fields={"curv": np.zeros(3)})
    with pytest.raises(ValueError, match="unknown suffix"):
        write_smoothed(block_rest, tmp_path / "s.dxf")
    assert list(tmp_path.iterdir()) == []


def test_export_command_writes_smoothed_and_deviation(tmp_path, block_rest, capsys):
    import json

    import meshio
    import trimesh

    from snagstudio.cli import main

    trimesh.Trimesh(block_rest.nodes + [3.0, 1.0, -2.0], block_rest.triangles, process=False).export(tmp_path / "scan.ply")
    design = {
        "format": "snagstudio-design",
        "version": 1,
        "name": "block",
        "weave": {"kind": "sheet", "M": 4, "N": 4},
        "pattern": {"rows": ["....", ".##.", ".##.", "...."]},
        "target": {"path": "scan.ply"},
        "solver": {"preset": "preview"},
    }
    (tmp_path / "d.json").write_text(json.dumps(design))
    assert main(["export", str(tmp_path / "d.json"), "--out", str(tmp_path / "out"), "--shape-formats", "vtu,obj"]) == 0
    out = tmp_path / "out"
    for name in ("rest-shape", "smoothed", "smoothed-filled"):
        m = meshio.read(out / f"{name}.vtu")
        assert np.isfinite(m.point_data["deviation"]).all()
        v, _ = read_mesh(out / f"{name}.obj")
        np.testing.assert_allclose(v, m.points, atol=1e-7)
    assert meshio.read(out / "smoothed.vtu").point_data["deviation"].max() < 1e-3  # PLY target is float32
    rows = (out / "deviation.csv").read_text().splitlines()
    assert rows[0].startswith("node,rest_node") and len(rows) == 1 + len(meshio.read(out / "smoothed.vtu").points)

    # a design naming a missing target fails before writing anything
    design["target"] = {"path": "gone.ply"}
    (tmp_path / "bad.json").write_text(json.dumps(design))
    assert main(["export", str(tmp_path / "bad.json"), "--out", str(tmp_path / "out2")]) != 0
    assert "gone.ply" in capsys.readouterr().err
    assert not (tmp_path / "out2").exists() or not any((tmp_path / "out2").iterdir())
