"""Images stage: formats, ordering, downscaling with the pixel-centre convention, bad input."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.images import ImageSet, load_images, working_size
from pipeline.errors import EXIT_INPUT, EXIT_TOO_LITTLE_DATA, exit_code
from sfmcal.errors import SfmcalError

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"


# ----------------------------------------------------------------------------- synthetic images
# (also imported by test_features_matching.py and test_cli.py)


def make_texture(rng: np.random.Generator, w: int = 640, h: int = 480) -> np.ndarray:
    """A (h, w, 3) uint8 texture with blobs at several scales, rich enough for SIFT."""
    img = np.zeros((h, w), np.float32)
    for cell, weight in ((4, 0.5), (12, 1.0), (40, 1.0)):
        small = rng.random((h // cell + 2, w // cell + 2)).astype(np.float32)
        img += weight * cv2.resize(small, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_CUBIC)[
            cell : cell + h, cell : cell + w
        ]
    img = (img - img.min()) / (img.max() - img.min())
    grey = (255 * img).astype(np.uint8)
    tint = rng.random(3) * 0.5 + 0.5
    return np.clip(grey[:, :, None] * tint[None, None, :], 0, 255).astype(np.uint8)


def random_homography(rng: np.random.Generator, w: int, h: int, shift: float = 30.0) -> np.ndarray:
    """(3, 3) H moving the image corners by up to ``shift`` px (a mild perspective change)."""
    src = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float32)
    dst = src + rng.uniform(-shift, shift, size=(4, 2)).astype(np.float32)
    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def write_views(
    folder: Path, n: int = 3, seed: int = 0, w: int = 640, h: int = 480, ext: str = ".png"
) -> list[np.ndarray]:
    """Write ``n`` views of one texture warped by known homographies; return H_k (view0 -> view k)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    base = make_texture(rng, w + 80, h + 80)
    hs = []
    for k in range(n):
        H = np.eye(3) if k == 0 else random_homography(rng, w, h)
        crop = np.array([[1, 0, 40], [0, 1, 40], [0, 0, 1]], float)  # view 0 = central crop
        img = cv2.warpPerspective(base, H @ np.linalg.inv(crop), (w, h), flags=cv2.INTER_LINEAR)
        assert cv2.imwrite(str(folder / f"view{k}{ext}"), img)
        hs.append(H)
    return hs


def copy_dataset_images(dataset: str, names: tuple[str, ...], dest: Path) -> Path:
    """Copy a few images of ``../shared/datasets/<dataset>/images`` to ``dest``; skip if absent."""
    src = DATASETS / dataset / "images"
    if not src.is_dir():
        pytest.skip("../shared/datasets not present")
    dest.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy(src / name, dest / name)
    return dest


# ----------------------------------------------------------------------------- loading


def test_formats_any_case_unicode_folder_and_natural_order(tmp_path):
    folder = tmp_path / "fotos ü 写真"
    folder.mkdir()
    rng = np.random.default_rng(1)
    names = ["img10.JPG", "img2.png", "img1.TIFF", "img3.jpeg", "img4.Tif"]
    imgs = {}
    for name in names:
        img = make_texture(rng, 120, 90)
        ok, buf = cv2.imencode(Path(name).suffix.lower(), img)
        assert ok
        (folder / name).write_bytes(buf.tobytes())  # cv2.imwrite cannot write unicode paths
        imgs[name] = img
    (folder / "notes.txt").write_text("not an image")
    (folder / "sub.png").mkdir()  # a folder with an image-like name is ignored
    ims = load_images(folder)
    assert ims.names == ["img1.TIFF", "img2.png", "img3.jpeg", "img4.Tif", "img10.JPG"]
    assert ims.original_size == (120, 90) and ims.size == (120, 90) and ims.scale == (1.0, 1.0)
    assert len(ims.colour) == len(ims.grey) == 5
    # lossless formats decode to exactly what was written (RGB order in the ImageSet)
    assert np.array_equal(ims.colour[0], cv2.cvtColor(imgs["img1.TIFF"], cv2.COLOR_BGR2RGB))
    assert np.array_equal(ims.colour[1], cv2.cvtColor(imgs["img2.png"], cv2.COLOR_BGR2RGB))
    assert ims.grey[1].shape == (90, 120) and ims.grey[1].dtype == np.uint8
    assert len(set(ims.file_hashes)) == 5


def test_working_size_and_scale():
    assert working_size((1024, 683), 1600) == (1024, 683)
    assert working_size((3072, 2048), 1600) == (1600, 1067)
    assert working_size((2048, 3072), 1600) == (1067, 1600)


@pytest.mark.parametrize("max_size", [400, 300, 533])
def test_downscale_keeps_pixel_centre_convention(tmp_path, max_size):
    """A Gaussian blob at a known original position lands where to_working says (INTER_AREA)."""
    w, h = 800, 600
    x0, y0 = 401.3, 203.7
    yy, xx = np.mgrid[0:h, 0:w]
    blob = np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 6.0**2))
    rng = np.random.default_rng(2)
    for k in range(3):
        img = (200 * blob + rng.integers(0, 2, (h, w))).astype(np.uint8)  # distinct files
        cv2.imwrite(str(tmp_path / f"b{k}.png"), np.dstack([img] * 3))
    ims = load_images(tmp_path, max_size=max_size)
    sx = max_size / 800
    assert ims.size == (max_size, round(600 * sx)) and ims.original_size == (w, h)
    assert np.allclose(ims.scale, (sx, round(600 * sx) / 600))
    g = ims.grey[0].astype(float)
    g = np.where(g > 20, g, 0.0)
    Y, X = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
    centroid = np.array([(g * X).sum() / g.sum(), (g * Y).sum() / g.sum()])
    expected = ims.to_working(np.array([x0, y0]))
    assert np.allclose(expected, (np.array([x0, y0]) + 0.5) * ims.scale - 0.5)
    assert np.abs(centroid - expected).max() < 0.05
    assert np.allclose(ims.to_original(expected), [x0, y0])


def test_K_to_original_matches_point_mapping():
    ims = ImageSet([], [], [], (3000, 2000), (1600, 1067), (1600 / 3000, 1067 / 2000), [])
    K_o = np.array([[2400.0, 1.5, 1510.0], [0.0, 2380.0, 990.0], [0.0, 0.0, 1.0]])
    K_w = ims.K_to_working(K_o)
    assert np.allclose(ims.K_to_original(K_w), K_o)
    assert K_w[2, 2] == 1.0 and K_w[1, 0] == 0 and K_w[2, 0] == 0 and K_w[2, 1] == 0
    X = np.random.default_rng(3).normal(size=(50, 3)) + [0, 0, 6]
    x_o = (X @ K_o.T)[:, :2] / X[:, 2:]
    x_w = (X @ K_w.T)[:, :2] / X[:, 2:]
    assert np.allclose(ims.to_working(x_o), x_w)
    assert np.allclose(ims.to_original(x_w), x_o)


# ----------------------------------------------------------------------------- bad input


def _err(fn, *args, **kw) -> SfmcalError:
    with pytest.raises(SfmcalError) as info:
        fn(*args, **kw)
    assert "\n" not in str(info.value)
    return info.value


def test_missing_folder_and_file_instead_of_folder(tmp_path):
    e = _err(load_images, tmp_path / "nope")
    assert exit_code(e) == EXIT_INPUT and "does not exist" in str(e)
    f = tmp_path / "a.jpg"
    f.write_bytes(b"x")
    e = _err(load_images, f)
    assert exit_code(e) == EXIT_INPUT and "not a folder" in str(e)


def test_empty_folder_and_folder_without_images(tmp_path):
    e = _err(load_images, tmp_path)
    assert exit_code(e) == EXIT_INPUT and "no images" in str(e)
    (tmp_path / "readme.txt").write_text("hello")
    e = _err(load_images, tmp_path)
    assert exit_code(e) == EXIT_INPUT and "readme.txt" in str(e)


def test_fewer_than_three_images(tmp_path):
    write_views(tmp_path, n=2)
    e = _err(load_images, tmp_path)
    assert exit_code(e) == EXIT_TOO_LITTLE_DATA and "only 2 usable images" in str(e)


def test_corrupt_files_are_skipped_with_a_warning_naming_them(tmp_path, caplog):
    write_views(tmp_path, n=3)
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    (tmp_path / "empty.png").write_bytes(b"")
    with caplog.at_level(logging.WARNING, logger="sfmcal"):
        ims = load_images(tmp_path)
    assert ims.names == ["view0.png", "view1.png", "view2.png"]
    assert {n for n, _ in ims.skipped} == {"broken.jpg", "empty.png"}
    warned = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert "broken.jpg" in warned and "empty.png" in warned


def test_too_few_left_after_corrupt_files(tmp_path):
    write_views(tmp_path, n=2)
    (tmp_path / "broken.jpg").write_bytes(b"garbage")
    e = _err(load_images, tmp_path)
    assert exit_code(e) == EXIT_TOO_LITTLE_DATA and "broken.jpg" in str(e)


def test_images_of_different_sizes_name_the_odd_ones(tmp_path):
    write_views(tmp_path, n=3)
    cv2.imwrite(str(tmp_path / "odd.png"), make_texture(np.random.default_rng(5), 320, 240))
    e = _err(load_images, tmp_path)
    assert exit_code(e) == EXIT_INPUT
    assert "odd.png (320x240)" in str(e) and "640x480" in str(e) and "view1" not in str(e)
    assert "90 degrees" not in str(e)
    (tmp_path / "odd.png").unlink()
    cv2.imwrite(str(tmp_path / "turned.png"), cv2.rotate(cv2.imread(str(tmp_path / "view1.png")), cv2.ROTATE_90_CLOCKWISE))
    e = _err(load_images, tmp_path)
    assert exit_code(e) == EXIT_INPUT and "turned.png (480x640)" in str(e) and "90 degrees" in str(e)


def test_exact_duplicates_dropped_with_warning(tmp_path, caplog):
    write_views(tmp_path, n=3)
    shutil.copy(tmp_path / "view1.png", tmp_path / "view1_copy.png")
    # same pixels in another format is a duplicate too
    cv2.imwrite(str(tmp_path / "view2.tif"), cv2.imread(str(tmp_path / "view2.png")))
    with caplog.at_level(logging.WARNING, logger="sfmcal"):
        ims = load_images(tmp_path)
    assert ims.names == ["view0.png", "view1.png", "view2.png"]
    warned = " ".join(r.getMessage() for r in caplog.records)
    assert "view1_copy.png" in warned and "view2.tif" in warned and "duplicate" in warned


def test_duplicates_leaving_too_few(tmp_path):
    write_views(tmp_path, n=2)
    shutil.copy(tmp_path / "view1.png", tmp_path / "view1_copy.png")
    e = _err(load_images, tmp_path)
    assert exit_code(e) == EXIT_TOO_LITTLE_DATA and "view1_copy.png" in str(e)


@pytest.mark.slow
def test_fountain_images_load_at_working_size(tmp_path):
    folder = copy_dataset_images("fountain-P11", ("0000.jpg", "0001.jpg", "0002.jpg"), tmp_path)
    ims = load_images(folder, max_size=512)
    assert ims.original_size == (1024, 683) and ims.size == (512, 342)
    assert np.allclose(ims.scale, (0.5, 342 / 683))
