"""The LangOcc network: LSS 2D-to-3D encoder, 3D CNN decoder, density and language heads."""
from langocc.model.langocc_net import LangOccNet, VoxelOutputs, query_volume

__all__ = ["LangOccNet", "VoxelOutputs", "query_volume"]
