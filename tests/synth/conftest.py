"""Helpers for the synth tests: the tiny world read back through its tables, loaded once."""
from __future__ import annotations

import numpy as np
import pytest

from langocc.pipeline.synth.checks import DatarootView

VERSION = "v1.0-synth"


class TinyWorld(DatarootView):
    """Read-only view of a synthetic dataroot through its nuScenes tables (poses and calibration from the
    tables only, as a downstream user would read them)."""

    def sample_data(self, sample_token: str) -> dict[str, dict]:
        """channel -> sample_data record of a sample."""
        return self.sd_by_sample[sample_token]

    def lidar(self, sd: dict):
        """(points (N, 5) float32, instance ids (N,) uint16, lidarseg (N,) uint8)."""
        pts, inst = super().lidar(sd)
        seg = np.fromfile(self.root / f"lidarseg/{self.version}/{sd['token']}_lidarseg.bin", dtype=np.uint8)
        return pts, inst, seg

    def instance_image(self, sd: dict, channel: str | None = None) -> np.ndarray:
        return super().instance_image(sd)

    def T_world_lidar(self, sd: dict) -> np.ndarray:
        return self.T_world_ego(sd) @ self.T_ego_sensor(sd)


@pytest.fixture(scope="session")
def tiny_world(tiny_dataroot) -> TinyWorld:
    return TinyWorld(tiny_dataroot, VERSION)
