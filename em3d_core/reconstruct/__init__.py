"""The reconstruction: one raw frame and its camera file in; absolute depth, normals and per-object
surface index out (:func:`reconstruct`), written by :func:`save_result`.

The pipeline (:mod:`~em3d_core.reconstruct.pipeline`) reads as the paper's stages (Fig. S12), one module
each: :mod:`~.polarimetry`, :mod:`~.cue`, :mod:`~.segmentation`, :mod:`~.completion`, :mod:`~.azimuth`,
:mod:`~.surface_index`, :mod:`~.integration`, :mod:`~.material`; :mod:`~.grid` holds the grids' geometry
they share, :mod:`~.result` what comes out, :mod:`~.output` the files. The numerics the stages call
live in the modules of :mod:`em3d_core` (``cepstrum``, ``sfp``, ``polarization_depth``, ``integration``...).
"""
from em3d_core.reconstruct.inputs import check_frame
from em3d_core.reconstruct.integration import integrate_paper
from em3d_core.reconstruct.output import OUTPUT_FILES, save_result
from em3d_core.reconstruct.pipeline import reconstruct
from em3d_core.reconstruct.result import STAGES, ReconstructionResult, SegmentResult

__all__ = ["OUTPUT_FILES", "STAGES", "ReconstructionResult", "SegmentResult", "check_frame", "integrate_paper",
           "reconstruct", "save_result"]
