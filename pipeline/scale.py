"""The scale and origin of the exported reconstruction.

Self-calibration fixes the reconstruction up to a similarity: its size is whatever the bundle
adjustment's gauge left (on the sample images the cameras span less than 0.001 units), which
breaks every tool with an absolute threshold (gaussian-splatting culls points nearer than 0.2,
nerfstudio's near planes, open3d voxel sizes). Before the exports, the reconstruction is moved by
a similarity ``X' = s (X - c)`` (no rotation), as COLMAP's ``Reconstruction::Normalize`` does:

- by default (:func:`normalising_similarity`): COLMAP's own normalisation, computed by pycolmap's
  ``Reconstruction.normalize`` on the registered cameras: ``c`` the mean camera centre and ``s``
  such that the box between the centres' 10th and 90th percentiles is about ``EXTENT = 10`` units
  across — the units are arbitrary, sized like COLMAP's;
- with a known distance between two camera centres (``--scale-distance IMG_A IMG_B METRES``,
  :func:`metric_similarity`): ``s`` makes that distance the given number of metres; the centre is
  the same.

Poses follow (``R' = R``, ``t' = s (t + R c)``), K and the distortion do not change, so every
reprojection is unchanged (:func:`apply_similarity`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.errors import UsageError

from pipeline.reconstruction import MetricReconstruction

#: the length, in output units, of the diagonal of the camera centres' 10-90 % box (COLMAP's
#: ``Normalize`` default extent)
EXTENT = 10.0
#: the percentiles of the camera centres that bound that box (COLMAP's p0, p1)
PERCENTILES = (0.1, 0.9)


def _percentile_box(C: np.ndarray, p0: float, p1: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (lo, hi) of (n, 3) coordinates at the percentiles p0, p1 (linear interpolation)."""
    lo, hi = np.quantile(np.asarray(C, float), [p0, p1], axis=0)
    return lo, hi


def normalising_similarity(rec: MetricReconstruction, extent: float = EXTENT,
                           percentiles: tuple[float, float] = PERCENTILES) -> tuple[float, np.ndarray]:
    """``(s, c)`` of COLMAP's normalisation, computed by COLMAP itself: ``Reconstruction.normalize``
    (pycolmap; ``use_images``, ``extent``, the percentiles) on the registered cameras' poses; its
    similarity has no rotation, so ``X' = s X + t`` is ``s (X - c)`` with ``c = -t / s``. With fewer
    than two registered cameras, or coincident centres, the points' percentile box is used (s makes
    its diagonal ``extent``, c its middle); if that is degenerate too, ``s = 1``."""
    from pipeline.writers import colmap_reconstruction

    if int(rec.registered.sum()) >= 2:
        sim = colmap_reconstruction(rec, points=False).normalize(
            fixed_scale=False, extent=float(extent), min_percentile=float(percentiles[0]),
            max_percentile=float(percentiles[1]), use_images=True)
        s = float(sim.scale)
        if np.isfinite(s) and s > 0 and np.allclose(np.asarray(sim.rotation.matrix()), np.eye(3), atol=1e-12):
            C = rec.centers()[rec.registered]
            if np.ptp(C, axis=0).max() > 0:
                return s, -np.asarray(sim.translation, float) / s
    if len(rec.points) < 2:
        return 1.0, np.zeros(3)
    lo, hi = _percentile_box(rec.points, *percentiles)
    diag = float(np.linalg.norm(hi - lo))
    return (extent / diag if diag > 0 and np.isfinite(diag) else 1.0), 0.5 * (lo + hi)


def check_scale_distance(scale_distance, names: list[str]) -> None:
    """Refuse a ``--scale-distance IMG_A IMG_B METRES`` that cannot work, before any work is done
    (SfmcalError, exit 2): the names must be two different images of the set (``names``), the
    distance positive. Whether both get registered is only known at the export
    (:func:`metric_similarity`)."""
    if not scale_distance:
        return
    a, b, metres = scale_distance
    if not (np.isfinite(float(metres)) and float(metres) > 0):
        raise UsageError(f"--scale-distance needs a positive distance in metres, got {metres}")
    for name in (a, b):
        if name not in names:
            raise UsageError(f"--scale-distance: {name!r} is not one of the images ({', '.join(names[:8])}"
                             f"{' …' if len(names) > 8 else ''}); give the file names of two of them")
    if a == b:
        raise UsageError("--scale-distance needs two different images")


def metric_similarity(rec: MetricReconstruction, name_a: str, name_b: str, metres: float
                      ) -> tuple[float, np.ndarray]:
    """``(s, c)`` that makes the distance between the centres of images ``name_a`` and ``name_b``
    ``metres`` long; c as :func:`normalising_similarity`. SfmcalError (exit 2) if a name is not a
    registered image, the distance is not positive or the two centres coincide."""
    if not (np.isfinite(metres) and metres > 0):
        raise UsageError(f"--scale-distance needs a positive distance in metres, got {metres}")
    C = rec.centers()
    idx = []
    for name in (name_a, name_b):
        hits = [i for i, n in enumerate(rec.image_names) if n == name and rec.registered[i]]
        if not hits:
            registered = [n for n, r in zip(rec.image_names, rec.registered) if r]
            raise UsageError(f"--scale-distance: {name!r} is not a registered image; give two of "
                             f"{', '.join(registered[:8])}{' …' if len(registered) > 8 else ''}")
        idx.append(hits[0])
    if idx[0] == idx[1]:
        raise UsageError("--scale-distance needs two different images")
    d = float(np.linalg.norm(C[idx[0]] - C[idx[1]]))
    if not d > 0:
        raise UsageError(f"--scale-distance: the centres of {name_a} and {name_b} coincide; choose two "
                         "images taken from different places")
    _, c = normalising_similarity(rec)
    return metres / d, c


def apply_similarity(rec: MetricReconstruction, s: float, c: np.ndarray) -> MetricReconstruction:
    """A copy of ``rec`` with ``X' = s (X - c)`` applied to points and camera centres (K, the
    distortion, the observations and the registration unchanged: reprojections are the same)."""
    c = np.asarray(c, float).reshape(3)
    t = s * (rec.t + np.einsum("nij,j->ni", rec.R, c))
    return replace(rec, R=rec.R.copy(), t=t, points=s * (rec.points - c))


def median_point_depth(rec: MetricReconstruction) -> float:
    """Median depth (z in the camera) of the observed points over their observations in
    registered images; NaN when there are none."""
    ok = rec.registered[rec.obs_image]
    if not ok.any():
        return float("nan")
    i, j = rec.obs_image[ok], rec.obs_point[ok]
    z = np.einsum("lj,lj->l", rec.R[i][:, 2, :], rec.points[j]) + rec.t[i][:, 2]
    return float(np.median(z))


def normalise(rec: MetricReconstruction, scale_distance=None) -> tuple[MetricReconstruction, dict]:
    """The reconstruction to export and the ``"units"`` document of calibration.json.

    scale_distance: None, or ``(IMG_A, IMG_B, METRES)``. The document: ``units`` ("metres" or
    "arbitrary"), ``description`` (one sentence), ``scale`` (s), ``origin`` (c, in the frame of the
    bundle adjustment), ``camera_extent`` (the diagonal of the centres' 10-90 %
    box after, percentiles interpolated),
    ``median_point_depth`` (after), and with a distance, the images and metres it came from.
    """
    if scale_distance:
        a, b, metres = scale_distance
        s, c = metric_similarity(rec, str(a), str(b), float(metres))
        desc = (f"metres: the distance between the camera centres of {a} and {b} was given as {float(metres):g} m "
                "(--scale-distance); origin at the mean camera centre")
        units = "metres"
    else:
        s, c = normalising_similarity(rec)
        desc = (f"arbitrary: self-calibration cannot measure size; centred on the mean camera centre and scaled "
                f"as COLMAP normalises (Reconstruction.normalize: the 10-90 % box of the camera centres about "
                f"{EXTENT:g} units across); "
                "give --scale-distance IMG_A IMG_B METRES for metres")
        units = "arbitrary"
    out = apply_similarity(rec, s, c)
    C = out.centers()[out.registered]
    lo, hi = _percentile_box(C, *PERCENTILES) if len(C) else (np.nan, np.nan)
    extent = float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
    doc = {"units": units, "description": desc, "scale": float(s), "origin": [float(v) for v in c],
           "camera_extent": extent, "median_point_depth": median_point_depth(out)}
    if scale_distance:
        doc["scale_distance"] = {"image_a": str(scale_distance[0]), "image_b": str(scale_distance[1]),
                                 "metres": float(scale_distance[2])}
    return out, doc
