"""The export stage: every 3D product of a run, written into the output folder.

:func:`export_reconstruction` applies the scale of :mod:`pipeline.scale`, then writes the files of
:mod:`pipeline.writers` (``sparse.ply``, ``cameras.ply``, the COLMAP project ``colmap/``),
``transforms.json`` and ``camera.yaml`` (:mod:`pipeline.interop`), the mesh (:mod:`pipeline.mesh`)
and, with ``--undistort``, :mod:`pipeline.undistort`. The writers are re-exported here for the
callers that knew them as ``pipeline.export.*``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sfmcal.errors import SfmcalError
from sfmcal.tasks import Speculative

from pipeline.layout import OutputDir
from pipeline.log import get_logger
from pipeline.reconstruction import MetricReconstruction
from pipeline.scale import normalise
from pipeline.writers import (  # noqa: F401  (re-exported)
    COLMAP_PIXEL_OFFSET,
    Opener,
    atomic_open,
    camera_frusta,
    colmap_camera,
    colmap_files,
    colmap_reconstruction,
    link_images,
    read_colmap_model,
    write_cameras_ply,
    write_colmap_model,
    write_colmap_text,
    write_sparse_ply,
)

__all__ = ["COLMAP_IMAGES", "COLMAP_MODEL", "COLMAP_PIXEL_OFFSET", "Opener", "atomic_open", "camera_frusta",
           "colmap_camera", "colmap_files", "colmap_reconstruction", "export_reconstruction", "Exports", "link_images",
           "mesh_of_run",
           "read_colmap_model",
           "write_cameras_ply", "write_colmap_model", "write_colmap_text", "write_exports", "write_sparse_ply"]

log = get_logger("export")

# --------------------------------------------------------------------------- the export stage
#: where the COLMAP project goes inside OUT: the model in sparse/0, the images beside it
COLMAP_MODEL = "colmap/sparse/0"
COLMAP_IMAGES = "colmap/images"


def write_exports(out: OutputDir, rec: MetricReconstruction, mesh: str = "poisson", *, image_dir=None,
                  colmap_text: bool = False, undistort: bool = False, built_mesh: Speculative | None = None) -> dict[str, str]:
    """Write every 3D product of a run into the output folder ``out`` (a
    :class:`pipeline.layout.OutputDir`; each file recorded in its manifest):

    - ``sparse.ply``, ``cameras.ply``;
    - ``colmap/sparse/0/`` (the model through pycolmap, binary or with ``colmap_text`` text) and,
      when ``image_dir`` (the input images' folder) is given, ``colmap/images/`` linking them: a
      COLMAP project that gaussian-splatting's ``train.py -s OUT/colmap`` and nerfstudio open;
    - ``transforms.json`` (nerfstudio) and ``camera.yaml`` (OpenCV), :mod:`pipeline.interop`;
    - unless ``mesh == "none"``, ``mesh.ply`` + ``mesh.obj``; a mesh that cannot be built (too few
      points) is skipped with a warning — the other products are still worth having;
    - with ``undistort`` (and ``image_dir``), ``undistorted/`` (:mod:`pipeline.undistort`).

    ``built_mesh``: the mesh of ``rec`` being built already (:func:`mesh_of_run` in the run's
    background, :meth:`pipeline.parallel.Executor.background`: its ``result()``), or None to build it here.
    ``rec`` is exported as given (the stage scales it first, :mod:`pipeline.scale`). Returns
    ``{product: path relative to out}`` of what was written. ``calibration.json`` and
    ``report.html`` are not written here.
    """
    from pipeline.interop import write_camera_yaml, write_transforms_json
    from pipeline.mesh import build_mesh, write_mesh

    opener = out.atomic_write
    written = {
        "sparse_ply": write_sparse_ply(out.sparse_ply, rec, opener=opener),
        "cameras_ply": write_cameras_ply(out.cameras_ply, rec, opener=opener),
        "colmap_model": write_colmap_model(out.path / COLMAP_MODEL, rec, text=colmap_text, opener=opener),
    }
    names = [n for n, r in zip(rec.image_names, rec.registered) if r]
    if image_dir is not None:
        written["colmap_images"], how = link_images(out.path / COLMAP_IMAGES, names, image_dir, out=out)
        log.debug(f"export: {len(names)} images in {COLMAP_IMAGES} ({how})")
    written["transforms_json"] = write_transforms_json(out.path / "transforms.json", rec, opener=opener,
                                                       image_folder=COLMAP_IMAGES)
    written["camera_yaml"] = write_camera_yaml(out.path / "camera.yaml", rec, opener=opener)
    if mesh != "none":
        try:
            m = built_mesh.result() if built_mesh is not None else build_mesh(rec, mesh)
        except SfmcalError as err:
            log.warning(f"no mesh written: {err}")
        else:
            write_mesh(out.mesh_ply, out.mesh_obj, m, opener=opener)
            written["mesh_ply"], written["mesh_obj"] = out.mesh_ply, out.mesh_obj
    if undistort:
        if image_dir is None:
            log.warning("--undistort: the input images' folder is not known; no undistorted images written")
        else:
            from pipeline.undistort import write_undistorted
            # the model and the links of this run, where they are until the run commits (staging)
            written["undistorted"] = write_undistorted(out, out.location(COLMAP_MODEL), out.location(COLMAP_IMAGES))
    log.info(f"export: {rec.n_points} points, {int(rec.registered.sum())} cameras"
             + (", mesh" if "mesh_ply" in written else "") + f" in {out.path}")
    return {k: Path(v).absolute().relative_to(out.path).as_posix() for k, v in written.items()}


@dataclass
class Exports:
    """The export stage's product: files ``{product: path relative to OUT}`` of what was written
    (:func:`write_exports`); units: calibration.json's ``units`` (:func:`pipeline.scale.normalise`);
    reconstruction: the MetricReconstruction as exported (moved and scaled by that similarity)."""

    files: dict[str, str]
    units: dict
    reconstruction: MetricReconstruction


def mesh_of_run(rec: MetricReconstruction, method: str, scale_distance: tuple | None):
    """The mesh (:func:`pipeline.mesh.build_mesh`, ``trimesh.Trimesh``) of the metric
    reconstruction ``rec`` as :func:`export_reconstruction` exports it: moved and scaled by
    :func:`pipeline.scale.normalise` (the same function on the same inputs) first. What the run
    builds in its background while it checks the result (:func:`pipeline.run.export_stage`)."""
    from pipeline.mesh import build_mesh

    return build_mesh(normalise(rec, scale_distance)[0], method)


def export_reconstruction(out: OutputDir, rec: MetricReconstruction, image_dir: Path | None, *,
                          mesh: str = "poisson", scale_distance: tuple | None = None, colmap_text: bool = False,
                          undistort: bool = False, built_mesh: Speculative | None = None) -> Exports:
    """The export stage: ``rec`` moved by the similarity of :func:`pipeline.scale.normalise`
    (``scale_distance``: ``(IMG_A, IMG_B, METRES)`` or None), then :func:`write_exports` into ``out``
    (image_dir: the input images' folder, or a file in it; None: no ``colmap/images``; built_mesh:
    :func:`mesh_of_run` of the same arguments, started already, or None)."""
    rec, units = normalise(rec, scale_distance)
    log.info(f"export: units {units['units']} (x{units['scale']:.4g}); camera extent {units['camera_extent']:.3g}, "
             f"median point depth {units['median_point_depth']:.3g}")
    if image_dir is not None and Path(image_dir).is_file():
        image_dir = Path(image_dir).parent
    files = write_exports(out, rec, mesh, image_dir=image_dir, colmap_text=colmap_text, undistort=undistort,
                          built_mesh=built_mesh)
    return Exports(files, units, rec)
