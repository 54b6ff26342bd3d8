"""Ground-truth readers, on the real shared datasets and on synthetic folders."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.datasets import GroundTruth, load_ground_truth
from pipeline.errors import EXIT_INPUT, exit_code
from sfmcal.errors import SfmcalError
from sfmcal.linalg import fundamental_from_cameras

DATASETS = (Path(__file__).resolve().parent.parent.parent / "shared" / "datasets").resolve()
needs_data = pytest.mark.skipif(not (DATASETS / "fountain-P11").is_dir(),
                                reason="../shared/datasets not present")


# --------------------------------------------------------------------------------------------
# real datasets

@needs_data
def test_fountain_K_is_the_published_K_rescaled_to_1024x683():
    gt = load_ground_truth(DATASETS / "fountain-P11")
    assert gt.source == "strecha"
    assert gt.image_size == (1024, 683)
    assert len(gt.image_names) == 11 and gt.image_names[0] == "0000.jpg"
    # Strecha et al.'s K of the 3072x2048 originals, rescaled per axis with the pixel-centre
    # convention x' = (x + 0.5) s - 0.5 (README of ../shared/datasets)
    sx, sy = 1024 / 3072, 683 / 2048
    expect = np.array([[2759.48 * sx, 0, (1520.69 + 0.5) * sx - 0.5],
                       [0, 2764.16 * sy, (1006.81 + 0.5) * sy - 0.5],
                       [0, 0, 1]])
    np.testing.assert_allclose(gt.K, expect, atol=2e-3)


@needs_data
def test_strecha_poses_are_world_to_camera_rotations_with_centres():
    gt = load_ground_truth(DATASETS / "fountain-P11")
    np.testing.assert_allclose(gt.R @ np.transpose(gt.R, (0, 2, 1)),
                               np.broadcast_to(np.eye(3), gt.R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(gt.R), 1.0, atol=1e-5)
    # the file's 8th line is the centre C: compare directly with the text
    lines = (DATASETS / "fountain-P11" / "gt" / "0004.jpg.camera").read_text().splitlines()
    C = np.array(lines[7].split(), float)
    R_c2w = np.array(" ".join(lines[4:7]).split(), float).reshape(3, 3)
    np.testing.assert_allclose(gt.centers[4], C, atol=1e-9)
    np.testing.assert_allclose(gt.R[4], R_c2w.T, atol=1e-12)
    np.testing.assert_allclose(-gt.R[4].T @ gt.t[4], C, atol=1e-4)  # R rounded to 6 digits


@needs_data
def test_herz_jesus_same_camera_as_fountain():
    a = load_ground_truth(DATASETS / "fountain-P11")
    b = load_ground_truth(DATASETS / "Herz-Jesus-P8")
    assert len(b.image_names) == 8 and b.image_size == (1024, 683)
    np.testing.assert_allclose(b.K, a.K, atol=1e-3)


@needs_data
def test_templering_layout_and_K():
    gt = load_ground_truth(DATASETS / "templeRing")
    assert gt.source == "middlebury"
    assert gt.image_size == (640, 480)
    assert len(gt.image_names) == 19
    assert gt.image_names[0] == "templeR0013.png" and gt.image_names[-1] == "templeR0031.png"
    np.testing.assert_allclose(gt.K, [[1520.4, 0, 302.32], [0, 1525.9, 246.87], [0, 0, 1]])
    # the object's bounding box (templeRing/README.txt) projects inside the images
    lo = np.array([-0.023121, -0.038009, -0.091940])
    hi = np.array([0.078626, 0.121636, -0.017395])
    centre = np.append(0.5 * (lo + hi), 1.0)
    x = gt.projection_matrices() @ centre
    uv = x[:, :2] / x[:, 2:]
    assert np.all((uv > 0) & (uv < [640, 480]))


def _sift_matches(img_a: Path, img_b: Path) -> tuple[np.ndarray, np.ndarray]:
    """SIFT + Lowe's ratio test (0.75): ``(m, 2)`` pixel coordinates in A and in B."""
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(cv2.imread(str(img_a), cv2.IMREAD_GRAYSCALE), None)
    kb, db = sift.detectAndCompute(cv2.imread(str(img_b), cv2.IMREAD_GRAYSCALE), None)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in knn if m.distance < 0.75 * n.distance]
    xa = np.array([ka[m.queryIdx].pt for m in good])
    xb = np.array([kb[m.trainIdx].pt for m in good])
    return xa, xb


def _sampson_px(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """First-order geometric distance sqrt(Sampson error) of ``x_bᵀ F x_a = 0``, ``(m,)``."""
    ha = np.c_[xa, np.ones(len(xa))]
    hb = np.c_[xb, np.ones(len(xb))]
    Fa = ha @ F.T          # F x_a
    Fb = hb @ F            # Fᵀ x_b
    num = np.einsum("ni,ni->n", hb, Fa) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2
    return np.sqrt(num / den)


@needs_data
def test_fountain_ground_truth_epipolar_geometry_fits_sift_matches():
    gt = load_ground_truth(DATASETS / "fountain-P11")
    i, j = gt.image_names.index("0004.jpg"), gt.image_names.index("0005.jpg")
    xa, xb = _sift_matches(DATASETS / "fountain-P11" / "images" / "0004.jpg",
                           DATASETS / "fountain-P11" / "images" / "0005.jpg")
    assert len(xa) > 500
    P = gt.projection_matrices()
    F = fundamental_from_cameras(P[i], P[j])
    med = np.median(_sampson_px(F, xa, xb))
    assert med < 0.1, med  # README: 0.05 px; measured 0.056 px (1250 matches)
    # the other convention (R of the file used as world-to-camera) is far off: the test can fail
    R_wrong = np.transpose(gt.R, (0, 2, 1))
    t_wrong = -np.einsum("nij,nj->ni", R_wrong, gt.centers)
    P_wrong = gt.K @ np.concatenate([R_wrong, t_wrong[:, :, None]], axis=2)
    F_wrong = fundamental_from_cameras(P_wrong[i], P_wrong[j])
    assert np.median(_sampson_px(F_wrong, xa, xb)) > 5.0


@needs_data
def test_templering_ground_truth_epipolar_geometry_fits_sift_matches():
    gt = load_ground_truth(DATASETS / "templeRing")
    i, j = 0, 1
    d = DATASETS / "templeRing" / "images"
    xa, xb = _sift_matches(d / gt.image_names[i], d / gt.image_names[j])
    assert len(xa) > 50
    P = gt.projection_matrices()
    med = np.median(_sampson_px(fundamental_from_cameras(P[i], P[j]), xa, xb))
    assert med < 0.2, med  # measured 0.073 px (455 matches)


# --------------------------------------------------------------------------------------------
# synthetic folders

def _write_images(d: Path, names: list[str], size=(64, 48)) -> None:
    (d / "images").mkdir(parents=True, exist_ok=True)
    for n in names:
        cv2.imwrite(str(d / "images" / n), np.zeros((size[1], size[0], 3), np.uint8))


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    Q, R = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    Q = Q * np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]
    Q[np.linalg.det(Q) < 0] *= -1
    return Q


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_model_round_trips_with_half_pixel_shift(tmp_path, binary):
    import pycolmap

    rng = np.random.default_rng(1)
    names = [f"im{i:02d}.png" for i in range(4)]
    _write_images(tmp_path, names, size=(64, 48))
    rec = pycolmap.Reconstruction()
    params = [70.0, 72.0, 33.25, 23.5]  # fx fy cx cy in COLMAP's convention
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="PINHOLE", width=64,
                                                    height=48, params=params))
    R = _random_rotations(rng, 4)
    t = rng.normal(size=(4, 3))
    for k, n in enumerate(names):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, camera_id=1, image_id=k + 1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(R[k]), t[k]))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (rec.write_binary if binary else rec.write_text)(str(model))
    gt = load_ground_truth(tmp_path)
    assert gt.source == "colmap"
    assert gt.image_names == names and gt.image_size == (64, 48)
    np.testing.assert_allclose(gt.K, [[70, 0, 32.75], [0, 72, 23.0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(gt.R, R, atol=1e-9)
    np.testing.assert_allclose(gt.t, t, atol=1e-9)
    np.testing.assert_allclose(gt.centers, -np.einsum("nji,nj->ni", R, t), atol=1e-9)


def test_K_txt_gives_intrinsics_only(tmp_path):
    _write_images(tmp_path, ["a.jpg", "b.JPG"], size=(80, 60))
    (tmp_path / "K.txt").write_text("# fx s cx\n100 0 39.5\n0 101 29.5\n0 0 1\n")
    gt = load_ground_truth(tmp_path)
    assert isinstance(gt, GroundTruth) and gt.source == "K.txt"
    assert gt.image_names == ["a.jpg", "b.JPG"] and gt.image_size == (80, 60)
    assert gt.R is None and not gt.has_poses
    np.testing.assert_array_equal(gt.K, [[100, 0, 39.5], [0, 101, 29.5], [0, 0, 1]])


def _strecha_file(K, R_c2w, C, size) -> str:
    rows = [K[0], K[1], K[2], [0, 0, 0], R_c2w[0], R_c2w[1], R_c2w[2], C, size]
    return "\n".join(" ".join(f"{v:.10g}" for v in r) for r in rows) + "\n"


def _strecha_folder(d: Path, Ks, size=(64, 48), file_size=None) -> None:
    names = [f"{i:04d}.jpg" for i in range(len(Ks))]
    _write_images(d, names, size)
    (d / "gt").mkdir()
    for n, K in zip(names, Ks):
        (d / "gt" / f"{n}.camera").write_text(
            _strecha_file(K, np.eye(3), [0, 0, 0], file_size or size))


def test_strecha_synthetic_folder_reads(tmp_path):
    K = np.array([[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    _strecha_folder(tmp_path, [K, K, K])
    gt = load_ground_truth(tmp_path)
    assert gt.image_names == ["0000.jpg", "0001.jpg", "0002.jpg"]
    np.testing.assert_allclose(gt.K, K)


def test_different_K_per_view_is_refused(tmp_path):
    K = np.array([[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    K2 = K.copy()
    K2[0, 0] = 55
    _strecha_folder(tmp_path, [K, K2])
    with pytest.raises(SfmcalError, match="different K") as e:
        load_ground_truth(tmp_path)
    assert exit_code(e.value) == EXIT_INPUT


def test_ground_truth_for_other_image_size_is_refused(tmp_path):
    K = np.array([[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    _strecha_folder(tmp_path, [K, K], size=(64, 48), file_size=(128, 96))
    with pytest.raises(SfmcalError, match="size") as e:
        load_ground_truth(tmp_path)
    assert exit_code(e.value) == EXIT_INPUT


def test_middlebury_naming_a_missing_image_is_refused(tmp_path):
    _write_images(tmp_path, ["a.png"], size=(64, 48))
    line = "50 0 31.5 0 51 23.5 0 0 1 1 0 0 0 1 0 0 0 1 0 0 1"
    (tmp_path / "x_par.txt").write_text(f"2\na.png {line}\nb.png {line}\n")
    with pytest.raises(SfmcalError, match="missing") as e:
        load_ground_truth(tmp_path)
    assert exit_code(e.value) == EXIT_INPUT


def test_folder_without_ground_truth_is_refused(tmp_path):
    _write_images(tmp_path, ["a.png"])
    with pytest.raises(SfmcalError, match="no ground truth") as e:
        load_ground_truth(tmp_path)
    assert exit_code(e.value) == EXIT_INPUT
    with pytest.raises(SfmcalError, match="images/") as e:
        load_ground_truth(tmp_path / "images")
    with pytest.raises(SfmcalError, match="does not exist"):
        load_ground_truth(tmp_path / "nope")


def test_hand_written_colmap_text_model_without_rigs_or_frames(tmp_path):
    """The three-file text format that `sfmcal run` exports to ``colmap/`` (no rigs/frames)."""
    _write_images(tmp_path, ["a.png", "b.png"], size=(64, 48))
    m = tmp_path / "colmap"
    m.mkdir()
    (m / "cameras.txt").write_text("# id model w h params\n1 PINHOLE 64 48 70 72 32 24\n")
    q = np.sqrt(0.5)  # (w, x, y, z): 90 degrees about y
    (m / "images.txt").write_text(f"1 1 0 0 0 0 0 1 1 a.png\n\n2 {q} 0 {q} 0 1 0 0 1 b.png\n\n")
    (m / "points3D.txt").write_text("")
    gt = load_ground_truth(tmp_path)
    assert gt.source == "colmap" and gt.image_names == ["a.png", "b.png"]
    np.testing.assert_allclose(gt.K, [[70, 0, 31.5], [0, 72, 23.5], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(gt.R[1], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(gt.t, [[0, 0, 1], [1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(gt.centers, [[0, 0, -1], [0, 0, -1]], atol=1e-12)
