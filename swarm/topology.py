"""Sensing-graph algebra, the stability test of Theorem 1, and topology selection (MATH.md §4).

Graphs are directed *sensing* graphs on ``n`` agents numbered 0..n−1; an edge ``(i, j)``
(0-based) means i senses j (j must stay inside one of i's FOV sectors). ``edges`` is an
(E, 2) int array (or a sequence of pairs); edge k is column k of the incidence matrices.

Matrices (all float64)::

    B    (n, E)   incidence: +1 at the tail i, −1 at the head j
    B₊   (n, E)   B with the −1 entries zeroed
    L    = B Bᵀ     (n, n)      L_d   = B B₊ᵀ  (n, n)
    L_E  = Bᵀ B     (E, E)      L_E^d = Bᵀ B₊  (E, E)
    S    = B Bᵀ B₊ Bᵀ = L L_dᵀ  (n, n)  the structural Lyapunov matrix (not symmetric)

A graph is *stable* when (a) L_E is invertible — iff the undirected multigraph is a forest
(antiparallel pairs, parallel edges and cycles make it singular) — and (b) S is PSD in the
sense λ_min((S + Sᵀ)/2) ≥ −tol·max(1, max|S|), tol = 1e-9. For a forest, S = B L_E^d Bᵀ with
Bᵀ onto ℝ^E, so (b) ⇔ (L_E^d + L_E^dᵀ)/2 PSD: the |E|×|E| cross-check. Its quadratic form
is Q(x) = Σ_v O_v (O_v − I_v) with O_v, I_v the sums of x over the out- and in-edges of v;
so an orientation in which no agent both senses and is sensed is always stable, while e.g.
five agents sensing one agent that senses a sixth is not (5t² + s² − 5ts is indefinite).

Topology selection: candidate edges (i, j) are the pairs with x_j ∈ s̃ of one of i's
sectors; :func:`select_topology` picks a stable spanning forest among them that connects the
swarm as far as possible and maximises the smallest barrier margin.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from swarm import fov
from swarm.errors import SwarmError
from swarm.fov import SectorGeom

__all__ = [
    "PSD_TOL",
    "Candidates",
    "NoStableTopology",
    "OrientedVerdict",
    "StabilityReport",
    "TopologyError",
    "TopologySelection",
    "candidate_edges",
    "edge_laplacian",
    "edge_laplacian_d",
    "edge_psd_test",
    "enumerate_oriented",
    "find_cycle",
    "incidence",
    "incidence_plus",
    "is_forest",
    "labelled_forests",
    "labelled_trees",
    "laplacian",
    "laplacian_d",
    "orientations",
    "s_matrix",
    "select_topology",
    "stability_report",
]

#: Relative tolerance of the PSD tests (scaled by max(1, max|M|)).
PSD_TOL = 1e-9
#: Largest n accepted by the exhaustive enumerations (they grow like n^(n-2) 2^(n-1)).
ENUM_MAX_N = 7


class TopologyError(SwarmError, ValueError):
    """Bad graph input (shape, index range, self-loop) or an impossible request."""


class NoStableTopology(TopologyError):
    """No stable spanning forest among the candidate edges connects the swarm.

    ``reason`` says why; ``best`` is the most connected stable forest found (a
    :class:`TopologySelection`, possibly with no edges) so a caller can still inspect it.
    """

    def __init__(self, reason: str, *, best: TopologySelection | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.best = best


# ----------------------------------------------------------------------------- input checks


def _check_n(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or int(n) < 0:
        raise TopologyError(f"n must be a non-negative integer agent count, got {n!r}")
    return int(n)


def _edges(n: int, edges: object, name: str = "edges") -> np.ndarray:
    """``edges`` as an (E, 2) int array of 0-based (i, j), checked against n."""
    arr = np.asarray(edges)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=int)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise TopologyError(f"{name} must have shape (E, 2) of 0-based (i, j), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer) and not (
        np.issubdtype(arr.dtype, np.number) and np.all(np.mod(arr, 1) == 0)
    ):
        raise TopologyError(f"{name} must hold integer agent indices, got dtype {arr.dtype}")
    arr = arr.astype(int)
    for k, (i, j) in enumerate(arr.tolist()):
        if not (0 <= i < n and 0 <= j < n):
            raise TopologyError(f"{name}[{k}] = ({i}, {j}) names an agent outside 0..{n - 1}")
        if i == j:
            raise TopologyError(f"{name}[{k}] = ({i}, {j}) is a self-loop")
    return arr


# ----------------------------------------------------------------------------- matrices


def incidence(n: int, edges: object) -> np.ndarray:
    """Incidence B (n, E): +1 at the tail (sensing agent), −1 at the head."""
    n = _check_n(n)
    e = _edges(n, edges)
    b = np.zeros((n, e.shape[0]))
    cols = np.arange(e.shape[0])
    b[e[:, 0], cols] = 1.0
    b[e[:, 1], cols] = -1.0
    return b


def incidence_plus(n: int, edges: object) -> np.ndarray:
    """B₊ (n, E): the +1 (tail) entries of B only."""
    return np.maximum(incidence(n, edges), 0.0)


def laplacian(n: int, edges: object) -> np.ndarray:
    """L = B Bᵀ (n, n), the undirected graph Laplacian."""
    b = incidence(n, edges)
    return b @ b.T


def laplacian_d(n: int, edges: object) -> np.ndarray:
    """L_d = B B₊ᵀ (n, n)."""
    b = incidence(n, edges)
    return b @ np.maximum(b, 0.0).T


def edge_laplacian(n: int, edges: object) -> np.ndarray:
    """L_E = Bᵀ B (E, E); invertible iff the undirected multigraph is a forest."""
    b = incidence(n, edges)
    return b.T @ b


def edge_laplacian_d(n: int, edges: object) -> np.ndarray:
    """L_E^d = Bᵀ B₊ (E, E): entry (a, b) = +1 if tail(b) = tail(a), −1 if tail(b) = head(a)."""
    b = incidence(n, edges)
    return b.T @ np.maximum(b, 0.0)


def s_matrix(n: int, edges: object) -> np.ndarray:
    """S = B Bᵀ B₊ Bᵀ = L L_dᵀ (n, n), the structural Lyapunov matrix of Theorem 1."""
    b = incidence(n, edges)
    return (b @ b.T) @ (np.maximum(b, 0.0) @ b.T)


def _sym_min_eig(m: np.ndarray) -> tuple[float, np.ndarray | None, float]:
    """(λ_min, eigenvector, tolerance) of (M + Mᵀ)/2; tolerance = PSD_TOL·max(1, max|M|)."""
    if m.size == 0:
        return 0.0, None, PSD_TOL
    sym = 0.5 * (m + m.T)
    w, v = np.linalg.eigh(sym)
    tol = PSD_TOL * max(1.0, float(np.max(np.abs(m))))
    return float(w[0]), v[:, 0], tol


# ----------------------------------------------------------------------------- forests


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        p = self.parent
        while p[a] != a:
            p[a] = p[p[a]]
            a = p[a]
        return a

    def union(self, a: int, b: int) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[rb] = ra
        return True


def find_cycle(n: int, edges: object) -> tuple[int, ...] | None:
    """Indices of edges forming one undirected cycle (parallel/antiparallel pairs are 2-cycles),
    or None if the undirected multigraph is a forest."""
    n = _check_n(n)
    e = _edges(n, edges)
    uf = _UnionFind(n)
    adj: dict[int, list[tuple[int, int]]] = {v: [] for v in range(n)}
    for k, (i, j) in enumerate(e.tolist()):
        if not uf.union(i, j):
            # Path i → j in the forest built so far, plus edge k, is the cycle.
            prev: dict[int, tuple[int, int] | None] = {i: None}
            stack = [i]
            while stack:
                v = stack.pop()
                if v == j:
                    break
                for w, ek in adj[v]:
                    if w not in prev:
                        prev[w] = (v, ek)
                        stack.append(w)
            path: list[int] = []
            v = j
            while prev[v] is not None:
                u, ek = prev[v]  # type: ignore[misc]
                path.append(ek)
                v = u
            return (*reversed(path), k)
        adj[i].append((j, k))
        adj[j].append((i, k))
    return None


def is_forest(n: int, edges: object) -> bool:
    """True iff the undirected multigraph of ``edges`` has no cycle (⇔ L_E invertible)."""
    return find_cycle(n, edges) is None


# ----------------------------------------------------------------------------- stability


@dataclass(frozen=True, eq=False)
class StabilityReport:
    """Verdict of Theorem 1 for one sensing graph.

    ``stable`` = ``forest`` and ``s_psd``. ``min_eig``: λ_min((S + Sᵀ)/2) (≈ 0 for every
    stable graph: S 1 = 0). ``edge_min_eig``/``edge_psd``: the |E|×|E| cross-check on
    (L_E^d + L_E^dᵀ)/2, computed for forests only (None otherwise); for forests it must agree
    with ``s_psd`` (``cross_check_ok``). ``failed``: None when stable, else a sentence naming
    the failed condition. Witnesses: ``witness_cycle`` (edge indices of a cycle) when not a
    forest, ``witness_vector`` (n,) the eigenvector of λ_min when S is not PSD.
    """

    n: int
    edges: np.ndarray
    stable: bool
    forest: bool
    s_psd: bool
    min_eig: float
    tol: float
    edge_psd: bool | None
    edge_min_eig: float | None
    failed: str | None
    witness_cycle: tuple[int, ...] | None = None
    witness_vector: np.ndarray | None = field(default=None, repr=False)

    @property
    def cross_check_ok(self) -> bool | None:
        """For forests: whether the n×n and |E|×|E| PSD verdicts agree; None otherwise."""
        return None if self.edge_psd is None else self.edge_psd == self.s_psd

    @property
    def witness(self) -> tuple[int, ...] | np.ndarray | None:
        """The cycle if not a forest, else the negative eigenvector if S is not PSD, else None."""
        return self.witness_cycle if self.witness_cycle is not None else self.witness_vector

    def to_dict(self) -> dict[str, object]:
        """JSON-ready summary (edges 0-based)."""
        return {
            "stable": self.stable,
            "forest": self.forest,
            "s_psd": self.s_psd,
            "min_eig": self.min_eig,
            "edge_psd": self.edge_psd,
            "edge_min_eig": self.edge_min_eig,
            "failed": self.failed,
            "witness_cycle": None if self.witness_cycle is None else list(self.witness_cycle),
            "witness_vector": None
            if self.witness_vector is None
            else [float(x) for x in self.witness_vector],
            "edges": self.edges.tolist(),
        }


def edge_psd_test(n: int, edges: object) -> tuple[bool, float]:
    """The |E|×|E| test: (λ_min((L_E^d + L_E^dᵀ)/2) ≥ −tol, λ_min). Meaningful for forests
    only, where it is equivalent to S PSD."""
    m = edge_laplacian_d(n, edges)
    lam, _, tol = _sym_min_eig(m)
    return lam >= -tol, lam


def _fmt_edges(e: np.ndarray, idx: Sequence[int]) -> str:
    return ", ".join(f"{int(e[k, 0])}>{int(e[k, 1])}" for k in idx)


def stability_report(n: int, edges: object) -> StabilityReport:
    """Stability verdict (Theorem 1) of the sensing graph ``edges`` on ``n`` agents; see
    :class:`StabilityReport`. Raises :class:`TopologyError` on malformed edges."""
    n = _check_n(n)
    e = _edges(n, edges)
    s = s_matrix(n, e)
    lam, vec, tol = _sym_min_eig(s)
    s_psd = lam >= -tol
    cycle = find_cycle(n, e)
    forest = cycle is None
    edge_psd: bool | None = None
    edge_lam: float | None = None
    if forest:
        edge_psd, edge_lam = edge_psd_test(n, e)
    failed: str | None = None
    if not forest:
        assert cycle is not None
        kind = "antiparallel/parallel pair" if len(cycle) == 2 else "cycle"
        failed = (
            f"not a forest: edges {_fmt_edges(e, cycle)} (0-based i>j) form an undirected "
            f"{kind}, so L_E is singular"
        )
    elif not s_psd:
        failed = (
            f"S is not PSD: λ_min((S+Sᵀ)/2) = {lam:.6g} < −{tol:.1e} "
            f"(|E|×|E| test λ_min = {edge_lam:.6g})"
        )
    e_ro = e.copy()
    e_ro.setflags(write=False)
    return StabilityReport(
        n=n,
        edges=e_ro,
        stable=forest and s_psd,
        forest=forest,
        s_psd=s_psd,
        min_eig=lam,
        tol=tol,
        edge_psd=edge_psd,
        edge_min_eig=edge_lam,
        failed=failed,
        witness_cycle=cycle,
        witness_vector=None if s_psd or vec is None else vec,
    )


# ----------------------------------------------------------------------------- enumeration

Edge = tuple[int, int]


def _check_enum_n(n: int) -> int:
    n = _check_n(n)
    if n > ENUM_MAX_N:
        raise TopologyError(f"n = {n} is too large for exhaustive enumeration (max {ENUM_MAX_N})")
    return n


def labelled_trees(n: int) -> Iterator[tuple[Edge, ...]]:
    """All n^(n−2) labelled trees on 0..n−1 (undirected edges (a, b), a < b), via Prüfer codes."""
    n = _check_enum_n(n)
    if n == 1:
        yield ()
        return
    if n == 2:
        yield ((0, 1),)
        return
    for code in itertools.product(range(n), repeat=n - 2):
        degree = [1] * n
        for v in code:
            degree[v] += 1
        out: list[Edge] = []
        for v in code:
            leaf = min(u for u in range(n) if degree[u] == 1)
            out.append((min(leaf, v), max(leaf, v)))
            degree[leaf] -= 1
            degree[v] -= 1
        a, b = (u for u in range(n) if degree[u] == 1)
        out.append((a, b))
        yield tuple(sorted(out))


def labelled_forests(n: int) -> Iterator[tuple[Edge, ...]]:
    """All labelled forests on 0..n−1 (1, 2, 7, 38, 291, 2932, … for n = 1, 2, …), as sorted
    tuples of undirected edges (a, b), a < b; the empty forest included."""
    n = _check_enum_n(n)
    pairs = list(itertools.combinations(range(n), 2))

    def rec(k: int, comp: list[int], chosen: list[Edge]) -> Iterator[tuple[Edge, ...]]:
        if k == len(pairs):
            yield tuple(chosen)
            return
        yield from rec(k + 1, comp, chosen)
        a, b = pairs[k]
        ca, cb = comp[a], comp[b]
        if ca != cb:
            merged = [ca if c == cb else c for c in comp]
            chosen.append((a, b))
            yield from rec(k + 1, merged, chosen)
            chosen.pop()

    yield from rec(0, list(range(n)), [])


def orientations(edges: Sequence[Edge]) -> Iterator[tuple[Edge, ...]]:
    """The 2^E orientations of undirected ``edges`` (each (a, b) as a>b-sensing or b>a)."""
    for flips in itertools.product((False, True), repeat=len(edges)):
        yield tuple((b, a) if f else (a, b) for (a, b), f in zip(edges, flips, strict=True))


@dataclass(frozen=True, eq=False)
class OrientedVerdict:
    """One oriented tree/forest on n agents with its stability report."""

    edges: tuple[Edge, ...]
    report: StabilityReport


def enumerate_oriented(n: int, *, kind: str = "trees") -> Iterator[OrientedVerdict]:
    """Every orientation of every labelled tree (``kind="trees"``: n^(n−2)·2^(n−1) graphs) or
    forest (``kind="forests"``) on n ≤ 7 agents, each with its :func:`stability_report`."""
    if kind == "trees":
        base = labelled_trees(n)
    elif kind == "forests":
        base = labelled_forests(n)
    else:
        raise TopologyError(f"kind must be 'trees' or 'forests', got {kind!r}")
    for und in base:
        for ori in orientations(und):
            yield OrientedVerdict(ori, stability_report(n, np.array(ori, dtype=int).reshape(-1, 2)))


# ----------------------------------------------------------------------------- candidates


@dataclass(frozen=True, eq=False)
class Candidates:
    """Candidate sensing edges at one instant.

    ``edges`` (C, 2) int 0-based (i senses j) with x_j ∈ s̃ of some sector of i;
    ``sector`` (C,) int: the sector :func:`swarm.fov.assign_sectors` would assign (nearest
    axis among those containing x_j); ``margins_m`` (C, 4) the four margins in that sector;
    ``margin_m`` (C,) their minimum (m, ≥ 0). Sorted by decreasing ``margin_m``.
    """

    edges: np.ndarray
    sector: np.ndarray
    margins_m: np.ndarray
    margin_m: np.ndarray


def candidate_edges(
    pos_m: object,
    yaw_rad: object,
    sectors: Sequence[Sequence[SectorGeom]],
    *,
    no_out: Collection[int] = (),
) -> Candidates:
    """All pairs (i, j), i ≠ j, with x_j ∈ s̃ of one of i's sectors; see :class:`Candidates`.

    ``pos_m`` (n, 2) m world (ENU); ``yaw_rad`` (n,); ``sectors[i]`` agent i's sectors
    (world orientation yaw_i + mount). Agents in ``no_out`` (e.g. the leader) sense nobody:
    they get no out-edges. Cost O(n²) distances, then the sectors of pairs within reach.
    """
    # fov validates shapes once (3-D refusal, finiteness, yaw and sector counts).
    fov.sector_table(pos_m, yaw_rad, sectors, np.zeros((0, 2), dtype=int))
    n = len(sectors)
    banned = _agent_set(no_out, n, "no_out")
    pos = np.asarray(pos_m, dtype=float)
    # s̃ lies inside the disk of radius ρ_1 about the apex: drop farther pairs before the
    # per-sector evaluation (most pairs in a large swarm).
    reach = np.array(
        [max((float(sg.vp.radii_m[0]) for sg in secs), default=-1.0) for secs in sectors]
    )
    if banned:
        reach[list(banned)] = -1.0
    diff = pos[None, :, :] - pos[:, None, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    ii, jj = np.nonzero(dist <= reach[:, None])
    keep = ii != jj
    pairs = np.stack([ii[keep], jj[keep]], axis=-1)
    table = fov.sector_table(pos_m, yaw_rad, sectors, pairs)
    k = table.choice()
    ok = k >= 0
    e = table.pairs[ok]
    sec = k[ok]
    mm = table.chosen_margins_m()[ok]
    mmin = mm.min(axis=1) if mm.size else np.zeros(0)
    # Stable sort by decreasing margin, ties by (i, j): deterministic selection.
    order = np.lexsort((e[:, 1], e[:, 0], -mmin)) if e.size else np.zeros(0, dtype=int)
    return Candidates(
        edges=e[order].reshape(-1, 2).astype(int),
        sector=sec[order].astype(int),
        margins_m=mm[order].reshape(-1, 4),
        margin_m=mmin[order],
    )


def _agent_set(agents: Collection[int] | None, n: int, name: str) -> frozenset[int]:
    if agents is None:
        return frozenset()
    out = set()
    for a in agents:
        if isinstance(a, bool) or not isinstance(a, int | np.integer) or not 0 <= int(a) < n:
            raise TopologyError(f"{name} must hold 0-based agent indices in 0..{n - 1}, got {a!r}")
        out.add(int(a))
    return frozenset(out)


# ----------------------------------------------------------------------------- selection


@dataclass(frozen=True, eq=False)
class TopologySelection:
    """A selected stable sensing forest.

    ``edges`` (k, 2) int 0-based (i senses j), ``sector`` (k,) the assigned sector per edge,
    ``margin_m`` (k,) each edge's smallest margin (m), ``min_margin_m`` their minimum (inf
    with no edges). ``components``: the trees as sorted tuples of agents. ``connected``: one
    tree (or, with roots, exactly one root per tree) spanning all agents. ``exact``: found by
    exhaustive search (optimal) rather than the greedy. ``report``: its stability report.
    """

    edges: np.ndarray
    sector: np.ndarray
    margin_m: np.ndarray
    min_margin_m: float
    components: tuple[tuple[int, ...], ...]
    connected: bool
    exact: bool
    report: StabilityReport


def _forest_psd(tails: Sequence[int], heads: Sequence[int]) -> bool:
    """PSD test of (L_E^d + L_E^dᵀ)/2 for one tree given as edge tails/heads (any labels)."""
    t = np.asarray(tails)
    h = np.asarray(heads)
    m = (t[None, :] == t[:, None]).astype(float) - (t[None, :] == h[:, None])
    sym = 0.5 * (m + m.T)
    tol = PSD_TOL * max(1.0, float(np.max(np.abs(m))))
    if sym.shape[0] <= 16:
        return bool(np.linalg.eigvalsh(sym)[0] >= -tol)
    try:
        np.linalg.cholesky(sym + tol * np.eye(sym.shape[0]))
    except np.linalg.LinAlgError:
        return False
    return True


class _Forest:
    """Incremental oriented forest with per-tree edge lists; roots are pre-merged in ``uf``."""

    def __init__(self, n: int, roots: frozenset[int]) -> None:
        self.uf = _UnionFind(n)  # contracted (roots merged): spanning-ness and root rule
        self.tree = _UnionFind(n)  # real trees: stability is block-diagonal per tree
        self.tree_edges: dict[int, list[int]] = {v: [] for v in range(n)}
        rs = sorted(roots)
        for r in rs[1:]:
            self.uf.union(rs[0], r)

    def add_unchecked(self, k: int, i: int, j: int) -> None:
        ti, tj = self.tree.find(i), self.tree.find(j)
        merged = [*self.tree_edges[ti], *self.tree_edges[tj], k]
        self.uf.union(i, j)
        self.tree.union(ti, tj)
        root = self.tree.find(ti)
        self.tree_edges[root] = merged
        self.tree_edges[tj if root == ti else ti] = []

    def try_add(self, k: int, i: int, j: int, edges: np.ndarray) -> bool:
        if self.uf.find(i) == self.uf.find(j):
            return False
        ti, tj = self.tree.find(i), self.tree.find(j)
        merged = [*self.tree_edges[ti], *self.tree_edges[tj], k]
        if not _forest_psd(edges[merged, 0], edges[merged, 1]):
            return False
        self.add_unchecked(k, i, j)
        return True


def _components(n: int, edges: np.ndarray) -> tuple[tuple[int, ...], ...]:
    uf = _UnionFind(n)
    for i, j in edges.tolist():
        uf.union(i, j)
    groups: dict[int, list[int]] = {}
    for v in range(n):
        groups.setdefault(uf.find(v), []).append(v)
    return tuple(sorted(tuple(g) for g in groups.values()))


_FIRST_PASS_RULES = ("none", "pure", "out1", "in1")


def _kruskal(cand: Candidates, n: int, roots: frozenset[int], *, first_pass: str) -> list[int]:
    """Kruskal on decreasing margin (the maximin spanning forest), skipping an edge that would
    close a cycle, join two roots' trees, or make its tree fail the PSD test. Stability is
    hereditary (a sub-forest of a stable forest is stable: principal submatrix), so every
    accepted prefix stays stable.

    ``first_pass`` (trading bottleneck for connectivity): a first Kruskal pass that accepts
    only edges keeping a structural rule, then a second pass with the checked rule. Rules:
    ``"pure"`` every agent senses or is sensed, never both (stable without a check: Q = Σ O_v²),
    ``"out1"`` every agent senses at most one other, ``"in1"`` is sensed by at most one.
    """
    forest = _Forest(n, roots)
    chosen: list[int] = []
    target = n - max(1, len(roots))
    edges = cand.edges.tolist()
    if first_pass != "none":
        out_deg = [0] * n
        in_deg = [0] * n
        for k, (i, j) in enumerate(edges):
            if first_pass == "pure" and (in_deg[i] or out_deg[j]):
                continue
            if first_pass == "out1" and out_deg[i]:
                continue
            if first_pass == "in1" and in_deg[j]:
                continue
            ok = (
                forest.uf.find(i) != forest.uf.find(j)
                if first_pass == "pure"
                else forest.try_add(k, i, j, cand.edges)
            )
            if not ok:
                continue
            if first_pass == "pure":
                forest.add_unchecked(k, i, j)
            out_deg[i] += 1
            in_deg[j] += 1
            chosen.append(k)
    taken = set(chosen)
    for k, (i, j) in enumerate(edges):
        if len(chosen) == target:
            break
        if k not in taken and forest.try_add(k, i, j, cand.edges):
            chosen.append(k)
    return chosen


def _greedy(cand: Candidates, n: int, roots: frozenset[int]) -> list[int]:
    """Best (more edges, then larger bottleneck) of plain Kruskal and the first-pass variants;
    plain Kruskal alone when it spans (its bottleneck is then the unconstrained optimum)."""
    best: list[int] = []
    best_key = (-1, -math.inf)
    target = n - max(1, len(roots))
    for rule in _FIRST_PASS_RULES:
        chosen = _kruskal(cand, n, roots, first_pass=rule)
        key = (len(chosen), float(cand.margin_m[chosen].min()) if chosen else math.inf)
        if key > best_key:
            best, best_key = chosen, key
        if rule == "none" and len(chosen) == target:
            break
    return best


def _exact(cand: Candidates, n: int, roots: frozenset[int]) -> list[int]:
    """Exhaustive branch and bound: among stable oriented forests of candidate edges (no two
    roots in one tree), maximise the edge count (= connectivity), then the smallest margin."""
    edges = cand.edges
    margin = cand.margin_m
    c = edges.shape[0]
    best: list[object] = [-1, -math.inf, []]
    target = n - max(1, len(roots))

    def reachable_merges(start: int, parent: list[int]) -> int:
        uf = _UnionFind(n)
        uf.parent = parent.copy()
        return sum(1 for i, j in edges[start:].tolist() if uf.union(i, j))

    def rec(start: int, chosen: list[int], parent: list[int], tree_parent: list[int]) -> None:
        k_now = len(chosen)
        bottleneck = margin[chosen[-1]] if chosen else math.inf
        if k_now > best[0] or (k_now == best[0] and bottleneck > best[1]):  # type: ignore[operator]
            best[0], best[1], best[2] = k_now, bottleneck, list(chosen)
        if k_now == target or start >= c:
            return
        bound = k_now + reachable_merges(start, parent)
        if bound < best[0] or (bound == best[0] and bottleneck <= best[1]):  # type: ignore[operator]
            return
        for k in range(start, c):
            if bound == best[0] and margin[k] <= best[1]:  # type: ignore[operator]
                break  # sorted by decreasing margin: nothing further can beat the incumbent
            i, j = int(edges[k, 0]), int(edges[k, 1])
            uf = _UnionFind(n)
            uf.parent = parent.copy()
            if uf.find(i) == uf.find(j):
                continue
            tf = _UnionFind(n)
            tf.parent = tree_parent.copy()
            ti, tj = tf.find(i), tf.find(j)
            members = [q for q in chosen if tf.find(int(edges[q, 0])) in (ti, tj)] + [k]
            if not _forest_psd(edges[members, 0], edges[members, 1]):
                continue
            uf.union(i, j)
            tf.union(i, j)
            rec(k + 1, [*chosen, k], uf.parent, tf.parent)

    base = _UnionFind(n)
    rs = sorted(roots)
    for r in rs[1:]:
        base.union(rs[0], r)
    rec(0, [], base.parent, list(range(n)))
    return best[2]  # type: ignore[return-value]


def select_topology(
    pos_m: object,
    yaw_rad: object,
    sectors: Sequence[Sequence[SectorGeom]],
    *,
    roots: Collection[int] | None = None,
    no_out: Collection[int] | None = None,
    require_connected: bool = True,
    method: str = "auto",
    exact_max_n: int = 7,
) -> TopologySelection:
    """Choose a stable sensing forest among the candidate edges (MATH.md §4, "future work").

    Objective, lexicographic: (1) as connected as possible — one tree spanning all agents,
    or with ``roots`` one tree per root with every agent in some root's tree (no tree holds
    two roots); (2) the largest smallest margin ``min(margin_m)`` over the chosen edges;
    subject to stability (forest and S PSD) and to ``no_out`` agents (e.g. the leader)
    sensing nobody. Inputs as for :func:`candidate_edges`; agent indices 0-based.

    ``method``: ``"exact"`` (exhaustive branch and bound, optimal), ``"greedy"`` (Kruskal on
    decreasing margin with a PSD check per merge: optimal bottleneck when the check never
    bites, O(C log C + Σ tree³) otherwise), ``"auto"`` = exact for n ≤ ``exact_max_n``.

    Raises :class:`NoStableTopology` (a ``ValueError``) when ``require_connected`` and no
    connected stable forest was found, with the reason and the best partial forest
    (``.best``); with ``require_connected=False`` returns that forest (``connected=False``).
    """
    if method not in ("auto", "exact", "greedy"):
        raise TopologyError(f"method must be 'auto', 'exact' or 'greedy', got {method!r}")
    no_out_set: Collection[int] = () if no_out is None else no_out
    cand = candidate_edges(pos_m, yaw_rad, sectors, no_out=no_out_set)
    n = len(sectors)
    root_set = _agent_set(roots, n, "roots")
    if roots is not None and not root_set:
        raise TopologyError("roots, when given, must name at least one agent")
    exact = method == "exact" or (method == "auto" and n <= exact_max_n)
    chosen = _exact(cand, n, root_set) if exact else _greedy(cand, n, root_set)
    chosen = sorted(chosen, key=lambda k: (-cand.margin_m[k], k))
    e = cand.edges[chosen].reshape(-1, 2)
    report = stability_report(n, e)
    if not report.stable:  # the per-tree checks above guarantee this; keep the contract loud
        raise AssertionError(f"internal error: selected forest is not stable: {report.failed}")
    comps = _components(n, e)
    want = max(1, len(root_set))
    connected = len(comps) == want and (
        not root_set or all(len(root_set.intersection(c)) == 1 for c in comps)
    )
    margins = cand.margin_m[chosen]
    sel = TopologySelection(
        edges=e,
        sector=cand.sector[chosen],
        margin_m=margins,
        min_margin_m=float(margins.min()) if margins.size else math.inf,
        components=comps,
        connected=connected or n == 0,
        exact=exact,
        report=report,
    )
    if require_connected and not sel.connected:
        raise NoStableTopology(_why_not(n, cand, root_set, sel), best=sel)
    return sel


def _why_not(n: int, cand: Candidates, roots: frozenset[int], sel: TopologySelection) -> str:
    """A sentence explaining why no connected stable forest was returned."""
    full = _components(n, cand.edges)
    want = max(1, len(roots))
    head = f"no stable spanning forest: best found has {len(sel.components)} trees"
    if roots:
        head += f" (want {want}, one per root {sorted(roots)})"
    rootless = [c for c in full if roots and not roots.intersection(c)]
    if rootless:
        return f"{head}; agents {list(rootless[0])} have no candidate edge linking them to a root"
    if not roots and len(full) > 1:
        isolated = [c for c in full if len(c) == 1]
        groups = "; ".join(str(list(c)) for c in full)
        extra = f" (isolated: {[c[0] for c in isolated]})" if isolated else ""
        return (
            f"{head}; the candidate edges themselves split the swarm into {len(full)} groups "
            f"{groups}{extra}: nobody sees across (x_j in no s̃ of i)"
        )
    how = "exhaustive search" if sel.exact else "greedy search (try method='exact' for small n)"
    return (
        f"{head}; the candidate edges connect the swarm, but {how} found no orientation/subset "
        f"whose S is PSD with every agent attached"
    )
