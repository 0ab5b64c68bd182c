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
    return types.SimpleNamespace(nodes=trivial + rng.normal(0, 0.5, trivial.shape), trivial_nodes=trivial,
                                 triangles=tris, triangle_kind=np.repeat(tr.quad_kind, 4).astype(np.int8),
                                 node_kind=kind)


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
