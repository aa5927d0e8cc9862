"""A surface mesh from triangulated points and their lines of sight: Delaunay tetrahedralisation + visibility.

The equivalent of COLMAP's `delaunay_mesher` (Labatut et al. 2009, "Robust and efficient surface reconstruction
from range data"; COLMAP's needs CGAL, which neither the pycolmap wheels nor Debian's colmap ship):

1. `scipy.spatial.Delaunay` tetrahedralises the points (Qhull). Beyond every convex-hull facet lies one *infinite
   cell* (the outside, split per hull facet as in CGAL), so a surface seen from inside the hull, such as the road
   under a car driving through the point cloud, can lie on the hull.
2. Every observation is a line of sight from the observing camera's centre to the point. It is walked through the
   tetrahedra from the point towards the camera (`walk_segments`, vectorised over all lines of sight: barycentric
   exit face, then the neighbour across it), from the tetrahedron around the point that the line enters, until the
   tetrahedron containing the camera or an infinite cell.
3. Labelling, free (outside, seen through) or occupied (inside):
   - `graphcut` (default, Labatut's energy): an s-t graph with one node per tetrahedron and infinite cell. Per line
     of sight the cell at the camera end is tied to the source (free) with weight 1, the cell just behind the point
     to the sink (occupied) with weight 1, and every facet it crosses costs 1 if the surface is put there facing the
     camera. A surface-quality term `quality_weight * (1 - min(cos phi, cos psi))` on every facet (phi, psi: the
     angles between the facet and the circumspheres of its two tetrahedra; only one for a hull facet) makes cutting
     through well-shaped tetrahedra expensive. Solved exactly with `scipy.sparse.csgraph.maximum_flow` (Dinic;
     capacities scaled to integers); the free side is what the source still reaches in the residual graph.
   - `carving`: a tetrahedron is free when at least `min_support` lines of sight cross it, an infinite cell when
     a line of sight crosses it or none ends behind a point in it; the rest is occupied.
4. The mesh is the set of facets between a free and an occupied cell; optionally triangles with an edge longer than
   `max_triangle_edge_m` are dropped.

Differences from COLMAP's mesher: no soft distance weighting of the facets near the point (`distance_sigma_factor`)
and no per-ray confidence or point filtering by view count; the vertices are the points themselves
(interpolating mesh).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

CAPACITY_SCALE = 1000  # maximum_flow wants integer capacities: weights are scaled by this and rounded
HULL_TIE = 1.0 / CAPACITY_SCALE  # least weight between a hull tetrahedron and its infinite cell


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (F, 3) int64
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class Cells:
    """The Delaunay tetrahedra plus one infinite cell per hull facet: cell ids `0..n-1` are tetrahedra,
    `n..n+h-1` infinite cells; `neighbors` (n, 4) names the cell across each face (never -1)."""

    tri: Any
    n: int
    hull_cell: np.ndarray  # (h,) tetrahedron of each hull facet
    hull_face: np.ndarray  # (h,) its face index (the opposite vertex)
    neighbors: np.ndarray
    Tinv: np.ndarray
    r: np.ndarray

    @property
    def total(self) -> int:
        return self.n + len(self.hull_cell)


def make_cells(tri: Any) -> Cells:
    n = len(tri.simplices)
    hull_cell, hull_face = np.nonzero(tri.neighbors < 0)
    neighbors = tri.neighbors.astype(np.int64).copy()
    neighbors[hull_cell, hull_face] = n + np.arange(len(hull_cell))
    Tinv, r = barycentric_transforms(tri)
    return Cells(tri, n, hull_cell, hull_face, neighbors, Tinv, r)


def barycentric_transforms(tri: Any) -> tuple[np.ndarray, np.ndarray]:
    """(Tinv (S, 3, 3), r (S, 3)) with barycentric coordinates c = Tinv (x - r), lambda_3 = 1 - sum(c): the same
    as `Delaunay.transform`, which scipy computes one simplex at a time (seconds for 30k tetrahedra)."""
    v = tri.points[tri.simplices]
    A = np.swapaxes(v[:, :3] - v[:, 3:], 1, 2)  # columns v_i - v_3
    det = np.linalg.det(A)
    scale = np.abs(A).max(axis=(1, 2)) ** 3
    ok = np.abs(det) > 1e-12 * np.maximum(scale, 1e-300)
    Tinv = np.empty(A.shape)
    Tinv[ok] = np.linalg.inv(A[ok])
    if (~ok).any():  # flat slivers: pinv keeps the walk finite through them
        Tinv[~ok] = np.linalg.pinv(A[~ok])
    return Tinv, v[:, 3].copy()


def _ragged(keys: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`order, starts, counts` grouping the positions of `keys` (values in 0..size-1) by value."""
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.searchsorted(sorted_keys, np.arange(size), side="left")
    counts = np.searchsorted(sorted_keys, np.arange(size), side="right") - starts
    return order, starts, counts


def _expand(starts: np.ndarray, counts: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query row, every position of its group: (query index, position into `order`)."""
    c = counts[rows]
    query = np.repeat(np.arange(len(rows)), c)
    offset = np.arange(len(query)) - np.repeat(np.cumsum(c) - c, c)
    return query, starts[rows][query] + offset


def _best_per_query(query: np.ndarray, score: np.ndarray, values: np.ndarray, n: int, threshold: float) -> np.ndarray:
    out = np.full(n, -1, np.int64)
    if len(query) == 0:
        return out
    pick = np.lexsort((-score, query))  # per query, the best candidate first
    first = pick[np.r_[True, query[pick][1:] != query[pick][:-1]]]
    good = score[first] > threshold
    out[query[first][good]] = values[first][good]
    return out


def _vertex_ids(tri: Any, vertex: np.ndarray) -> np.ndarray:
    """Points Qhull left out as (near-)duplicates (`tri.coplanar`) stand for their nearest vertex."""
    vertex = np.asarray(vertex, dtype=np.int64)
    if len(tri.coplanar):
        remap = np.arange(len(tri.points))
        remap[tri.coplanar[:, 0]] = tri.coplanar[:, 2]
        vertex = remap[vertex]
    return vertex


def locate_near_vertices(cells: Cells, vertex: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The tetrahedron incident to `vertex[k]` containing `x[k]`, a point very near that vertex; else -1."""
    tri = cells.tri
    vertex = _vertex_ids(tri, vertex)
    order, starts, counts = _ragged(tri.simplices.ravel(), len(tri.points))
    query, pos = _expand(starts, counts, vertex)
    cand = order[pos] // 4
    b = np.einsum("nij,nj->ni", cells.Tinv[cand], x[query] - cells.r[cand])
    score = np.minimum(b.min(axis=1), 1.0 - b.sum(axis=1))
    score = np.where(np.isfinite(score), score, -np.inf)
    return _best_per_query(query, score, cand, len(vertex), -1e-9)


def locate_outside(cells: Cells, vertex: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                 np.ndarray]:
    """Where a line leaving hull vertex `vertex[k]` along `direction[k]` goes outside: the infinite cells behind
    the hull facets around that vertex that face the direction, as (query k, infinite cell, weight) rows; a query's
    weights, proportional to cos(outward normal, direction), sum to 1. (CGAL's infinite cells have no geometric
    extent to pick one from; spreading the vote over the facets the line looks through keeps every facet of a
    well-observed hull labelled.)"""
    tri = cells.tri
    vertex = _vertex_ids(tri, vertex)
    h = len(cells.hull_cell)
    empty = np.zeros(0, np.int64)
    if h == 0 or len(vertex) == 0:
        return empty, empty, np.zeros(0)
    idx = tri.simplices[cells.hull_cell]
    keep = np.ones_like(idx, bool)
    keep[np.arange(h), cells.hull_face] = False
    facet = idx[keep].reshape(h, 3)
    p = tri.points
    normal = np.cross(p[facet[:, 1]] - p[facet[:, 0]], p[facet[:, 2]] - p[facet[:, 0]])
    opposite = p[idx[np.arange(h), cells.hull_face]]
    normal *= np.where(((opposite - p[facet[:, 0]]) * normal).sum(axis=1) > 0, -1.0, 1.0)[:, None]  # outward
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    order, starts, counts = _ragged(facet.ravel(), len(p))
    query, pos = _expand(starts, counts, vertex)
    hull = order[pos] // 3
    cos = (normal[hull] * direction[query]).sum(axis=1)
    facing = cos > 1e-9
    query, hull, cos = query[facing], hull[facing], cos[facing]
    total = np.bincount(query, weights=cos, minlength=len(vertex))
    return query, cells.n + hull, cos / total[query]


@dataclass
class Walk:
    """The cells each segment crossed: `visit_ray`/`visit_cell` pairs (tetrahedra), and each crossed facet as
    (`step_ray`, `step_from`, `step_to`) walking from the segment start towards its end."""

    visit_ray: np.ndarray
    visit_cell: np.ndarray
    step_ray: np.ndarray
    step_from: np.ndarray
    step_to: np.ndarray
    end_cell: np.ndarray  # (R,) cell at the segment end: a tetrahedron, or the infinite cell it left through; -1
    unfinished: int  # segments stopped by max_steps


def walk_segments(cells: Cells, start: np.ndarray, end: np.ndarray, start_cell: np.ndarray,
                  max_steps: int = 4000) -> Walk:
    """Walk every segment start->end through the tetrahedra from `start_cell` (-1: skip), all segments at once."""
    start = np.asarray(start, dtype=np.float64)
    d = np.asarray(end, dtype=np.float64) - start
    length = np.linalg.norm(d, axis=1)
    d = d / np.maximum(length, 1e-12)[:, None]
    n = len(start)
    cell = np.asarray(start_cell, dtype=np.int64).copy()
    end_cell = np.full(n, -1, np.int64)
    t = np.zeros(n)
    active = np.flatnonzero(cell >= 0)
    Tinv, r, neighbors = cells.Tinv, cells.r, cells.neighbors
    visits_r, visits_c, steps_r, steps_f, steps_t = [], [], [], [], []
    for _ in range(int(max_steps)):
        if len(active) == 0:
            break
        c = cell[active]
        visits_r.append(active)
        visits_c.append(c)
        M = Tinv[c]
        b = np.einsum("nij,nj->ni", M, start[active] - r[c])
        db = np.einsum("nij,nj->ni", M, d[active])
        lam = np.concatenate([b, 1.0 - b.sum(axis=1, keepdims=True)], axis=1)
        dlam = np.concatenate([db, -db.sum(axis=1, keepdims=True)], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ti = np.where(dlam < -1e-15, -lam / dlam, np.inf)
        ti = np.where(np.isnan(ti), np.inf, ti)
        k = np.argmin(ti, axis=1)
        tk = ti[np.arange(len(active)), k]
        done = tk >= length[active]
        nb = neighbors[c, k]
        end_cell[active[done]] = c[done]
        cross = ~done
        steps_r.append(active[cross])
        steps_f.append(c[cross])
        steps_t.append(nb[cross])
        leave = cross & (nb >= cells.n)
        end_cell[active[leave]] = nb[leave]
        go = cross & ~leave
        moving = active[go]
        cell[moving] = nb[go]
        t[moving] = np.maximum(tk[go], t[moving])
        active = moving
    unfinished = len(active)
    if unfinished:
        end_cell[active] = cell[active]

    def cat(parts):
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    return Walk(cat(visits_r), cat(visits_c), cat(steps_r), cat(steps_f), cat(steps_t), end_cell, unfinished)


def _circumspheres(tri: Any, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = tri.points[tri.simplices[c]]  # (n, 4, 3)
    a = v[:, 1:] - v[:, :1]
    rhs = 0.5 * (a ** 2).sum(axis=2)  # |x|^2 = |x - (v_i - v_0)|^2 for x = centre - v_0
    x = (np.linalg.pinv(a) @ rhs[..., None])[..., 0]  # pinv: flat slivers do not raise
    return v[:, 0] + x, np.linalg.norm(x, axis=1)


def facet_quality(cells: Cells) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cell a, cell b, weight) of every facet once: Labatut's 1 - min(cos phi, cos psi), phi and psi the angles
    between the facet and the circumspheres of its tetrahedra (one for a hull facet)."""
    tri = cells.tri
    a, face = np.nonzero(np.ones((cells.n, 4), bool))
    b = cells.neighbors[a, face]
    once = (a < b)  # internal facets once, hull facets (b >= n) always
    a, face, b = a[once], face[once], b[once]
    idx = tri.simplices[a]
    keep = np.ones_like(idx, bool)
    keep[np.arange(len(a)), face] = False
    v = tri.points[idx[keep].reshape(-1, 3)].reshape(-1, 3, 3)
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    centre, radius = _circumspheres(tri, a)
    cos_a = np.clip(np.abs(((centre - v[:, 0]) * normal).sum(axis=1)) / np.maximum(radius, 1e-300), 0.0, 1.0)
    cos_b = np.zeros(len(a))
    internal = b < cells.n
    centre, radius = _circumspheres(tri, b[internal])
    cos_b[internal] = np.clip(np.abs(((centre - v[internal, 0]) * normal[internal]).sum(axis=1))
                              / np.maximum(radius, 1e-300), 0.0, 1.0)
    cos_b[~internal] = cos_a[~internal]
    return a, b, 1.0 - np.minimum(cos_a, cos_b)


Links = tuple[np.ndarray, np.ndarray, np.ndarray]  # (line of sight, cell, weight) rows


def graph_cut(cells: Cells, walk: Walk, free_links: Links, occupied_links: Links,
              quality_weight: float) -> tuple[np.ndarray, dict]:
    """Free (True) / occupied labels of all cells (tetrahedra, then infinite cells) from the s-t min cut.

    `free_links`: extra camera-side cells (lines of sight starting outside the hull); `occupied_links`: the cells
    behind the points."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    N = cells.total
    S, T = N, N + 1
    # crossed facets: the surface may not lie there facing the camera (camera side free, point side occupied)
    rows, cols, caps = [walk.step_to], [walk.step_from], [np.ones(len(walk.step_to))]
    ends = walk.end_cell[walk.end_cell >= 0]  # the camera end is free ...
    rows += [np.full(len(ends), S), np.full(len(free_links[1]), S)]
    cols += [ends, free_links[1]]
    caps += [np.ones(len(ends)), free_links[2]]
    rows.append(occupied_links[1])  # ... the cell behind the point occupied
    cols.append(np.full(len(occupied_links[1]), T))
    caps.append(occupied_links[2])
    a, b, beta = facet_quality(cells)
    w = max(float(quality_weight), 0.0) * beta
    w = np.where(b >= cells.n, np.maximum(w, HULL_TIE), w)  # an unobserved infinite cell follows its tetrahedron
    rows += [a, b]
    cols += [b, a]
    caps += [w, w]
    r = np.concatenate(rows).astype(np.int64)
    c = np.concatenate(cols).astype(np.int64)
    cap = np.rint(np.concatenate(caps) * CAPACITY_SCALE)
    keep = (cap > 0) & (r != c)
    graph = coo_matrix((cap[keep], (r[keep], c[keep])), shape=(N + 2, N + 2)).tocsr()  # duplicates summed
    graph.data = np.minimum(graph.data, np.iinfo(np.int32).max).astype(np.int32)
    graph.sort_indices()
    result = maximum_flow(graph, S, T, method="dinic")
    residual = (graph.astype(np.int64) - result.flow.astype(np.int64)).tocsr()
    residual.data[residual.data < 0] = 0
    residual.eliminate_zeros()
    reachable = breadth_first_order(residual, S, directed=True, return_predecessors=False)
    free = np.zeros(N + 2, bool)
    free[reachable] = True
    return free[:N], {"flow": float(result.flow_value) / CAPACITY_SCALE}


def carve(cells: Cells, walk: Walk, free_links: Links, occupied_links: Links, min_support: int) -> np.ndarray:
    """Tetrahedra crossed by at least `min_support` lines of sight are free; an infinite cell is free when a line
    of sight passes through it or none ends behind a point in it."""
    support = np.bincount(walk.visit_cell, minlength=cells.total)
    seen = np.bincount(walk.step_to[walk.step_to >= cells.n], minlength=cells.total)
    seen += np.bincount(free_links[1], minlength=cells.total)
    behind = np.bincount(occupied_links[1], minlength=cells.total)
    free = support >= max(int(min_support), 1)
    infinite = np.arange(cells.total) >= cells.n
    free[infinite] = (seen[infinite] > 0) | (behind[infinite] == 0)
    return free


def build_mesh(points: np.ndarray, obs_point: np.ndarray, obs_centre: np.ndarray, labelling: str = "graphcut",
               min_support: int = 1, quality_weight: float = 1.0, max_triangle_edge_m: float = 0.0,
               max_walk_steps: int = 4000) -> Mesh:
    """The free/occupied interface of the Delaunay tetrahedralisation of `points` (N, 3), labelled with the lines
    of sight from `obs_centre` (M, 3) to `points[obs_point]` (M,)."""
    from scipy.spatial import Delaunay, QhullError

    t0 = time.perf_counter()
    points = np.asarray(points, dtype=np.float64)
    obs_point = np.asarray(obs_point, dtype=np.int64)
    if len(points) < 5:
        raise ValueError(f"{len(points)} points cannot be tetrahedralised (need 5)")
    try:
        tri = Delaunay(points)
    except QhullError as e:
        raise ValueError(f"Delaunay tetrahedralisation failed: {str(e).strip().splitlines()[0]}") from None
    cells = make_cells(tri)
    t1 = time.perf_counter()
    p = points[obs_point]
    seg = np.asarray(obs_centre, dtype=np.float64) - p
    dist = np.linalg.norm(seg, axis=1)
    direction = seg / np.maximum(dist, 1e-12)[:, None]
    eps = np.minimum(1e-4 * dist, 1e-3)[:, None]  # off the vertex, towards the camera / behind the point
    start_cell = locate_near_vertices(cells, obs_point, p + eps * direction)
    behind_cell = locate_near_vertices(cells, obs_point, p - eps * direction)
    rays = np.arange(len(p))
    # a hull point seen from outside the hull: the line of sight starts in infinite cells (the camera side) ...
    q, out_cells, out_w = locate_outside(cells, obs_point[start_cell < 0], direction[start_cell < 0])
    free_links = (rays[start_cell < 0][q], out_cells, out_w)
    # ... a hull point seen from inside: the cells behind it are infinite cells. A line that arrives from outside
    # and leaves outside only grazes the hull at the point: it says nothing about what is behind.
    seen_from_inside = (behind_cell < 0) & (start_cell >= 0)
    q, in_cells, in_w = locate_outside(cells, obs_point[seen_from_inside], -direction[seen_from_inside])
    inner = behind_cell >= 0
    occupied_links = (np.r_[rays[inner], rays[seen_from_inside][q]], np.r_[behind_cell[inner], in_cells],
                      np.r_[np.ones(int(inner.sum())), in_w])
    walk = walk_segments(cells, p + eps * direction, obs_centre, start_cell, max_walk_steps)
    t2 = time.perf_counter()
    info: dict[str, Any] = {"labelling": labelling, "points": int(len(points)), "tetrahedra": int(cells.n),
                            "hull_facets": int(len(cells.hull_cell)), "lines_of_sight": int(len(p)),
                            "facets_crossed": int(len(walk.step_to)), "walk_unfinished": int(walk.unfinished),
                            "lines_of_sight_from_outside": int((start_cell < 0).sum()),
                            "points_behind_outside": int(seen_from_inside.sum()),
                            "lines_of_sight_grazing": int(((behind_cell < 0) & (start_cell < 0)).sum())}
    if labelling == "carving":
        free = carve(cells, walk, free_links, occupied_links, min_support)
    elif labelling == "graphcut":
        free, extra = graph_cut(cells, walk, free_links, occupied_links, float(quality_weight))
        info.update(extra)
    else:
        raise ValueError(f"unknown labelling {labelling!r}")
    t3 = time.perf_counter()
    a, face = np.nonzero(np.ones((cells.n, 4), bool))
    b = cells.neighbors[a, face]
    interface = (free[a] != free[b]) & ((a < b) | (b >= cells.n))  # each facet once
    a, face = a[interface], face[interface]
    idx = tri.simplices[a]
    keep = np.ones_like(idx, bool)
    keep[np.arange(len(a)), face] = False
    triangles = idx[keep].reshape(-1, 3)
    if max_triangle_edge_m > 0 and len(triangles):
        v = points[triangles]
        edges = np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2).max(axis=1)
        info["triangles_dropped_long"] = int((edges > max_triangle_edge_m).sum())
        triangles = triangles[edges <= max_triangle_edge_m]
    used, inverse = np.unique(triangles.ravel(), return_inverse=True)
    mesh = Mesh(points[used], inverse.reshape(-1, 3).astype(np.int64), info)
    info.update(free_tetrahedra=int(free[:cells.n].sum()), free_infinite_cells=int(free[cells.n:].sum()),
                triangles=int(len(mesh.triangles)), vertices=int(len(used)),
                boundary_edge_fraction=boundary_edge_fraction(mesh.triangles),
                delaunay_s=round(t1 - t0, 3), walk_s=round(t2 - t1, 3), labelling_s=round(t3 - t2, 3))
    return mesh


def boundary_edge_fraction(triangles: np.ndarray) -> float:
    """Fraction of edges used by exactly one triangle (0 for a closed surface)."""
    if len(triangles) == 0:
        return 1.0
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return float((counts == 1).sum() / len(counts))


def point_to_mesh_distance(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) of each point to the mesh (open3d RaycastingScene, float32)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy().astype(np.float64)
