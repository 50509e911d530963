"""The data layer: dataset readers with one interface, the synthetic world, pairs and caches.

Readers (each returns a list of :class:`Sequence`): :func:`read_eth3d` (also reads jaxglue's
synthetic world), :func:`read_tum`, :func:`read_interiornet`, :func:`read_euroc_sequence` (no depth); homography pairs:
:func:`read_hpatches`, :func:`random_pairs_from_folder`. See ``data_specs/`` for the layouts.
"""

from jaxglue.data.common import DataError, Frame, ImuData, Sequence, estimate_gravity
from jaxglue.data.euroc import read_euroc_sequence
from jaxglue.data.homography import HomographyDataset, read_hpatches, random_pairs_from_folder
from jaxglue.data.interiornet import read_interiornet
from jaxglue.data.tum_format import read_eth3d, read_tum

__all__ = ["DataError", "Frame", "ImuData", "Sequence", "estimate_gravity", "HomographyDataset",
           "read_hpatches", "random_pairs_from_folder", "read_interiornet", "read_eth3d", "read_tum", "read_euroc_sequence"]
