"""Exports loaded back with the tools a user would open them with (open3d, trimesh, pycolmap, OpenCV).

The scene is synthetic and exact: points on a unit sphere and on two textured planes behind it,
six cameras (one unregistered) looking at the sphere, a K with fx != fy and an off-centre
principal point, observations made by projecting the points (front-facing, inside the image).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap
import pytest
import trimesh

import pipeline.export as export
import pipeline.writers as writers
from pipeline.export import (COLMAP_PIXEL_OFFSET, camera_frusta, colmap_camera, read_colmap_model,
                             write_cameras_ply, write_colmap_text, write_sparse_ply)
from pipeline.layout import OutputDir, atomic_write
from pipeline.mesh import MIN_MESH_POINTS, build_mesh, poisson_depth, write_mesh
from pipeline.reconstruction import MetricReconstruction
from pipeline.errors import EXIT_OUTPUT, EXIT_TOO_LITTLE_DATA, exit_code
from sfmcal.errors import SfmcalError

W, H = 640, 480
K_TRUE = np.array([[812.0, 0.0, 331.7], [0.0, 797.5, 226.2], [0.0, 0.0, 1.0]])
RADIUS = 1.0


def look_at(C: np.ndarray, target: np.ndarray, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """World-to-camera rotation of a camera at C looking at target (y of the image down)."""
    z = target - C
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def sphere_points(rng: np.random.Generator, m: int) -> np.ndarray:
    """(m, 3) points uniform on the sphere of radius RADIUS about the origin."""
    v = rng.normal(size=(m, 3))
    return RADIUS * v / np.linalg.norm(v, axis=1, keepdims=True)


def make_rec(seed: int = 0, m_sphere: int = 3000, planes: bool = True, k1: float = 0.0, k2: float = 0.0,
             K: np.ndarray = K_TRUE, n_cams: int = 6, unregistered=(4,),
             around: bool = False) -> MetricReconstruction:
    """The synthetic scene; ``around``: cameras all around the sphere (else over ~100°) and the
    points no camera sees dropped, as a real reconstruction has none."""
    rng = np.random.default_rng(seed)
    pts = [sphere_points(rng, m_sphere)]
    normals = [pts[0] / RADIUS]
    if planes:
        # Two textured planes behind the sphere (the floor y = 1.2 and a wall z = 2.5).
        a, b = rng.uniform(-2.5, 2.5, size=(2, 400))
        pts.append(np.stack([a, np.full(400, 1.2), b], axis=1))
        normals.append(np.tile([0.0, -1.0, 0.0], (400, 1)))
        pts.append(np.stack([a, b * 0.6, np.full(400, 2.5)], axis=1))
        normals.append(np.tile([0.0, 0.0, -1.0], (400, 1)))
    X = np.concatenate(pts)
    N = np.concatenate(normals)
    # Colours: a smooth texture of position.
    colors = (127.5 * (1.0 + np.sin(np.array([3.0, 5.0, 7.0]) * X + [0.0, 1.0, 2.0]))).astype(np.uint8)
    R, t, C = [], [], []
    for i in range(n_cams):
        az = 2 * np.pi * i / n_cams if around else -0.9 + 1.8 * i / max(n_cams - 1, 1)
        el = (0.6 if around else 0.35) * np.sin(2.1 * i)
        Ci = 4.5 * np.array([np.sin(az) * np.cos(el), np.sin(el), -np.cos(az) * np.cos(el)])
        Ri = look_at(Ci, np.array([0.05 * i, -0.03 * i, 0.0]))
        R.append(Ri)
        t.append(-Ri @ Ci)
        C.append(Ci)
    R, t, C = np.array(R), np.array(t), np.array(C)
    registered = np.ones(n_cams, bool)
    registered[list(unregistered)] = False
    names = [f"img_{i:03d}.png" for i in range(n_cams)]
    rec0 = MetricReconstruction(names, (W, H), K, None, R, t, registered, X, colors,
                                radial_k1=k1, radial_k2=k2)
    ii, jj = np.meshgrid(np.arange(n_cams), np.arange(len(X)), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    xy = rec0.project(X[jj], ii)
    front = np.einsum("ij,ij->i", N[jj], C[ii] - X[jj]) > 0
    inside = np.all(np.isfinite(xy), axis=1) & (xy[:, 0] > -0.5) & (xy[:, 0] < W - 0.5) \
        & (xy[:, 1] > -0.5) & (xy[:, 1] < H - 0.5)
    ok = front & inside
    if around:
        seen = np.zeros(len(X), bool)
        seen[jj[ok]] = True
        new = np.cumsum(seen) - 1
        X, colors = X[seen], colors[seen]
        ok &= seen[jj]
        jj = new[jj]
    return MetricReconstruction(names, (W, H), K, K * 1.01, R, t, registered, X, colors,
                                obs_point=jj[ok], obs_image=ii[ok], obs_xy=xy[ok], radial_k1=k1, radial_k2=k2)


@pytest.fixture(scope="module")
def rec() -> MetricReconstruction:
    return make_rec()


# ----------------------------------------------------------------------- reconstruction object
def test_reconstruction_helpers(rec):
    assert rec.registered.sum() == 5 and len(rec.obs_point) > 5000
    C = rec.centers()
    np.testing.assert_allclose(np.linalg.norm(C, axis=1), 4.5, atol=1e-12)
    P = rec.camera_matrices()
    assert P.shape == (6, 3, 4)
    Xh = np.concatenate([rec.points[rec.obs_point], np.ones((len(rec.obs_point), 1))], axis=1)
    x = np.einsum("lij,lj->li", P[rec.obs_image], Xh)
    np.testing.assert_allclose(x[:, :2] / x[:, 2:], rec.obs_xy, atol=1e-9)
    # Centre of each camera is the right null vector of its P.
    np.testing.assert_allclose(np.einsum("nij,nj->ni", P[:, :, :3], C) + P[:, :, 3], 0, atol=1e-9)
    assert rec.reprojection_errors().max() < 1e-9
    # A known perturbation (3, 4) px on image 1's observations: errors of exactly 5 px there.
    xy = rec.obs_xy.copy()
    xy[rec.obs_image == 1] += [3.0, 4.0]
    bad = MetricReconstruction(rec.image_names, rec.image_size, rec.K, None, rec.R, rec.t,
                               rec.registered, rec.points, rec.colors, rec.obs_point,
                               rec.obs_image, xy)
    per = bad.per_image_reprojection_error()
    np.testing.assert_allclose(per[1], 5.0, atol=1e-9)
    np.testing.assert_allclose(np.delete(per, 1), 0.0, atol=1e-9)


def test_radial_projection_matches_model():
    r = make_rec(m_sphere=200, planes=False, k1=-0.08)
    j, i = r.obs_point[:50], r.obs_image[:50]
    Xc = np.einsum("lij,lj->li", r.R[i], r.points[j]) + r.t[i]
    u = Xc[:, :2] / Xc[:, 2:]
    ud = u * (1 - 0.08 * (u ** 2).sum(1))[:, None]
    np.testing.assert_allclose(r.project(r.points[j], i), ud @ r.K[:2, :2].T + r.K[:2, 2], atol=1e-9)


# ----------------------------------------------------------------------- sparse.ply
def test_sparse_ply_loads_in_open3d_and_trimesh(rec, tmp_path):
    path = write_sparse_ply(tmp_path / "sparse.ply", rec)
    head = path.read_bytes()[:200]
    assert b"format binary_little_endian 1.0" in head and b"property uchar red" in head
    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == rec.n_points
    np.testing.assert_allclose(np.asarray(pc.points), rec.points, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.round(np.asarray(pc.colors) * 255).astype(np.uint8), rec.colors)
    tm = trimesh.load(str(path))
    assert isinstance(tm, trimesh.PointCloud) and len(tm.vertices) == rec.n_points
    np.testing.assert_allclose(tm.vertices, rec.points, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(tm.colors)[:, :3], rec.colors)


# ----------------------------------------------------------------------- cameras.ply
def test_cameras_ply_frusta(rec, tmp_path):
    scale = 0.3
    path = write_cameras_ply(tmp_path / "cameras.ply", rec, scale=scale)
    reg = np.flatnonzero(rec.registered)
    mesh = o3d.io.read_triangle_mesh(str(path))
    V = np.asarray(mesh.vertices)
    assert V.shape == (5 * len(reg), 3) and len(mesh.triangles) == 6 * len(reg)
    assert mesh.has_vertex_colors()
    np.testing.assert_allclose(V[0::5], rec.centers()[reg], atol=1e-12)
    lines = o3d.io.read_line_set(str(path))
    assert len(lines.lines) == 8 * len(reg)
    tm = trimesh.load(str(path), process=False)
    assert len(tm.vertices) == 5 * len(reg)
    np.testing.assert_allclose(tm.vertices, V, atol=1e-12)
    # The four corners of every frustum lie at depth `scale` and project onto the image corners.
    corners = V.reshape(len(reg), 5, 3)[:, 1:]
    Xc = np.einsum("cij,ckj->cki", rec.R[reg], corners) + rec.t[reg][:, None]
    np.testing.assert_allclose(Xc[..., 2], scale, atol=1e-12)
    x = (Xc / Xc[..., 2:]) @ rec.K.T
    np.testing.assert_allclose(x[..., :2], np.broadcast_to(
        [[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]], x[..., :2].shape),
        atol=1e-9)


def test_cameras_ply_default_scale_is_five_percent_of_extent(rec):
    V = camera_frusta(rec)[0].reshape(-1, 5, 3)
    reg = np.flatnonzero(rec.registered)
    Xc = np.einsum("cij,ckj->cki", rec.R[reg], V[:, 1:]) + rec.t[reg][:, None]
    np.testing.assert_allclose(Xc[..., 2], 0.05 * rec.scene_extent(), rtol=1e-12)


# ----------------------------------------------------------------------- COLMAP text
@pytest.mark.parametrize("k1,k2,K,model", [
    (0.0, 0.0, K_TRUE, "PINHOLE"),
    (-0.06, 0.0, np.array([[805.0, 0, 318.2], [0, 805.0, 241.9], [0, 0, 1]]), "SIMPLE_RADIAL"),
    (-0.06, 0.02, np.array([[805.0, 0, 318.2], [0, 805.0, 241.9], [0, 0, 1]]), "RADIAL"),
    (0.04, 0.0, K_TRUE, "OPENCV"),
    (-0.1, 0.03, K_TRUE, "OPENCV"),
])
def test_colmap_model_loads_in_pycolmap(tmp_path, k1, k2, K, model):
    rec = make_rec(m_sphere=800, k1=k1, k2=k2, K=K)
    assert colmap_camera(rec)[0] == model
    folder = write_colmap_text(tmp_path / "colmap", rec)
    r = pycolmap.Reconstruction(str(folder))
    reg = np.flatnonzero(rec.registered)
    assert r.num_reg_images() == len(reg) and r.num_cameras() == 1
    assert sorted(im.name for im in r.images.values()) == [rec.image_names[i] for i in reg]
    cam = r.cameras[1]
    assert cam.model_name == model and (cam.width, cam.height) == (W, H)
    Kc = np.asarray(cam.calibration_matrix())
    np.testing.assert_allclose(Kc[:2, :2], K[:2, :2], rtol=1e-14)
    np.testing.assert_allclose(Kc[:2, 2], K[:2, 2] + 0.5, rtol=1e-14)
    assert r.num_points3D() == rec.n_points
    by_name = {im.name: im for im in r.images.values()}
    worst = 0.0
    n_obs = 0
    for i in reg:
        im = by_name[rec.image_names[i]]
        pose = im.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), rec.R[i], atol=1e-13)
        np.testing.assert_allclose(pose.translation, rec.t[i], atol=1e-13)
        np.testing.assert_allclose(im.projection_center(), rec.centers()[i], atol=1e-12)
        sel = rec.obs_image == i
        assert im.num_points2D() == sel.sum() == im.num_points3D
        xy = np.array([p.xy for p in im.points2D])
        pid = np.array([p.point3D_id for p in im.points2D])
        np.testing.assert_array_equal(pid - 1, rec.obs_point[sel])
        np.testing.assert_allclose(xy, rec.obs_xy[sel] + COLMAP_PIXEL_OFFSET, atol=1e-9)
        # pycolmap's own projection of the 3D points, in COLMAP's convention, against ours.
        X = np.array([r.points3D[p].xyz for p in pid])
        proj = cam.img_from_cam(pose * X)
        worst = max(worst, float(np.abs(proj - COLMAP_PIXEL_OFFSET - rec.obs_xy[sel]).max()))
        n_obs += sel.sum()
    assert n_obs > 1000 and worst < 1e-6
    # Points: coordinates, colours and tracks.
    for j in (0, 17, rec.n_points - 1):
        p = r.points3D[j + 1]
        np.testing.assert_allclose(p.xyz, rec.points[j], atol=1e-13)
        np.testing.assert_array_equal(p.color, rec.colors[j])
        track_imgs = sorted(e.image_id - 1 for e in p.track.elements)
        expect = sorted(rec.obs_image[(rec.obs_point == j) & rec.registered[rec.obs_image]])
        assert track_imgs == expect
    assert r.compute_mean_reprojection_error() < 1e-6


def test_read_colmap_model_roundtrip(rec, tmp_path):
    write_colmap_text(tmp_path / "m", rec)
    K, names, R, t, pts = read_colmap_model(tmp_path / "m")
    reg = np.flatnonzero(rec.registered)
    np.testing.assert_allclose(K, rec.K, atol=1e-12)
    assert names == [rec.image_names[i] for i in reg]
    np.testing.assert_allclose(R, rec.R[reg], atol=1e-13)
    np.testing.assert_allclose(t, rec.t[reg], atol=1e-13)
    np.testing.assert_allclose(pts, rec.points, atol=1e-13)
    with pytest.raises(SfmcalError):
        read_colmap_model(tmp_path / "does_not_exist")
    # The binary form, as COLMAP itself writes it, reads back the same.
    (tmp_path / "bin").mkdir()
    pycolmap.Reconstruction(str(tmp_path / "m")).write_binary(str(tmp_path / "bin"))
    assert {p.name for p in (tmp_path / "bin").iterdir()} >= {"cameras.bin", "images.bin",
                                                             "points3D.bin"}
    K2, names2, R2, t2, pts2 = read_colmap_model(tmp_path / "bin")
    np.testing.assert_allclose(K2, rec.K, atol=1e-12)
    assert names2 == names
    np.testing.assert_allclose(R2, R, atol=1e-13)
    np.testing.assert_allclose(t2, t, atol=1e-13)
    np.testing.assert_allclose(pts2, pts, atol=1e-13)


def test_colmap_pixel_convention_is_corner_origin():
    """pycolmap's SIFT puts a blob centred on pixel (i, j) at (i + 0.5, j + 0.5): COLMAP's origin
    is the corner of the top-left pixel, ours its centre — the +0.5 of the export."""
    h, w = 200, 260
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    centres = np.array([[70.0, 60.0], [180.0, 130.0], [50.0, 150.0]])
    img = sum(np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 4.0 ** 2)) for x, y in centres)
    img = (img / img.max()).astype(np.float32)
    extractor = pycolmap.FeatureExtractor.create(device=pycolmap.Device.cpu)
    keypoints, _ = extractor.extract_from_float32_array(img)
    kp = np.array([[k.x, k.y] for k in keypoints])
    d = np.linalg.norm(kp[:, None, :] - (centres + COLMAP_PIXEL_OFFSET)[None], axis=2)
    assert np.all(d.min(axis=0) < 0.05), d.min(axis=0)


# ----------------------------------------------------------------------- atomic writes
def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_interrupted_writes_leave_no_partial_file(rec, tmp_path, monkeypatch):
    good = write_sparse_ply(tmp_path / "sparse.ply", rec).read_bytes()

    def boom(*a, **k):
        raise KeyboardInterrupt

    # The header is already written to the temporary file when the body fails.
    monkeypatch.setattr(writers, "_vertex_records", boom)
    with pytest.raises(KeyboardInterrupt):
        write_sparse_ply(tmp_path / "sparse.ply", rec)
    with pytest.raises(KeyboardInterrupt):
        write_sparse_ply(tmp_path / "new.ply", rec)
    with pytest.raises(KeyboardInterrupt):
        write_cameras_ply(tmp_path / "cameras.ply", rec)
    assert (tmp_path / "sparse.ply").read_bytes() == good
    assert not (tmp_path / "new.ply").exists() and not (tmp_path / "cameras.ply").exists()
    assert _leftovers(tmp_path) == []
    monkeypatch.undo()

    # COLMAP: a crash while the second of three files is being written leaves none of them.
    opened = []

    @contextlib.contextmanager
    def dying_opener(path, mode):
        with atomic_write(path, mode) as fh:
            opened.append(path.name)
            if len(opened) == 2:
                fh.write(b"partial")
                raise KeyboardInterrupt
            yield fh

    with pytest.raises(KeyboardInterrupt):
        write_colmap_text(tmp_path / "colmap", rec, opener=dying_opener)
    assert len(opened) == 2 and list((tmp_path / "colmap").iterdir()) == []


def test_exports_through_output_dir_are_in_its_manifest(rec, tmp_path):
    out = OutputDir(tmp_path / "out")
    write_sparse_ply(out.sparse_ply, rec, opener=out.atomic_write)
    write_cameras_ply(out.cameras_ply, rec, opener=out.atomic_write)
    write_colmap_text(out.colmap_dir, rec, opener=out.atomic_write)
    assert set(out.owned_files) >= {"sparse.ply", "cameras.ply", "colmap/cameras.txt",
                                    "colmap/images.txt", "colmap/points3D.txt"}
    assert pycolmap.Reconstruction(str(out.colmap_dir)).num_reg_images() == 5


def test_unwritable_destination_is_a_user_error(rec, tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(SfmcalError) as e:
        write_sparse_ply(tmp_path / "afile" / "sparse.ply", rec)
    assert exit_code(e.value) == EXIT_OUTPUT


# ----------------------------------------------------------------------- mesh
@pytest.fixture(scope="module")
def sphere_rec() -> MetricReconstruction:
    return make_rec(seed=1, m_sphere=4000, planes=False, n_cams=8, unregistered=(),
                    around=True)


def _check_sphere_mesh(mesh: trimesh.Trimesh, rec: MetricReconstruction, min_cover: float):
    assert len(mesh.faces) > 500
    rad = np.linalg.norm(mesh.vertices, axis=1)
    dev = np.abs(rad - RADIUS) / RADIUS
    # Measured (seed 1, 4000 points): Poisson median 3e-4, max 5e-3; BPA vertices are the points.
    assert np.median(dev) < 0.003 and dev.max() < 0.02, (np.median(dev), dev.max())
    # Faces face outward (normals were oriented towards the observing cameras).
    out = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center) > 0
    assert out.mean() > 0.98, out.mean()
    # The mesh covers the observed points: most lie within 2 point spacings of a vertex.
    seen = np.unique(rec.obs_point)
    d = mesh.kdtree.query(rec.points[seen])[0]
    spacing = np.sqrt(4 * np.pi * RADIUS ** 2 / rec.n_points)
    assert np.mean(d < 2 * spacing) > min_cover, np.mean(d < 2 * spacing)
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)


@pytest.fixture(scope="module")
def sphere_mesh(sphere_rec) -> trimesh.Trimesh:
    return build_mesh(sphere_rec, "poisson")


def test_poisson_mesh_of_sphere(sphere_rec, sphere_mesh):
    _check_sphere_mesh(sphere_mesh, sphere_rec, 0.97)


def test_bpa_mesh_of_sphere(sphere_rec):
    mesh = build_mesh(sphere_rec, "bpa")
    _check_sphere_mesh(mesh, sphere_rec, 0.97)


def _surface_distance(mesh: trimesh.Trimesh, q: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(q.astype(np.float32))).numpy()


@pytest.mark.parametrize("method,on_surface", [("poisson", 0.85), ("bpa", 0.95)])
def test_mesh_keeps_sparse_planes_beside_dense_sphere(rec, method, on_surface):
    """Trimming by local spacing: the planes (spacing ~0.25) survive beside the sphere (~0.03)."""
    mesh = build_mesh(rec, method)
    c, a = mesh.triangles_center, mesh.area_faces
    d = np.minimum.reduce([np.abs(c[:, 1] - 1.2), np.abs(c[:, 2] - 2.5),
                           np.abs(np.linalg.norm(c, axis=1) - RADIUS)])
    # Measured (seed 0): 92 % (Poisson), 99.8 % (BPA) of the area within 0.1 of a true surface.
    assert a[d < 0.1].sum() / a.sum() > on_surface
    seen = np.zeros(rec.n_points, bool)
    seen[rec.obs_point] = True
    on_planes = seen & (np.abs(np.linalg.norm(rec.points, axis=1) - RADIUS) > 1e-9)
    # Measured: 83 % / 86 % of the seen plane points within 0.1 of the mesh (edges are trimmed).
    assert np.mean(_surface_distance(mesh, rec.points[on_planes]) < 0.1) > 0.75


def test_mesh_colours_follow_points(sphere_rec, sphere_mesh):
    mesh = sphere_mesh
    j = trimesh.Trimesh(sphere_rec.points, process=False).kdtree.query(mesh.vertices)[1]
    diff = np.abs(mesh.visual.vertex_colors[:, :3].astype(int) - sphere_rec.colors[j].astype(int))
    assert np.median(diff) <= 10


def test_write_mesh_ply_and_obj_load(sphere_mesh, tmp_path):
    mesh = sphere_mesh
    write_mesh(tmp_path / "mesh.ply", tmp_path / "mesh.obj", mesh)
    assert b"binary_little_endian" in (tmp_path / "mesh.ply").read_bytes()[:300]
    for name in ("mesh.ply", "mesh.obj"):
        back = trimesh.load(str(tmp_path / name), process=False)
        assert len(back.vertices) == len(mesh.vertices) and len(back.faces) == len(mesh.faces)
        np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
        np.testing.assert_array_equal(back.faces, mesh.faces)
        np.testing.assert_allclose(back.visual.vertex_colors[:, :3],
                                   mesh.visual.vertex_colors[:, :3], atol=1)
    o3 = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert len(o3.triangles) == len(mesh.faces) and o3.has_vertex_colors()
    assert _leftovers(tmp_path) == []


def test_mesh_too_few_points_and_none():
    small = make_rec(m_sphere=MIN_MESH_POINTS - 1, planes=False)
    with pytest.raises(SfmcalError) as e:
        build_mesh(small, "poisson")
    assert exit_code(e.value) == EXIT_TOO_LITTLE_DATA and "--mesh none" in str(e.value)
    assert build_mesh(small, "none") is None
    with pytest.raises(SfmcalError):
        build_mesh(small, "marching")


def test_poisson_depth_grows_with_points():
    assert poisson_depth(50) == 5 and poisson_depth(4000) == 7 and poisson_depth(10 ** 7) == 10


# ----------------------------------------------------------------------- the export stage
def test_export_stage_writes_every_product(tmp_path):
    rec = make_rec(seed=1, m_sphere=1500, planes=False, n_cams=8, unregistered=(), around=True)
    src = tmp_path / "images"
    src.mkdir()
    for name in rec.image_names:
        (src / name).write_bytes(b"not really a png " + name.encode())
    out = OutputDir(tmp_path / "out")
    exports = export.export_reconstruction(out, rec, src, mesh="bpa")
    assert exports.files == {"sparse_ply": "sparse.ply", "cameras_ply": "cameras.ply",
                           "colmap_model": "colmap/sparse/0", "colmap_images": "colmap/images",
                           "transforms_json": "transforms.json", "camera_yaml": "camera.yaml",
                           "mesh_ply": "mesh.ply", "mesh_obj": "mesh.obj"}
    assert set(out.owned_files) >= {"sparse.ply", "cameras.ply", "mesh.ply", "mesh.obj", "transforms.json",
                                    "camera.yaml", "colmap/sparse/0/images.bin", "colmap/sparse/0/cameras.bin",
                                    "colmap/sparse/0/points3D.bin"} | {f"colmap/images/{n}" for n in rec.image_names}
    for name in rec.image_names:  # links to the inputs, same bytes
        assert (out.path / "colmap/images" / name).read_bytes() == (src / name).read_bytes()
    # the stage scaled the reconstruction (COLMAP's normalisation) and exported the scaled one
    scaled = exports.reconstruction
    assert exports.units["units"] == "arbitrary"
    assert 5 < exports.units["camera_extent"] < 20  # COLMAP's "about 10 units"
    np.testing.assert_allclose(scaled.reprojection_errors(), rec.reprojection_errors(), atol=1e-9)
    assert len(o3d.io.read_point_cloud(str(out.sparse_ply)).points) == rec.n_points
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(out.sparse_ply)).points), scaled.points)
    assert len(trimesh.load(str(out.mesh_obj), process=False).faces) > 500
    r = pycolmap.Reconstruction(str(out.path / "colmap/sparse/0"))
    assert r.num_points3D() == rec.n_points and r.num_reg_images() == 8
    _, names, R, t, _ = read_colmap_model(out.path / "colmap")  # the project folder finds sparse/0
    np.testing.assert_allclose(t, scaled.t, atol=1e-9)


def test_colmap_binary_and_text_are_the_same_model(rec, tmp_path):
    from pipeline.export import colmap_files, write_colmap_model

    binary = colmap_files(rec)
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= set(binary)
    write_colmap_model(tmp_path / "b", rec)
    write_colmap_model(tmp_path / "t", rec, text=True)
    assert {p.name for p in (tmp_path / "t").iterdir()} >= {"cameras.txt", "images.txt", "points3D.txt"}
    a, b = read_colmap_model(tmp_path / "b"), read_colmap_model(tmp_path / "t")
    for x, y in zip(a, b):
        if isinstance(x, list):
            assert x == y
        else:
            np.testing.assert_allclose(x, y, atol=1e-9)


def test_link_images_symlinks_or_copies_and_refuses_foreign_files(tmp_path, monkeypatch):
    from pipeline.export import link_images

    src = tmp_path / "in"
    src.mkdir()
    for n in ("a.png", "b.png"):
        (src / n).write_bytes(n.encode() * 10)
    out = OutputDir(tmp_path / "out")
    folder, how = link_images(out.path / "colmap/images", ["a.png", "b.png"], src, out=out)
    assert how == "symlink" and (folder / "a.png").is_symlink()
    assert (folder / "b.png").read_bytes() == b"b.png" * 10
    assert {"colmap/images/a.png", "colmap/images/b.png"} <= set(out.owned_files)
    # a second run over our own links replaces them
    link_images(out.path / "colmap/images", ["a.png"], src, out=out)

    def no_links(*a, **k):
        raise OSError(1, "Operation not permitted")

    monkeypatch.setattr(writers.os, "symlink", no_links)
    out2 = OutputDir(tmp_path / "out2")
    folder, how = link_images(out2.path / "imgs", ["a.png", "b.png"], src, out=out2)
    assert how == "copy" and not (folder / "a.png").is_symlink()
    assert (folder / "a.png").read_bytes() == b"a.png" * 10
    assert [p.name for p in folder.iterdir() if p.name.startswith(".")] == []
    # a file of the user's in the way is never replaced
    (out2.path / "imgs" / "mine.png").write_bytes(b"user")
    (src / "mine.png").write_bytes(b"input")
    with pytest.raises(SfmcalError) as e:
        link_images(out2.path / "imgs", ["mine.png"], src, out=out2)
    assert exit_code(e.value) == EXIT_OUTPUT and (out2.path / "imgs" / "mine.png").read_bytes() == b"user"


# ----------------------------------------------------------------------- scale
def test_scale_is_colmaps_normalisation(tmp_path):
    from pipeline.export import colmap_reconstruction
    from pipeline.scale import apply_similarity, median_point_depth, normalise, normalising_similarity

    rec = make_rec(seed=2, m_sphere=500, n_cams=9, unregistered=(3,))
    # shrink it to the size a self-calibration leaves (the sample images: cameras 0.0006 across)
    small = apply_similarity(rec, 1.3e-4, np.array([0.2, -0.1, 3.0]))
    s, c = normalising_similarity(small)
    model = colmap_reconstruction(small)
    sim = model.normalize()  # pycolmap's own: extent 10, percentiles 0.1-0.9, camera centres
    ours = apply_similarity(small, s, c)
    by_name = {im.name: im for im in model.images.values()}
    for i in np.flatnonzero(small.registered):
        np.testing.assert_allclose(ours.centers()[i], by_name[small.image_names[i]].projection_center(),
                                   rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s, sim.scale, rtol=1e-9)
    # K and every reprojection unchanged; the depth now 1-100 units
    np.testing.assert_allclose(ours.reprojection_errors(), small.reprojection_errors(), atol=1e-7)
    assert median_point_depth(small) < 1e-3 and 1 < median_point_depth(ours) < 100
    out, doc = normalise(small)
    assert doc["units"] == "arbitrary" and 5 < doc["camera_extent"] < 20
    np.testing.assert_array_equal(out.K, small.K)


def test_scale_distance_makes_metres():
    from pipeline.scale import normalise

    rec = make_rec(seed=2, m_sphere=300, n_cams=6, unregistered=(4,))
    C = rec.centers()
    d = np.linalg.norm(C[0] - C[2])
    out, doc = normalise(rec, ("img_000.png", "img_002.png", 1.75))
    assert doc["units"] == "metres" and doc["scale"] == pytest.approx(1.75 / d)
    assert np.linalg.norm(out.centers()[0] - out.centers()[2]) == pytest.approx(1.75, rel=1e-12)
    np.testing.assert_allclose(out.reprojection_errors(), rec.reprojection_errors(), atol=1e-9)
    for bad in (("img_000.png", "img_004.png", 1.0), ("img_000.png", "nope.png", 1.0),
                ("img_000.png", "img_002.png", -1.0), ("img_001.png", "img_001.png", 1.0)):
        with pytest.raises(SfmcalError) as e:
            normalise(rec, bad)
        assert exit_code(e.value) == 2


# ----------------------------------------------------------------------- transforms.json, camera.yaml
@pytest.mark.parametrize("k1,k2", [(0.0, 0.0), (-0.07, 0.02)])
def test_transforms_json_poses_reproject_the_points(tmp_path, k1, k2):
    import json

    from pipeline.interop import world_to_camera_from_opengl, write_transforms_json

    rec = make_rec(m_sphere=600, k1=k1, k2=k2)
    doc = json.loads(write_transforms_json(tmp_path / "transforms.json", rec).read_text())
    assert (doc["w"], doc["h"]) == (W, H)
    assert doc["camera_model"] == ("PINHOLE" if k1 == 0 else "OPENCV")
    assert ("k1" in doc) == (k1 != 0) and doc.get("k1", 0.0) == k1 and doc.get("k2", 0.0) == k2
    reg = np.flatnonzero(rec.registered)
    assert [f["file_path"] for f in doc["frames"]] == [f"colmap/images/{rec.image_names[i]}" for i in reg]
    for f, i in zip(doc["frames"], reg):
        M = np.array(f["transform_matrix"])
        assert M.shape == (4, 4)
        np.testing.assert_allclose(M[:3, 3], rec.centers()[i], atol=1e-12)  # camera-to-world
        # OpenGL: the camera looks down its -z axis, towards the points it sees
        sel = rec.obs_image == i
        look = -M[:3, 2]
        assert np.all((rec.points[rec.obs_point[sel]] - M[:3, 3]) @ look > 0)
        R, t = world_to_camera_from_opengl(M)
        Xc = rec.points[rec.obs_point[sel]] @ R.T + t
        u = Xc[:, :2] / Xc[:, 2:]
        r2 = (u ** 2).sum(1, keepdims=True)
        u = u * (1 + doc.get("k1", 0) * r2 + doc.get("k2", 0) * r2 ** 2)
        x = np.stack([doc["fl_x"] * u[:, 0] + doc["cx"], doc["fl_y"] * u[:, 1] + doc["cy"]], 1)
        # nerfstudio's pixel (i, j) centre is at (i + 0.5, j + 0.5), as COLMAP's
        np.testing.assert_allclose(x - 0.5, rec.obs_xy[sel], atol=1e-8)


@pytest.mark.parametrize("k1,k2", [(0.0, 0.0), (-0.07, 0.02)])
def test_camera_yaml_reads_back_in_opencv(tmp_path, k1, k2):
    import cv2

    from pipeline.interop import write_camera_yaml

    rec = make_rec(m_sphere=300, k1=k1, k2=k2)
    path = write_camera_yaml(tmp_path / "camera.yaml", rec)
    assert path.read_text().startswith("%YAML:1.0\n")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    dist = fs.getNode("distortion_coefficients").mat()
    assert int(fs.getNode("image_width").real()) == W and int(fs.getNode("image_height").real()) == H
    fs.release()
    np.testing.assert_array_equal(K, rec.K)
    np.testing.assert_array_equal(dist.ravel(), [k1, k2, 0, 0, 0])
    # OpenCV's own projection with the file's camera gives our observations (same pixel origin, same model)
    i = int(np.flatnonzero(rec.registered)[0])
    sel = rec.obs_image == i
    x, _ = cv2.projectPoints(rec.points[rec.obs_point[sel]], cv2.Rodrigues(rec.R[i])[0], rec.t[i], K, dist)
    np.testing.assert_allclose(x.reshape(-1, 2), rec.obs_xy[sel], atol=1e-8)


# ----------------------------------------------------------------------- mesh determinism
_MESH_SCRIPT = """
import pickle, sys
from pipeline.mesh import build_mesh, write_mesh
rec = pickle.load(open(sys.argv[1], "rb"))
write_mesh(sys.argv[2] + ".ply", sys.argv[2] + ".obj", build_mesh(rec, sys.argv[3]))
"""


@pytest.mark.parametrize("method", ["poisson", "bpa"])
def test_mesh_files_are_byte_identical_across_processes(sphere_rec, tmp_path, method):
    """Two processes, the same points: the same bytes (open3d's multi-threaded Poisson was not)."""
    import pickle
    import subprocess
    import sys

    with open(tmp_path / "rec.pkl", "wb") as f:
        pickle.dump(sphere_rec, f)
    for k in "ab":
        subprocess.run([sys.executable, "-c", _MESH_SCRIPT, str(tmp_path / "rec.pkl"), str(tmp_path / k), method],
                       check=True, timeout=300)
    for ext in (".ply", ".obj"):
        a, b = (tmp_path / f"a{ext}").read_bytes(), (tmp_path / f"b{ext}").read_bytes()
        assert len(a) > 10000 and a == b


def test_small_mesh_components_are_dropped():
    from pipeline.mesh import keep_large_components

    big = trimesh.creation.icosphere(subdivisions=3)
    small = trimesh.creation.icosphere(subdivisions=0)
    V = np.concatenate([small.vertices + 5, big.vertices])
    F = np.concatenate([small.faces, big.faces + len(small.vertices)])
    V2, F2 = keep_large_components(V, F)
    assert len(F2) == len(big.faces) and len(V2) == len(big.vertices)
    np.testing.assert_allclose(V2, big.vertices)
    np.testing.assert_array_equal(F2, big.faces)


def test_export_stage_skips_an_impossible_mesh(tmp_path, caplog):
    rec = make_rec(m_sphere=20, planes=False)
    with caplog.at_level("WARNING", logger="sfmcal"):
        exports = export.export_reconstruction(OutputDir(tmp_path / "o"), rec, None, mesh="poisson")
    assert "mesh_ply" not in exports.files and not (tmp_path / "o" / "mesh.ply").exists()
    assert "no mesh written" in caplog.text
    assert (tmp_path / "o" / "sparse.ply").exists() and (tmp_path / "o" / "transforms.json").exists()
    assert not (tmp_path / "o" / "colmap" / "images").exists()  # no input folder known: no links


# ----------------------------------------------------------------------- --undistort
def test_undistort_writes_pinhole_model_and_images_that_agree(tmp_path):
    """Blobs drawn at the distorted observations land, in COLMAP's undistorted images, where the
    undistorted PINHOLE model puts those points."""
    import cv2

    from pipeline.export import link_images, write_colmap_model
    from pipeline.undistort import write_undistorted

    rec = make_rec(m_sphere=400, planes=True, k1=-0.2, k2=0.0, K=np.array([[805.0, 0, 318.2],
                                                                                [0, 805.0, 241.9], [0, 0, 1]]))
    src = tmp_path / "in"
    src.mkdir()
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    chosen = {}
    for i in np.flatnonzero(rec.registered):
        sel = np.flatnonzero(rec.obs_image == i)
        xy = rec.obs_xy[sel]
        # five well-separated observations, the farthest from the centre first (the most bent)
        pick = sel[np.argsort(-np.hypot(xy[:, 0] - W / 2, xy[:, 1] - H / 2))][:200:40]
        chosen[i] = pick
        img = sum(np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 2.0 ** 2)) for x, y in rec.obs_xy[pick])
        cv2.imwrite(str(src / rec.image_names[i]), np.round(255 * img / img.max()).astype(np.uint8))
    out = OutputDir(tmp_path / "out")
    write_colmap_model(out.path / "colmap/sparse/0", rec, opener=out.atomic_write)
    names = [rec.image_names[i] for i in np.flatnonzero(rec.registered)]
    link_images(out.path / "colmap/images", names, src, out=out)
    folder = write_undistorted(out, out.path / "colmap/sparse/0", out.path / "colmap/images")
    assert sorted(p.name for p in (folder / "images").iterdir()) == sorted(names)
    assert {"undistorted/sparse/0/cameras.bin", "undistorted/sparse/0/images.bin"} <= set(out.owned_files)
    u = pycolmap.Reconstruction(str(folder / "sparse/0"))
    cam = u.cameras[1]
    assert cam.model_name == "PINHOLE" and u.num_reg_images() == len(names)
    worst = moved = 0.0
    for im in u.images.values():
        i = rec.image_names.index(im.name)
        img = cv2.imread(str(folder / "images" / im.name), cv2.IMREAD_GRAYSCALE).astype(float)
        assert img.shape == (cam.height, cam.width)
        sel = np.flatnonzero(rec.obs_image == i)
        for j in chosen[i]:
            k = int(np.flatnonzero(sel == j)[0])      # its POINT2D_IDX: the order of the observations
            x, y = np.asarray(im.points2D[k].xy) - COLMAP_PIXEL_OFFSET
            X = u.points3D[im.points2D[k].point3D_id].xyz
            np.testing.assert_allclose(cam.img_from_cam(im.cam_from_world() * X) - COLMAP_PIXEL_OFFSET, [x, y],
                                       atol=1e-6)  # the pinhole model reprojects the point exactly
            x0, y0 = int(round(x)), int(round(y))
            Kd, Ku = rec.K, cam.calibration_matrix()  # the same ray in both cameras, not the same pixel
            moved = max(moved, float(np.hypot(*(rec.obs_xy[j] - Kd[:2, 2] - (np.array([x, y]) + 0.5 - Ku[:2, 2])))))
            if not (4 <= x0 < cam.width - 4 and 4 <= y0 < cam.height - 4):
                continue
            win = img[y0 - 4:y0 + 5, x0 - 4:x0 + 5]
            wy, wx = np.mgrid[y0 - 4:y0 + 5, x0 - 4:x0 + 5]
            c = np.array([(win * wx).sum(), (win * wy).sum()]) / win.sum()
            worst = max(worst, float(np.hypot(*(c - [x, y]))))
    # the blobs moved by up to tens of px (measured 24 px); they sit where the model says within a fraction
    # of a px (measured 0.13 px)
    assert moved > 5 and worst < 0.5, (moved, worst)
