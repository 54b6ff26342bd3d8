"""The choices of a run's settings that more than one module checks, in one place below them all
(and light: the CLI reads them at start-up, before the modules that implement them are loaded).

The self-calibration methods are the library's: :data:`sfmcal.calibrate.METHODS`.
"""

from __future__ import annotations

#: the choices of ``--mesh`` (the first is the default): built by :func:`pipeline.mesh.build_mesh`
#: ("none": no mesh), validated by :class:`pipeline.run.PipelineConfig` and the CLI
MESHES = ("poisson", "bpa", "none")
