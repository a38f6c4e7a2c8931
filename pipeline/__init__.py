"""The staged pipeline: nuScenes tables -> MCAP -> Arrow feature cache -> trainer -> evaluation."""
