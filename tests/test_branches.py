"""Rest shapes are stable equilibria: inertia, branch switching, alternatives (docs/solver.md, "Stable rest shapes").

The oracles are of another kind than the solver's own checks (tests/branch_oracle.py): dense eigenvalues instead of
the block LDLᵀ's inertia and inverse iteration, and SciPy's trust-region minimiser instead of the path's Newton.
"""

import hashlib
import subprocess
import sys

import numpy as np
import pytest

import solver
from branch_oracle import dense_eigenvalues, minimise, numpy_system, perturb
from solver.geometry.align import rigid_align
from solver.morph.stability import negative_pivots, symmetric_full
from solver.model.weaves3d import cone


def cells(M, *rc):
    p = np.zeros((M, M), bool)
    for r, c in rc:
        p[r, c] = True
    return p


#: mirror-symmetric patterns of every kind (pattern[r, c] is the cell at x index r, y index c)
SYMMETRIC = {
    "mirror x 7x7": cells(7, (1, 2), (5, 2)),
    "mirror y 9x9": cells(9, (2, 1), (2, 7), (6, 3), (6, 5)),
    "diagonal 9x9": cells(9, (2, 5), (5, 2), (6, 6)),
    "diagonal 7x7": cells(7, (2, 2), (4, 4)),
    "four-fold centre 7x7": cells(7, (3, 3)),
    "point 9x9": cells(9, (2, 3), (6, 5), (4, 4)),
    "four-fold centre 9x9": cells(9, (4, 4)),
    "four-fold 11x11": cells(11, (3, 3), (3, 7), (7, 3), (7, 7)),
}


def cone_pattern(n=5):
    w = cone(n)
    theta = np.zeros(w.n_cells, bool)
    addr = np.asarray(w.address)
    theta[(addr[:, 1] == 1) & (addr[:, 2] == 2)] = True  # one cell at the same place on each of the three sectors
    return w, theta


@pytest.fixture(scope="module")
def shapes():
    return {name: solver.solve(p) for name, p in SYMMETRIC.items()}


def test_the_issue_examples_reach_their_stable_states():
    # docs/model.md "Reference figures": 11 x 11, four single-cell snags; 9 x 9 centre cell; 9 x 9 3 x 3 centre block
    for p, stable, path_end in (
        (SYMMETRIC["four-fold 11x11"], 3719.492, 3726.614),
        (SYMMETRIC["four-fold centre 9x9"], 933.652, 933.837),
        (cells(9, *[(r, c) for r in (3, 4, 5) for c in (3, 4, 5)]), 1870.141, 1873.912),
    ):
        s = solver.solve(p)
        assert s.energy == pytest.approx(stable, abs=1e-3)
        assert s.stats["stable"] and s.stable
        assert solver.solve(p, stable=False).energy == pytest.approx(path_end, abs=1e-3)


@pytest.mark.parametrize("name", sorted(SYMMETRIC))
def test_every_returned_symmetric_shape_is_stable_by_dense_eigenvalues(shapes, name):
    s = shapes[name]
    ev = dense_eigenvalues(s)
    assert s.stats["stable"]
    assert ev[0] > 1e-10 * ev[-1], f"lowest eigenvalue {ev[0]:.3g}"


@pytest.mark.parametrize("preset", ["preview", "reference"])
@pytest.mark.parametrize("name", ["diagonal 7x7", "four-fold centre 9x9"])
def test_every_preset_returns_the_stable_state(shapes, name, preset):
    s = solver.solve(SYMMETRIC[name], preset=preset)
    assert s.stats["stable"]
    assert dense_eigenvalues(s)[0] > 0.0
    assert s.energy == pytest.approx(shapes[name].energy, rel=1e-7)


@pytest.mark.parametrize("name", ["diagonal 7x7", "four-fold centre 7x7", "four-fold centre 9x9", "point 9x9"])
def test_energy_is_that_of_perturb_and_minimize(shapes, name):
    # from the end of the path only followed, perturbed at random, a trust-region minimiser finds the stable
    # state; the solver's energy is that one's, and nothing lower lies near the solver's shape
    s = shapes[name]
    path_end = solver.solve(SYMMETRIC[name], stable=False)
    _, E_min, res = minimise(path_end, perturb(path_end.nodes, 0.01, seed=1))
    assert E_min <= path_end.energy + 1e-9 * path_end.energy
    assert abs(s.energy - E_min) <= 1e-7 * abs(E_min), (s.energy, E_min, res.message)
    for seed in (2, 3):
        _, E_near, _ = minimise(s, perturb(s.nodes, 0.05, seed))
        assert E_near >= s.energy - 1e-7 * abs(s.energy)


def test_inertia_and_lowest_eigenpair_agree_with_dense_eigenvalues():
    # at the unstable end of the path and at the stable state: the block LDLᵀ's count of negative pivots is the
    # count of negative eigenvalues, and the lowest eigenpair is the dense solver's
    for name in ("diagonal 7x7", "four-fold centre 7x7", "four-fold centre 9x9"):
        for stable in (False, True):
            s = solver.solve(SYMMETRIC[name], stable=stable)
            model = numpy_system(s)
            _, K = model.residual(np.array(s.nodes), 1.0)
            fast = solver.SelfMorphing(model.mesh, model.fixed, model.asm)
            fast.apply_inverse(K, np.zeros(K.shape[0]))
            w, V = np.linalg.eigh(symmetric_full(K).toarray())
            count = negative_pivots(fast.factor)
            if fast.factor.used in ("block", "cholmod-llt", "cholmod-ldlt", "qdldl"):  # (SuperLU gives no inertia)
                assert count == int(np.sum(w < 0)), (name, stable, w[:3])
            else:
                assert count is None
            assert fast.instability(K) == (w[0] < 0)
            mu, phi = fast.lowest_mode(K)
            assert mu == pytest.approx(w[0], rel=1e-6, abs=1e-9 * w[-1])
            assert abs(phi @ V[:, 0]) > 0.999
            if not stable:
                assert w[0] < 0


def test_asymmetric_patterns_follow_the_path_unchanged():
    rng = np.random.default_rng(5)
    for _ in range(4):
        p = rng.random((9, 9)) < 0.2
        if np.array_equal(p, p[::-1]) or np.array_equal(p, p[:, ::-1]) or np.array_equal(p, p.T):
            continue
        s, path = solver.solve(p), solver.solve(p, stable=False)
        assert s.stats["switches"] == [] and s.stats["stable"]
        assert np.array_equal(s.nodes, path.nodes)


def test_the_branch_is_chosen_deterministically_in_every_process():
    p = SYMMETRIC["four-fold centre 9x9"]
    a, b = solver.solve(p), solver.solve(p)
    assert np.array_equal(a.nodes, b.nodes)
    code = (
        "import numpy as np, solver, hashlib; p = np.zeros((9, 9), bool); p[4, 4] = True; "
        "print(hashlib.sha256(solver.solve(p).nodes.tobytes()).hexdigest())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == hashlib.sha256(a.nodes.tobytes()).hexdigest()


def _substrate(shape):
    """(M+1, N+1, 3) substrate grid with the x and y coordinates in units of the pitch."""
    return shape.grid


def _mirrored(grid, how, M):
    a = 1.0  # (the grid is compared after a rigid alignment: the reflection's offset does not matter)
    g = grid.copy()
    if how == "x":
        g = g[::-1]
        g[..., 0] = -g[..., 0]
    elif how == "T":
        g = g.transpose(1, 0, 2)[..., [1, 0, 2]]
    return g * a


def _distance(g1, g2):
    ok = np.isfinite(g1[..., 0]) & np.isfinite(g2[..., 0])
    A, B = g1[ok], g2[ok]
    R, t = rigid_align(A, B)
    return float(np.max(np.linalg.norm(A @ R.T + t - B, axis=1)))


def test_mirror_patterns_give_mirror_shapes_up_to_the_branch_convention():
    # P is symmetric about the diagonal and loses stability; its mirror about x is symmetric about the other
    # diagonal. Its rest shape is the mirror of P's rest shape or of that shape's mirror image across P's own
    # diagonal (the other branch): which one is the sign convention's choice.
    P = SYMMETRIC["diagonal 9x9"]
    s = solver.solve(P)
    assert s.stats["switches"], "this pattern is expected to lose stability"
    q = solver.solve(P[::-1])
    G = s.grid
    candidates = [_mirrored(G, "x", 9), _mirrored(_mirrored(G, "T", 9), "x", 9)]
    d = min(_distance(c, q.grid) for c in candidates)
    assert d < 1e-4
    assert q.energy == pytest.approx(s.energy, rel=1e-9)


def test_preview_and_refine_stay_on_the_final_branch():
    p = SYMMETRIC["four-fold centre 9x9"]
    final = solver.solve(p)
    preview = solver.solve(p, preset="preview")
    refined = solver.refine(preview)
    assert preview.stats["stable"] and refined.stats["stable"]
    assert _distance(preview.grid, final.grid) < 5e-3
    assert _distance(refined.grid, final.grid) < 1e-4


def test_youngs_modulus_scales_energy_not_shape_on_a_switching_pattern():
    p = SYMMETRIC["four-fold centre 9x9"]
    a = solver.solve(p)
    b = solver.solve(p, material=solver.Material(E=2 * solver.Material().E))
    assert b.energy == pytest.approx(2 * a.energy, rel=1e-9)
    assert np.max(np.abs(a.nodes - b.nodes)) < 1e-6


def test_no_stable_state_within_the_allowed_switches_is_an_error():
    with pytest.raises(solver.SolverError, match="no stable equilibrium") as err:
        solver.solve(SYMMETRIC["four-fold centre 9x9"], max_switches=0)
    assert err.value.diagnostics["reason"] == "unstable"


def test_stats_report_each_switch():
    s = solver.solve(SYMMETRIC["four-fold centre 9x9"])
    (sw,) = s.stats["switches"]
    assert 0.7 < sw["lambda"] < 0.9 and sw["eigenvalue"] < 0
    assert sw["energy_after"] < sw["energy_before"]
    assert sw["kind"] == "bifurcation"


def test_alternatives_list_the_left_equilibrium_and_count_the_mirror_image():
    p = SYMMETRIC["four-fold centre 9x9"]
    s = solver.solve(p)
    alts = s.alternatives
    assert [a.name for a in alts] == ["rest shape", "left equilibrium"]
    rest, left = alts
    assert rest.stable and rest.mirror_images == 2
    assert not left.stable
    path_end = solver.solve(p, stable=False)
    assert left.energy == pytest.approx(path_end.energy, rel=1e-7)
    assert left.margin == pytest.approx(path_end.energy - s.energy, rel=1e-4)
    assert solver.solve(cells(9, (2, 3), (5, 6), (6, 1))).alternatives == []


def test_a_symmetric_cone_ends_stable():
    w, theta = cone_pattern()
    s = solver.solve(theta, weave=w)
    assert s.stats["stable"]
    assert dense_eigenvalues(s)[0] > 0.0
