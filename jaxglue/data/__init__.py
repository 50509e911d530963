"""The data layer: dataset readers with one interface, the synthetic world, pairs and caches."""

from jaxglue.data.common import DataError, Frame, ImuData, Sequence
from jaxglue.data.tum_format import read_eth3d, read_tum

__all__ = ["DataError", "Frame", "ImuData", "Sequence", "read_eth3d", "read_tum"]
