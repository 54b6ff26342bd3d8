"""Bad input through the CLI: a camera that only rotated, and a planar scene (issue 6 item 3).

Both relate the views by homographies (no fundamental matrix, Lemma 1 of the seed), so the run
must stop at the two-view stage with one line and exit code 6, writing no calibration."""

import cv2
import numpy as np
import pytest

from pipeline.cli import main


def texture(rng, w=900, h=700):
    img = rng.integers(0, 255, size=(h // 8, w // 8, 3)).astype(np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(300):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(3, 25)), c, -1)
    return cv2.GaussianBlur(img, (3, 3), 0)


def write_views(folder, homographies, rng):
    folder.mkdir()
    base = texture(rng)
    for k, H in enumerate(homographies):
        view = cv2.warpPerspective(base, H, (640, 480), flags=cv2.INTER_LINEAR)
        cv2.imwrite(str(folder / f"v{k}.png"), view)


def rotation(axis, angle):
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * angle)[0]


K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
SHIFT = np.array([[1, 0, 130], [0, 1, 110], [0, 0, 1.0]])  # the 640x480 view inside the 900x700 texture


def pure_rotations():
    return [np.linalg.inv(SHIFT) @ np.eye(3)] + [
        K @ rotation(a, 0.06) @ np.linalg.inv(K) @ np.linalg.inv(SHIFT) for a in ([0, 1, 0.1], [1, 0.2, 0], [0.5, 1, 0.3])]


def planar_motions():
    n, d = np.array([0.1, -0.2, 1.0]), 4.0  # the plane n.X = d, seen by cameras that translate and turn
    out = []
    for k, (ax, t) in enumerate([([0, 1, 0], [0, 0, 0]), ([0, 1, 0.2], [0.3, 0, 0]), ([1, 0, 0], [0, 0.3, 0.1]),
                                  ([0.3, 1, 0], [-0.3, 0.1, 0])]):
        R = rotation(ax, 0.05 * k) if k else np.eye(3)
        H = K @ (R + np.outer(t, n) / d) @ np.linalg.inv(K)
        out.append(H @ np.linalg.inv(SHIFT))
    return out


@pytest.mark.parametrize("motions", [pure_rotations, planar_motions], ids=["camera only rotated", "planar scene"])
def test_homography_only_views_end_in_one_line_and_exit_6(tmp_path, capsys, motions):
    write_views(tmp_path / "imgs", motions(), np.random.default_rng(3))
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path / "imgs"), "-o", str(tmp_path / "out"), "-q"])
    assert e.value.code == 6
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("sfmcal: error:")]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err)
    assert "rotat" in errors[0] or "planar" in errors[0]
    assert not (tmp_path / "out" / "calibration.json").exists()
