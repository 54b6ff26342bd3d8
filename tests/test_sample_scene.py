"""The sample scene renderer and the committed sample set: determinism and exact ground truth."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline import sample_scene as ss
from sfmcal.linalg import fundamental_from_cameras

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_images"
TINY = (160, 120)


@pytest.fixture(scope="module")
def scene():
    return ss.build_scene(ss.DEFAULT_SEED)


@pytest.fixture(scope="module")
def tiny_poses():
    return ss.camera_poses(np.random.default_rng([ss.DEFAULT_SEED, 1]), 2)


def _project(K, R, t, X):
    x = (np.asarray(X) @ R.T + t) @ K.T
    return x[..., :2] / x[..., 2:], x[..., 2]


def test_scaled_K_keeps_the_camera_and_the_pixel_convention():
    assert np.array_equal(ss.scaled_K((1024, 768)), ss.K_1024x768)
    K = ss.scaled_K((512, 384))
    # A ray through the centre of the top-left 2x2 block at full size (u = v = 0.5) hits pixel
    # (0, 0)'s centre at half size: same direction, both images.
    ray_full = np.linalg.solve(ss.K_1024x768, [0.5, 0.5, 1.0])
    ray_half = np.linalg.solve(K, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(ray_full, ray_half, atol=1e-12)
    assert K[0, 0] != K[1, 1] and K[0, 1] == 0.0


def test_same_seed_same_images_other_seed_other_images(scene, tiny_poses):
    K = ss.scaled_K(TINY)
    again = ss.build_scene(ss.DEFAULT_SEED)
    for R, t in tiny_poses:
        a = ss.render(scene, K, R, t, TINY)
        b = ss.render(again, K, R, t, TINY)
        for x, y in zip(a, b):
            assert np.array_equal(x, y)
    other = ss.build_scene(ss.DEFAULT_SEED + 1)
    R, t = tiny_poses[0]
    diff = np.abs(ss.render(other, K, R, t, TINY)[0].astype(int) - a[0].astype(int))
    assert diff.mean() > 10  # a different texture set, same geometry


def test_poses_are_general_motions():
    poses = ss.camera_poses(np.random.default_rng([ss.DEFAULT_SEED, 1]), 10)
    centres = np.array([-R.T @ t for R, t in poses])
    for R, _ in poses:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
    for (Ra, _), (Rb, _) in zip(poses, poses[1:]):
        assert 10.0 <= np.rad2deg(ss.rotation_angle(Rb @ Ra.T)) <= 35.0
    assert np.ptp(centres[:, 2]) > 0.3  # not all at one height
    # not all on one circle (or one sphere) around the target: the distances differ
    d = np.linalg.norm(centres - [0.42, 0.42, 0.28], axis=1)
    assert np.ptp(d) > 0.3


def test_depth_backprojects_onto_the_face_it_names(scene, tiny_poses):
    K = ss.scaled_K(TINY)
    rng = np.random.default_rng(0)
    for R, t in tiny_poses:
        _, depth, fid = ss.render(scene, K, R, t, TINY)
        rows, cols = np.nonzero(fid >= 0)
        assert rows.size > 0.5 * fid.size
        pick = rng.choice(rows.size, 300, replace=False)
        v, u = rows[pick].astype(float), cols[pick].astype(float)
        z = depth[rows[pick], cols[pick]]
        X = (np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]) * z).T @ R - t @ R  # R^T (x - t)
        uv, zc = _project(K, R, t, X)
        np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-8)
        np.testing.assert_allclose(zc, z, rtol=1e-12)
        for k in np.unique(fid[rows[pick], cols[pick]]):
            face = scene.faces[k]
            Xk = X[fid[rows[pick], cols[pick]] == k]
            assert np.abs((Xk - face.origin) @ face.normal).max() < 1e-9
            pq = np.stack([(Xk - face.origin) @ face.e1, (Xk - face.origin) @ face.e2], 1)
            hp = face.half_planes()
            assert (pq @ hp[:, :2].T - hp[:, 2]).max() < 1e-9


def test_known_points_are_seen_where_the_ground_truth_projects_them(scene, tiny_poses):
    """Grid points on every face, projected with the GT camera, land on that face, or behind a
    nearer one; their depth is the renderer's depth there (z-buffer checked point by point)."""
    K = ss.scaled_K(TINY)
    w, h = TINY
    n_seen = 0
    for R, t in tiny_poses:
        _, depth, fid = ss.render(scene, K, R, t, TINY)
        C = -R.T @ t
        for k, face in enumerate(scene.faces):
            a, b = np.meshgrid(np.linspace(0.1, 0.9, 9), np.linspace(0.1, 0.9, 9))
            V = face.polygon
            # interior points: convex combinations of the vertices, away from the edges
            wts = np.stack([a.ravel(), b.ravel()], 1)
            P = V[0] + wts[:, :1] * (V[1] - V[0]) + wts[:, 1:] * (V[-1] - V[0])
            hp = face.half_planes()
            P = P[(P @ hp[:, :2].T - hp[:, 2]).max(axis=1) < -0.02]
            X = face.to_world(P)
            uv, z = _project(K, R, t, X)
            ij = np.round(uv).astype(int)
            inside = (z > 0) & (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
            for i, j in ij[inside][:, ::-1]:
                # the pixel centre's ray meets the face's plane at depth zp, at local point pq
                d = R.T @ np.linalg.solve(K, [j, i, 1.0])
                zp = face.normal @ (face.origin - C) / (face.normal @ d)
                rel = C + zp * d - face.origin
                pq = np.array([rel @ face.e1, rel @ face.e2])
                if (hp[:, :2] @ pq - hp[:, 2]).max() > -1e-6:
                    continue  # rounding to the pixel centre left the face
                if fid[i, j] == k:
                    assert depth[i, j] == pytest.approx(zp, rel=1e-9)
                    n_seen += 1
                else:
                    assert depth[i, j] < zp + 1e-9, face.name  # occluded by a nearer face
    assert n_seen > 100


def _marker_scene(hits):
    """The sample geometry with flat grey textures and one dark disc per face in ``hits``:
    {face index: (p, q, radius) in metres}."""
    faces = ss.scene_geometry()
    for k, face in enumerate(faces):
        ext = face.hi - face.lo
        w, h = (int(np.ceil(e * face.density)) for e in ext)
        tex = np.full((h, w, 3), 0.8, np.float32)
        if k in hits:
            p, q, r = hits[k]
            x, y = face.texel(np.array([p]), np.array([q]))
            yy, xx = np.mgrid[0:h, 0:w]
            # anti-aliased disc: coverage from the signed distance
            dist = np.hypot(xx - x[0], yy - y[0]) - r * face.density
            tex *= np.clip(dist + 0.5, 0, 1)[..., None].astype(np.float32)
        face.pyramid = ss.build_pyramid(tex)
    return ss.Scene(faces, -1)


def _image_centroid_of_disc(face, p, q, r, K, R, t):
    """Centroid (2,) of the image of a disc on a face: image area of a plane element is
    proportional to dA / z^3 (z the camera depth; the distance to the plane is constant)."""
    g = np.linspace(-r, r, 201)
    a, b = np.meshgrid(g, g)
    keep = a**2 + b**2 <= r**2
    X = face.to_world(np.stack([p + a[keep], q + b[keep]], 1))
    uv, z = _project(K, R, t, X)
    wts = z**-3.0
    return (uv * wts[:, None]).sum(axis=0) / wts.sum()


def test_a_marker_on_a_face_appears_where_its_point_projects(tiny_poses):
    """Dark discs at known points of wall_x, wall_y, the box bottom and the floor: the centroid
    of the darkness in the rendered image equals the GT projection of the disc (texture mapping,
    supersampling and the pixel convention checked together; a half-pixel slip fails)."""
    size = (320, 240)
    K = ss.scaled_K(size)
    hits = {0: (0.62, 0.78, 0.035), 1: (0.30, 0.80, 0.035), 2: (0.80, 0.20, 0.035), 3: (3.4, 1.2, 0.05)}
    scene = _marker_scene(hits)
    half = 16
    errors = []
    for R, t in tiny_poses:
        image, _, fid = ss.render(scene, K, R, t, size)
        grey = image.astype(float).mean(axis=2)
        for k, (p, q, r) in hits.items():
            face = scene.faces[k]
            uv = _image_centroid_of_disc(face, p, q, r, K, R, t)
            j, i = np.round(uv).astype(int)
            if not (half <= i < size[1] - half and half <= j < size[0] - half):
                continue
            sl = np.s_[i - half : i + half + 1, j - half : j + half + 1]
            if not (fid[sl] == k).all():
                continue  # marker occluded or near an edge in this view
            win = grey[sl]
            lit = np.median(win[[0, -1, 0, -1], [0, 0, -1, -1]])
            dark = np.clip(lit - win, 0, None)
            dark[dark < 2] = 0  # rounding noise of the flat background
            assert dark.sum() > 2 * lit  # the disc is there
            yy, xx = np.mgrid[sl]
            centroid = np.array([(dark * xx).sum(), (dark * yy).sum()]) / dark.sum()
            errors.append(np.abs(centroid - uv).max())
    assert len(errors) >= 4
    assert max(errors) < 0.03, errors  # measured: 0.005 px


def test_generate_writes_pngs_and_ground_truth(tmp_path, scene):
    out = tmp_path / "set"
    rc = ss.main(["-o", str(out), "--views", "2", "--size", "160x120", "-q"])
    assert rc == 0
    gt = json.loads((out / "ground_truth.json").read_text())
    assert gt["image_size"] == [160, 120]
    np.testing.assert_allclose(gt["K"], ss.scaled_K(TINY))
    assert gt["seed"] == ss.DEFAULT_SEED and "pipeline.sample_scene" in gt["generator"]
    assert [im["name"] for im in gt["images"]] == ["view_00.png", "view_01.png"]
    for im in gt["images"]:
        R, t = np.array(im["R"]), np.array(im["t"])
        np.testing.assert_allclose(im["center"], -R.T @ t, atol=1e-12)
        png = cv2.cvtColor(cv2.imread(str(out / im["name"]), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(png, ss.render(scene, np.array(gt["K"]), R, t, TINY)[0])
    first = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    assert ss.main(["-o", str(out), "--views", "2", "--size", "160x120", "-q"]) == 0
    assert first == {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    assert not [p for p in out.iterdir() if p.suffix == ".tmp"]


def test_bad_size_is_a_usage_error(tmp_path, capsys):
    assert ss.main(["-o", str(tmp_path / "x"), "--size", "big"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--size" in err[0]


# ---- the committed sample set ------------------------------------------------------------


def _committed():
    gt = json.loads((SAMPLES / "ground_truth.json").read_text())
    K = np.array(gt["K"])
    cams = [(np.array(i["R"]), np.array(i["t"])) for i in gt["images"]]
    return gt, K, cams


def test_committed_ground_truth_is_the_generator_s():
    gt, K, cams = _committed()
    assert gt["image_size"] == [1024, 768]
    np.testing.assert_array_equal(K, ss.K_1024x768)
    poses = ss.camera_poses(np.random.default_rng([gt["seed"], 1]), len(cams))
    for (R, t), (R2, t2) in zip(cams, poses):
        np.testing.assert_allclose(R, R2, atol=1e-15)
        np.testing.assert_allclose(t, t2, atol=1e-15)
    for im in gt["images"]:
        assert cv2.imread(str(SAMPLES / im["name"])).shape == (768, 1024, 3)
    total = sum(p.stat().st_size for p in SAMPLES.iterdir())
    assert total < 8.5e6


@pytest.mark.slow
def test_committed_view_is_reproduced_by_the_generator():
    gt, K, cams = _committed()
    scene = ss.build_scene(gt["seed"])
    R, t = cams[0]
    image = ss.render(scene, K, R, t, tuple(gt["image_size"]))[0]
    png = cv2.cvtColor(cv2.imread(str(SAMPLES / gt["images"][0]["name"])), cv2.COLOR_BGR2RGB)
    # bit-identical on this machine; allow a few rounding flips on another numpy/OpenCV build
    diff = np.abs(image.astype(int) - png.astype(int))
    assert diff.max() <= 2 and (diff > 0).mean() < 1e-3


@pytest.mark.slow
def test_sift_finds_thousands_of_features_that_match_on_the_true_epipolar_geometry():
    gt, K, cams = _committed()
    sift = cv2.SIFT_create()
    feats = []
    for im in gt["images"]:
        grey = cv2.imread(str(SAMPLES / im["name"]), cv2.IMREAD_GRAYSCALE)
        kp, des = sift.detectAndCompute(grey, None)
        assert len(kp) > 2000, im["name"]
        feats.append((np.array([k.pt for k in kp]), des))
    P = [K @ np.hstack([R, t[:, None]]) for R, t in cams]
    matcher = cv2.BFMatcher()
    for a in range(len(P) - 1):
        b = a + 1
        knn = matcher.knnMatch(feats[a][1], feats[b][1], k=2)
        good = [m[0] for m in knn if m[0].distance < 0.8 * m[1].distance]
        assert len(good) > 300
        xa = np.c_[feats[a][0][[g.queryIdx for g in good]], np.ones(len(good))]
        xb = np.c_[feats[b][0][[g.trainIdx for g in good]], np.ones(len(good))]
        F = fundamental_from_cameras(P[a], P[b])  # x_b^T F x_a = 0
        Fxa, Ftxb = xa @ F.T, xb @ F
        sampson = np.abs(np.sum(xb * Fxa, 1)) / np.sqrt(
            Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2 + Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2
        )
        assert np.median(sampson) < 0.5, (a, b)
        assert np.mean(sampson < 1.0) > 0.6, (a, b)


@pytest.mark.slow
def test_pycolmap_recovers_the_ground_truth_K_from_the_sample_images(tmp_path):
    """An independent check of images and ground truth together: COLMAP's incremental mapper with
    a PINHOLE camera and the principal point refined registers every view and lands on K
    (measured: fx 900.03, fy 879.86, cx 530.72, cy 371.45; COLMAP's pixel origin is the corner
    of the top-left pixel, half a pixel from ours, hence the 1 px tolerance)."""
    pycolmap = pytest.importorskip("pycolmap")
    gt, K, cams = _committed()
    db = tmp_path / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    pycolmap.extract_features(db, SAMPLES, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader)
    pycolmap.match_exhaustive(db)
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_principal_point = True
    maps = pycolmap.incremental_mapping(db, SAMPLES, tmp_path, options=options)
    rec = max(maps.values(), key=lambda r: r.num_reg_images())
    assert rec.num_reg_images() == len(cams)
    (camera,) = rec.cameras.values()
    fx, fy, cx, cy = camera.params
    assert fx == pytest.approx(K[0, 0], rel=1e-3) and fy == pytest.approx(K[1, 1], rel=1e-3)
    assert abs(cx - K[0, 2]) < 1.0 and abs(cy - K[1, 2]) < 1.0
