"""The LangOcc network: 2D-to-3D encoder (pluggable), 3D CNN decoder, density and language heads."""
from langocc.model.langocc_net import LangOccNet, VoxelOutputs, query_volume
from langocc.model.lifting import ENCODERS, register_encoder

__all__ = ["LangOccNet", "VoxelOutputs", "query_volume", "ENCODERS", "register_encoder"]
