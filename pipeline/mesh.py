"""A surface mesh from the metric reconstruction (open3d for the surface, trimesh for the files).

:func:`build_mesh` turns the sparse points of a :class:`~pipeline.reconstruction.MetricReconstruction`
into a coloured triangle mesh:

1. statistical outlier removal (isolated SfM points would otherwise grow blobs);
2. normals from the k nearest neighbours (PCA), each flipped to face the cameras that observed
   its point (the mean unit direction from the point to those camera centres) — the observations
   are what makes the orientation right, not a guess about the scene's shape;
3. either screened Poisson reconstruction (Kazhdan & Hoppe 2013, open3d), octree depth chosen from
   the point count, trimmed to where the data supports it: vertices whose Poisson density is in the
   lowest ``density_quantile`` go, and so do faces farther from their nearest input point than
   ``trim_factor`` × that point's local spacing (median distance to its 6 nearest neighbours, so a
   sparse wall beside a dense object keeps its surface); or ball pivoting (Bernardini et al.
   1999) with radii of 1, 2, 4 × the median local spacing and 1, 2 × its 90th percentile;
4. clean-up: degenerate and duplicated triangles and non-manifold edges removed, then the
   connected components smaller than ``MIN_COMPONENT_FRACTION`` of the largest dropped (the
   largest is kept, and a separate surface of comparable size such as a wall beside an object;
   debris goes);
5. vertex colours from the nearest input points (inverse-distance weights over 4 neighbours).

Deterministic: Poisson runs on one thread (with several, open3d's octree gives different faces
run to run), every other step is sequential, so two runs with the same points write byte-identical
files.

:func:`write_mesh` writes ``mesh.ply`` (binary) and ``mesh.obj`` atomically.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from pipeline.choices import MESHES as MESH_METHODS
from pipeline.errors import UsageError
from sfmcal.errors import NotEnoughDataError

from pipeline.writers import Opener, atomic_open
from pipeline.log import get_logger
from pipeline.reconstruction import MetricReconstruction

log = get_logger("mesh")

#: Neighbours over which the local point spacing is measured (trimming, ball radii).
LOCAL_NEIGHBOURS = 6
#: Fewer points than this carry no surface worth meshing (normals from ~15 neighbours need a few
#: dozen points before they mean anything).
MIN_MESH_POINTS = 50
#: connected components with fewer faces than this fraction of the largest one's are dropped
MIN_COMPONENT_FRACTION = 0.05


def keep_large_components(V: np.ndarray, F: np.ndarray, fraction: float = MIN_COMPONENT_FRACTION
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) without the connected components (faces sharing vertices) that have fewer faces than
    ``fraction`` of the largest; unreferenced vertices removed, order otherwise kept."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(F) == 0:
        return V, F
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
    _, label = connected_components(g, directed=False)
    per_face = label[F[:, 0]]
    size = np.bincount(per_face)
    F = F[size[per_face] >= fraction * size.max()]
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    new = np.cumsum(used) - 1
    return V[used], new[F]


def poisson_depth(n_points: int) -> int:
    """Octree depth for Poisson from the point count: points on a surface are ~√m per side, so
    depth ≈ log2(√m) + 1 gives cells about half the point spacing; clipped to [5, 10]."""
    return int(np.clip(np.ceil(0.5 * np.log2(max(n_points, 2))) + 1, 5, 10))


def orientation_targets(rec: MetricReconstruction, keep: np.ndarray) -> np.ndarray:
    """For each kept point, the sum of unit vectors from the point to the registered cameras that
    observe it, shape ``(k, 3)``. Points with no observation in a registered image get the
    direction to the mean registered camera centre (or a zero vector if there is no camera).

    ``keep``: (k,) int indices into ``rec.points``.
    """
    pts = rec.points
    C = rec.centers()
    out = np.zeros((rec.n_points, 3))
    ok = rec.registered[rec.obs_image]
    p, i = rec.obs_point[ok], rec.obs_image[ok]
    if len(p):
        d = C[i] - pts[p]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        np.add.at(out, p, d)
    out = out[keep]
    empty = np.linalg.norm(out, axis=1) == 0
    if empty.any() and rec.registered.any():
        out[empty] = C[rec.registered].mean(axis=0) - pts[keep][empty]
    return out


def _transfer_colors(vertices: np.ndarray, pts: np.ndarray, colors: np.ndarray,
                     tree: cKDTree) -> np.ndarray:
    """(V, 4) uint8 RGBA vertex colours from the 4 nearest points, inverse-distance weighted."""
    k = min(4, len(pts))
    d, j = tree.query(vertices, k=k)
    d, j = d.reshape(len(vertices), k), j.reshape(len(vertices), k)
    w = 1.0 / np.maximum(d, 1e-12 * (d.max() + 1e-300))
    w /= w.sum(axis=1, keepdims=True)
    rgb = np.einsum("vk,vkc->vc", w, colors[j].astype(float))
    rgba = np.concatenate([np.round(rgb), np.full((len(vertices), 1), 255.0)], axis=1)
    return np.clip(rgba, 0, 255).astype(np.uint8)


def _open3d():
    """open3d, imported when a mesh is built (only meshing needs it, and it is slow to import)."""
    import open3d

    return open3d


def _mesh_points(rec: MetricReconstruction, remove_outliers: bool):
    """The finite points of ``rec`` to mesh, without statistical outliers (20 neighbours, 2.5 σ)
    when ``remove_outliers`` and there are enough. returns (indices (n,) into rec.points, the
    open3d point cloud of those points)."""
    o3d = _open3d()
    keep = np.flatnonzero(np.all(np.isfinite(rec.points), axis=1))
    if len(keep) < MIN_MESH_POINTS:
        raise NotEnoughDataError(f"only {len(keep)} 3D points, too few to mesh (need {MIN_MESH_POINTS}); "
                                 "use --mesh none or give more, better-overlapping images")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rec.points[keep]))
    if remove_outliers and len(keep) > 2 * MIN_MESH_POINTS:
        _, inl = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.5)
        inl = np.asarray(inl, dtype=np.int64)
        if len(inl) >= MIN_MESH_POINTS:
            keep = keep[inl]
            pcd = pcd.select_by_index(inl.tolist())
    return keep, pcd


def _local_spacing(pts: np.ndarray, tree: cKDTree) -> np.ndarray:
    """(n,) local spacing of the points (n, 3): the median distance to the nearest
    LOCAL_NEIGHBOURS points, so that sparse parts of the scene (a wall with few points beside a
    dense object) are judged by their own density; capped at 10 x the global spacing so isolated
    points do not hold big faces."""
    k_loc = min(LOCAL_NEIGHBOURS, len(pts) - 1)
    nn = tree.query(pts, k=k_loc + 1)[0][:, 1:]
    spacing = float(np.median(nn[:, 0]))
    local = np.minimum(np.median(nn, axis=1), 10.0 * np.median(nn[:, 0]))
    if not spacing > 0:
        raise NotEnoughDataError("the 3D points coincide, nothing to mesh; use --mesh none")
    return local


def _orient_normals(pcd, rec: MetricReconstruction, keep: np.ndarray, knn: int) -> None:
    """Estimate the cloud's normals from ``knn`` neighbours and turn each towards
    :func:`orientation_targets` (in place)."""
    o3d = _open3d()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=min(knn, len(keep) - 1)))
    normals = np.asarray(pcd.normals)
    target = orientation_targets(rec, keep)
    flip = np.einsum("ij,ij->i", normals, target) < 0
    normals[flip] *= -1.0
    pcd.normals = o3d.utility.Vector3dVector(normals)


def _poisson_mesh(pcd, tree: cKDTree, local: np.ndarray, depth: int | None, density_quantile: float,
                  trim_factor: float):
    """Screened Poisson (one thread, see the module doc); vertices of low density dropped, then
    faces farther from the nearest input point than trim_factor x its local spacing."""
    o3d = _open3d()
    d = poisson_depth(len(local)) if depth is None else int(depth)
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=d, scale=1.1, linear_fit=False, n_threads=1)
    dens = np.asarray(dens)
    if len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    if len(F):
        dv, jv = tree.query(V)
        far = dv > trim_factor * local[jv]
        dc, jc = tree.query(V[F].mean(axis=1))
        bad = far[F].any(axis=1) | (dc > trim_factor * local[jc])
        mesh.remove_triangles_by_mask(bad)
        mesh.remove_unreferenced_vertices()
    return mesh


def _ball_pivoting_mesh(pcd, local: np.ndarray):
    """Ball pivoting with radii from the local spacing's median and 90 % quantile."""
    o3d = _open3d()
    s50, s90 = np.quantile(local, [0.5, 0.9])
    radii = np.unique(np.round([s50, 2.0 * s50, 4.0 * s50, s90, 2.0 * s90], 12))
    radii = o3d.utility.DoubleVector(radii.tolist())
    return o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, radii)


def _clean_mesh(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Degenerate, duplicated and non-manifold parts removed, small components dropped
    (:func:`keep_large_components`). returns V (V, 3), F (F, 3)."""
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_non_manifold_edges()
    mesh.remove_unreferenced_vertices()
    return keep_large_components(np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy())


def build_mesh(rec: MetricReconstruction, method: str = "poisson", *, depth: int | None = None,
               density_quantile: float = 0.05, trim_factor: float = 2.0, knn: int = 15,
               remove_outliers: bool = True) -> trimesh.Trimesh | None:
    """Mesh the points of ``rec``.

    Parameters
    ----------
    rec: the reconstruction; its ``points`` (m, 3), ``colors`` (m, 3) and observations are used.
    method: ``"poisson"``, ``"bpa"`` or ``"none"`` (returns None).
    depth: Poisson octree depth; default :func:`poisson_depth` of the point count.
    density_quantile: Poisson vertices with density below this quantile are dropped.
    trim_factor: Poisson faces farther from their nearest input point than this × that point's
        local spacing are dropped.
    knn: neighbours for the normal estimate.
    remove_outliers: statistical outlier removal (20 neighbours, 2.5 σ) before meshing.

    Returns
    -------
    ``trimesh.Trimesh`` with (V, 3) vertices, (F, 3) faces and RGBA vertex colours, or None for
    ``method="none"``.

    Raises
    ------
    SfmcalError (exit 5) if there are fewer than :data:`MIN_MESH_POINTS` points or the mesh comes
    out empty.
    """
    if method not in MESH_METHODS:
        raise UsageError(f"unknown mesh method {method!r}; use one of {', '.join(MESH_METHODS)}")
    if method == "none":
        return None
    keep, pcd = _mesh_points(rec, remove_outliers)
    pts = rec.points[keep]
    colors = rec.colors[keep]
    tree = cKDTree(pts)
    local = _local_spacing(pts, tree)
    _orient_normals(pcd, rec, keep, knn)
    if method == "poisson":
        mesh = _poisson_mesh(pcd, tree, local, depth, density_quantile, trim_factor)
    else:
        mesh = _ball_pivoting_mesh(pcd, local)
    V, F = _clean_mesh(mesh)
    if len(F) == 0:
        raise NotEnoughDataError(f"the {method} mesh came out empty from {len(pts)} points; "
                                 "use --mesh none or try --mesh "
                                 f"{'bpa' if method == 'poisson' else 'poisson'}")
    out = trimesh.Trimesh(vertices=V, faces=F,
                          vertex_colors=_transfer_colors(V, pts, colors, tree), process=False)
    log.info("mesh (%s): %d vertices, %d faces from %d points", method, len(V), len(F), len(pts))
    return out


def write_mesh(path_ply: str | os.PathLike | None, path_obj: str | os.PathLike | None,
               mesh: trimesh.Trimesh, opener: Opener | None = None) -> None:
    """Write ``mesh`` as binary PLY (vertex colours) and/or Wavefront OBJ (``v x y z r g b``),
    each atomically (``opener``: see :data:`pipeline.export.Opener`); a path of None skips that
    file."""
    if path_ply is not None:
        data = mesh.export(file_type="ply", encoding="binary")
        with atomic_open(Path(path_ply), "wb", opener) as fh:
            fh.write(data)
    if path_obj is not None:
        text = trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_color=True,
                                               include_texture=False, write_texture=False)
        with atomic_open(Path(path_obj), "wb", opener) as fh:
            fh.write(text.encode("utf-8") if isinstance(text, str) else text)
