"""swarm.topology: MATH.md §4 vectors, stability verdicts, enumeration, topology selection."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from swarm import fov
from swarm import topology as T
from swarm.fov import SectorGeom

DEG = math.pi / 180.0


def _e(*pairs_1based: tuple[int, int]) -> np.ndarray:
    """MATH.md writes agents 1-based; the API is 0-based."""
    return np.array([(i - 1, j - 1) for i, j in pairs_1based], dtype=int).reshape(-1, 2)


# ----------------------------------------------------------------------------- MATH.md vectors


@pytest.mark.parametrize(
    ("n", "edges", "s_expected"),
    [
        (3, _e((1, 2), (2, 3)), [[1, -2, 1], [-1, 3, -2], [0, -1, 1]]),
        (
            4,
            _e((1, 2), (2, 3), (3, 4)),
            [[1, -2, 1, 0], [-1, 3, -3, 1], [0, -1, 3, -2], [0, 0, -1, 1]],
        ),
        (
            4,
            _e((1, 4), (2, 4), (3, 4)),
            [[1, 0, 0, -1], [0, 1, 0, -1], [0, 0, 1, -1], [-1, -1, -1, 3]],
        ),
    ],
    ids=["chain3", "chain4", "in-star"],
)
def test_math_vectors_s_matrix_and_verdict(n: int, edges: np.ndarray, s_expected: list) -> None:
    np.testing.assert_array_equal(T.s_matrix(n, edges), s_expected)
    rep = T.stability_report(n, edges)
    assert rep.stable and rep.forest and rep.s_psd and rep.failed is None
    assert rep.min_eig == pytest.approx(0.0, abs=1e-12)
    assert rep.witness is None
    assert rep.edge_psd is True and rep.cross_check_ok is True
    d = rep.to_dict()
    assert {"stable", "forest", "s_psd", "min_eig"} <= d.keys() and d["stable"] is True


def test_incidence_and_laplacians_of_chain() -> None:
    e = _e((1, 2), (2, 3))
    b = T.incidence(3, e)
    np.testing.assert_array_equal(b, [[1, 0], [-1, 1], [0, -1]])
    np.testing.assert_array_equal(T.incidence_plus(3, e), [[1, 0], [0, 1], [0, 0]])
    np.testing.assert_array_equal(T.laplacian(3, e), [[1, -1, 0], [-1, 2, -1], [0, -1, 1]])
    np.testing.assert_array_equal(T.laplacian_d(3, e), b @ T.incidence_plus(3, e).T)
    np.testing.assert_array_equal(T.edge_laplacian(3, e), [[2, -1], [-1, 2]])
    np.testing.assert_array_equal(T.edge_laplacian_d(3, e), [[1, -1], [0, 1]])
    # S = L L_dᵀ = B L_E^d Bᵀ.
    s = T.s_matrix(3, e)
    np.testing.assert_array_equal(s, T.laplacian(3, e) @ T.laplacian_d(3, e).T)
    np.testing.assert_array_equal(s, b @ T.edge_laplacian_d(3, e) @ b.T)


@pytest.mark.parametrize(
    ("n", "edges", "cycle_len"),
    [
        (2, _e((1, 2), (2, 1)), 2),
        (3, _e((1, 2), (2, 3), (3, 1)), 3),
        (4, _e((1, 2), (2, 3), (3, 4), (4, 1)), 4),
        (3, _e((1, 2), (1, 2)), 2),
        (4, _e((1, 2), (3, 2), (3, 4), (1, 4)), 4),  # an undirected cycle, not a directed one
    ],
    ids=["antiparallel", "directed-3", "directed-4", "parallel", "mixed-4"],
)
def test_non_forests_are_not_stable_with_cycle_witness(
    n: int, edges: np.ndarray, cycle_len: int
) -> None:
    rep = T.stability_report(n, edges)
    assert not rep.forest and not rep.stable
    assert "not a forest" in rep.failed
    assert np.linalg.matrix_rank(T.edge_laplacian(n, edges)) < len(edges)  # L_E singular
    cyc = rep.witness_cycle
    assert cyc is not None and len(cyc) == cycle_len and rep.witness == cyc
    # The witness really is a cycle: every node on it has even degree in those edges.
    deg = np.zeros(n, dtype=int)
    for k in cyc:
        deg[edges[k]] += 1
    assert np.all(deg % 2 == 0)
    assert rep.edge_psd is None and rep.cross_check_ok is None


def test_unstable_tree_has_negative_eigen_witness() -> None:
    # Five agents sense agent 5, which senses agent 6: Q = 5t² + s² − 5ts is indefinite.
    e = np.array([(0, 5), (1, 5), (2, 5), (3, 5), (4, 5), (5, 6)])
    rep = T.stability_report(7, e)
    assert rep.forest and not rep.s_psd and not rep.stable
    assert rep.failed.startswith("S is not PSD")
    assert rep.edge_psd is False and rep.cross_check_ok is True
    v = rep.witness_vector
    assert v is not None and v.shape == (7,)
    s = T.s_matrix(7, e)
    assert v @ (0.5 * (s + s.T)) @ v == pytest.approx(rep.min_eig) and rep.min_eig < -1e-3
    # Four in-edges is the boundary: λ_min of the edge form is exactly 0 and still stable.
    rep4 = T.stability_report(6, np.array([(0, 4), (1, 4), (2, 4), (3, 4), (4, 5)]))
    assert rep4.stable and rep4.edge_min_eig == pytest.approx(0.0, abs=1e-12)


def test_validation_names_the_problem() -> None:
    with pytest.raises(ValueError, match="self-loop"):
        T.stability_report(3, [(1, 1)])
    with pytest.raises(ValueError, match=r"edges\[1\] = \(0, 3\) names an agent outside"):
        T.stability_report(3, [(0, 1), (0, 3)])
    with pytest.raises(ValueError, match=r"shape \(E, 2\)"):
        T.stability_report(3, [(0, 1, 2)])
    with pytest.raises(ValueError, match="n must be"):
        T.stability_report(-1, [])
    with pytest.raises(ValueError, match="integer"):
        T.incidence(3, [(0.5, 1.0)])
    empty = T.stability_report(3, [])
    assert empty.stable and empty.min_eig == 0.0


# ----------------------------------------------------------------------------- enumeration


def _quadratic_form_matrix(edges: tuple[tuple[int, int], ...]) -> np.ndarray:
    """Independent construction of (L_E^d + L_E^dᵀ)/2 from Q(x) = Σ_v O_v (O_v − I_v)."""
    m = len(edges)
    q = np.zeros((m, m))
    nodes = {v for e in edges for v in e}
    for v in nodes:
        out = [k for k, (i, _) in enumerate(edges) if i == v]
        inc = [k for k, (_, j) in enumerate(edges) if j == v]
        for a in out:
            for b in out:
                q[a, b] += 1.0
            for c in inc:
                q[a, c] -= 0.5
                q[c, a] -= 0.5
    return q


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_enumeration_counts_and_cross_check(n: int) -> None:
    trees = list(T.labelled_trees(n))
    assert len(trees) == n ** (n - 2) if n >= 2 else len(trees) == 1
    assert len(set(trees)) == len(trees)
    for t in trees:
        assert len(t) == n - 1 and T.is_forest(n, t)
    verdicts = list(T.enumerate_oriented(n))
    assert len(verdicts) == len(trees) * 2 ** (n - 1)
    assert len({v.edges for v in verdicts}) == len(verdicts)
    for v in verdicts:
        rep = v.report
        assert rep.forest and rep.cross_check_ok, v.edges
        lam = np.linalg.eigvalsh(_quadratic_form_matrix(v.edges))[0] if v.edges else 0.0
        assert (lam >= -1e-9) == rep.stable, v.edges
    forests = list(T.labelled_forests(n))
    assert len(forests) == {1: 1, 2: 2, 3: 7, 4: 38, 5: 291}[n]  # OEIS A001858
    n_oriented = sum(2 ** len(f) for f in forests)
    fv = list(T.enumerate_oriented(n, kind="forests"))
    assert len(fv) == n_oriented
    assert all(v.report.forest and v.report.cross_check_ok for v in fv)
    if n >= 4:
        # Some orientations of a tree pass and some fail (MATH.md §4).
        assert any(v.report.stable for v in verdicts)
        assert any(not v.report.stable for v in verdicts)


def test_bipartite_orientations_are_always_stable() -> None:
    """Orienting every tree edge from one colour class to the other makes Q = Σ O_v² ≥ 0."""
    for t in T.labelled_trees(5):
        colour = {0: 0}
        changed = True
        while changed:
            changed = False
            for a, b in t:
                if a in colour and b not in colour:
                    colour[b], changed = 1 - colour[a], True
                elif b in colour and a not in colour:
                    colour[a], changed = 1 - colour[b], True
        ori = np.array([(a, b) if colour[a] == 0 else (b, a) for a, b in t])
        assert T.stability_report(5, ori).stable


def test_enumeration_refuses_large_n() -> None:
    with pytest.raises(ValueError, match="too large"):
        next(T.labelled_trees(T.ENUM_MAX_N + 1))
    with pytest.raises(ValueError, match="kind"):
        next(T.enumerate_oriented(3, kind="dags"))


# ----------------------------------------------------------------------------- candidates


def _cams(beta_deg: float = 90, rho: float = 8.0, count: int = 4) -> list[SectorGeom]:
    vp = fov.virtual_points(beta_deg * DEG, rho)
    return [SectorGeom(k * math.pi / 2, vp) for k in range(count)]


PAPER_POS = np.array([[0.0, 0.0], [4.5, 1.0], [9.0, -0.5], [13.5, 0.0]])


def test_candidate_edges_paper_layout() -> None:
    secs = [_cams() for _ in range(4)]
    cand = T.candidate_edges(PAPER_POS, np.zeros(4), secs)
    got = {tuple(e) for e in cand.edges.tolist()}
    # Neighbours 4.5 m apart see each other (forward/rear camera); 9 m exceeds ρ_s = 8 m.
    assert got == {(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)}
    assert np.all(np.diff(cand.margin_m) <= 0)  # sorted by decreasing margin
    np.testing.assert_array_equal(
        cand.sector, fov.assign_sectors(PAPER_POS, np.zeros(4), secs, cand.edges)
    )
    for (i, j), k, mm, m in zip(
        cand.edges, cand.sector, cand.margins_m, cand.margin_m, strict=True
    ):
        th = secs[i][k].mount_rad
        np.testing.assert_allclose(mm, fov.margins_m(PAPER_POS[j], PAPER_POS[i], th, secs[i][k].vp))
        assert m == pytest.approx(mm.min()) and m >= 0
    no_leader = T.candidate_edges(PAPER_POS, np.zeros(4), secs, no_out={3})
    assert {tuple(e) for e in no_leader.edges.tolist()} == got - {(3, 2)}
    with pytest.raises(ValueError, match="no_out"):
        T.candidate_edges(PAPER_POS, np.zeros(4), secs, no_out={7})
    with pytest.raises(ValueError, match="3-D FOV is not supported"):
        T.candidate_edges(np.zeros((4, 3)), np.zeros(4), secs)


# ----------------------------------------------------------------------------- selection


def _brute_force(n: int, cand: T.Candidates, roots: frozenset[int] = frozenset()) -> float | None:
    """Largest bottleneck over all stable spanning forests (one tree per root, or one tree)."""
    want = n - max(1, len(roots))
    best: float | None = None
    for combo in itertools.combinations(range(len(cand.edges)), want):
        e = cand.edges[list(combo)]
        comps = T._components(n, e)
        if len(comps) != max(1, len(roots)):
            continue
        if roots and any(len(roots.intersection(c)) != 1 for c in comps):
            continue
        if not T.is_forest(n, e) or not T.stability_report(n, e).stable:
            continue
        m = float(cand.margin_m[list(combo)].min())
        if best is None or m > best:
            best = m
    return best


def _random_layout(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, list]:
    pos = rng.uniform(0, 9, (n, 2))
    yaw = rng.uniform(-math.pi, math.pi, n)
    secs = [_cams(count=int(rng.integers(1, 5))) for _ in range(n)]
    return pos, yaw, secs


def test_selection_matches_brute_force_on_random_layouts() -> None:
    rng = np.random.default_rng(2024)
    feasible = infeasible = greedy_ok = 0
    for _ in range(60):
        n = int(rng.integers(3, 6))
        pos, yaw, secs = _random_layout(rng, n)
        cand = T.candidate_edges(pos, yaw, secs)
        best = _brute_force(n, cand)
        if best is None:
            infeasible += 1
            with pytest.raises(T.NoStableTopology) as ei:
                T.select_topology(pos, yaw, secs, method="exact")
            assert ei.value.best is not None and ei.value.best.report.stable
            assert not ei.value.best.connected
            continue
        feasible += 1
        sel = T.select_topology(pos, yaw, secs)  # auto: exact for this n
        assert sel.exact and sel.connected and sel.report.stable
        assert sel.min_margin_m == pytest.approx(best, abs=1e-12)
        assert len(sel.edges) == n - 1
        cset = {tuple(e) for e in cand.edges.tolist()}
        assert all(tuple(e) in cset for e in sel.edges.tolist())
        np.testing.assert_array_equal(sel.sector, fov.assign_sectors(pos, yaw, secs, sel.edges))
        try:
            gr = T.select_topology(pos, yaw, secs, method="greedy")
        except T.NoStableTopology as exc:
            assert exc.best.report.stable
            continue
        assert not gr.exact and gr.report.stable and gr.connected
        assert gr.min_margin_m <= best + 1e-12
        greedy_ok += 1
    assert feasible >= 15 and infeasible >= 5  # the seed exercises both answers
    assert greedy_ok >= 0.8 * feasible  # the greedy connects where the optimum does, mostly


def test_selection_with_leader_and_roots() -> None:
    secs = [_cams() for _ in range(4)]
    sel = T.select_topology(PAPER_POS, np.zeros(4), secs, no_out={3})
    assert sel.connected and sel.report.stable
    assert 3 not in sel.edges[:, 0].tolist()  # the leader senses nobody
    cand = T.candidate_edges(PAPER_POS, np.zeros(4), secs, no_out={3})
    assert sel.min_margin_m == pytest.approx(_brute_force(4, cand))
    # Two roots: one tree each, every agent attached to one of them.
    two = T.select_topology(PAPER_POS, np.zeros(4), secs, roots={0, 3}, no_out={0, 3})
    assert two.connected and len(two.components) == 2
    assert all(len({0, 3} & set(c)) == 1 for c in two.components)
    cand_no = T.candidate_edges(PAPER_POS, np.zeros(4), secs, no_out={0, 3})
    assert len(cand_no.edges) == 4
    assert two.min_margin_m == pytest.approx(_brute_force(4, cand_no, frozenset({0, 3})))
    greedy = T.select_topology(PAPER_POS, np.zeros(4), secs, roots={0, 3}, method="greedy")
    assert greedy.connected and len(greedy.components) == 2


def test_no_topology_when_an_agent_is_out_of_sight() -> None:
    pos = np.vstack([PAPER_POS, [[40.0, 40.0]]])
    secs = [_cams() for _ in range(5)]
    for method in ("exact", "greedy"):
        with pytest.raises(T.NoStableTopology, match=r"isolated: \[4\]") as ei:
            T.select_topology(pos, np.zeros(5), secs, method=method)
        assert isinstance(ei.value, ValueError)
        best = ei.value.best
        assert best.report.stable and not best.connected and len(best.components) == 2
    part = T.select_topology(pos, np.zeros(5), secs, require_connected=False)
    assert not part.connected and (4,) in part.components and len(part.edges) == 3


def _in_star_with_tail() -> tuple[np.ndarray, np.ndarray, list]:
    """Geometry whose only candidates are u_k → v (k = 1..5) and v → w: a unique spanning tree
    that fails S PSD, so no stable topology exists although the candidates connect."""
    narrow = fov.virtual_points(30 * DEG, 4.0)
    pos = [(0.0, 0.0), (3.0, 0.0)]  # v, w
    yaw = [0.0, 0.0]
    secs: list[list[SectorGeom]] = [[SectorGeom(0.0, fov.virtual_points(30 * DEG, 5.0))], []]
    for ang in (90, 135, 180, 225, 270):
        a = ang * DEG
        pos.append((3.0 * math.cos(a), 3.0 * math.sin(a)))
        yaw.append(a + math.pi)  # facing v
        secs.append([SectorGeom(0.0, narrow)])
    return np.array(pos), np.array(yaw), secs


def test_no_topology_when_candidates_connect_but_none_is_stable() -> None:
    pos, yaw, secs = _in_star_with_tail()
    cand = T.candidate_edges(pos, yaw, secs)
    assert {tuple(e) for e in cand.edges.tolist()} == {(0, 1), *((k, 0) for k in range(2, 7))}
    assert not T.stability_report(7, cand.edges).stable
    for method in ("exact", "greedy"):
        with pytest.raises(T.NoStableTopology, match="candidate edges connect the swarm") as ei:
            T.select_topology(pos, yaw, secs, method=method)
        best = ei.value.best
        assert best.report.stable and len(best.edges) == 5
    # Dropping one sensing agent leaves a four-in-star with a tail, which is stable.
    sel = T.select_topology(pos[:6], yaw[:6], secs[:6])
    assert sel.connected and len(sel.edges) == 5


def test_greedy_on_a_large_swarm_is_stable_and_spanning() -> None:
    rng = np.random.default_rng(7)
    n = 150
    side = math.ceil(math.sqrt(n))
    grid = np.array([(x * 4.0, y * 4.0) for x in range(side) for y in range(side)][:n])
    pos = grid + rng.normal(0, 0.4, (n, 2))
    yaw = rng.uniform(-0.3, 0.3, n)
    secs = [_cams() for _ in range(n)]
    sel = T.select_topology(pos, yaw, secs, no_out={0})
    assert not sel.exact and sel.connected and len(sel.edges) == n - 1
    assert sel.report.stable and sel.min_margin_m > 0
    assert 0 not in sel.edges[:, 0].tolist()
    # Every chosen edge starts inside s̃ of its assigned sector.
    np.testing.assert_array_equal(sel.sector, fov.assign_sectors(pos, yaw, secs, sel.edges))


def test_select_validation() -> None:
    secs = [_cams() for _ in range(4)]
    with pytest.raises(ValueError, match="method"):
        T.select_topology(PAPER_POS, np.zeros(4), secs, method="magic")
    with pytest.raises(ValueError, match="roots"):
        T.select_topology(PAPER_POS, np.zeros(4), secs, roots={9})
    with pytest.raises(ValueError, match="roots"):
        T.select_topology(PAPER_POS, np.zeros(4), secs, roots=set())
