"""Configuration of ``langocc synth``."""
from __future__ import annotations

from dataclasses import asdict, dataclass

IDS_PER_SCENE = 500
"""Global instance id = scene_index * IDS_PER_SCENE + local id (1..IDS_PER_SCENE-1); ids are uint16."""
MAX_SCENES = 65535 // IDS_PER_SCENE
MAX_SEED = 2_000_000
"""Scene start times are ``1533151603547590 + seed * 7919000000 + i * 60000000`` us (scene_render.py); MCAP log
times are uint64 nanoseconds, which hold them up to a seed of about 2.13 million."""


@dataclass(frozen=True)
class SynthConfig:
    """One synthetic world. Same config -> byte-identical dataroot."""

    scenes: int = 6
    """Number of scenes (one log, one map, one drive each)."""
    frames: int = 20
    """Keyframes (samples) per scene, 2 Hz."""
    seed: int = 0
    """World seed; every scene draws from (seed, scene index)."""
    image_scale: float = 0.25
    """Camera images are round(1600 s) x round(900 s) pixels; intrinsics scaled to match."""
    val_scenes: float = -1
    """Validation scenes: a count (>= 1), a fraction (0 < f < 1), or -1 for round(scenes / 3) (at least 1 when
    scenes >= 2). Validation scenes come after the training scenes."""
    test_scenes: int = 0
    """Test scenes: the last ``test_scenes`` scenes, after the validation scenes (0 = none)."""
    version_name: str = "synth"
    """Tables go to v1.0-<version_name>/."""
    workers: int = 2
    """Processes rendering scenes in parallel (output does not depend on it)."""
    jpeg_quality: int = 92

    def validate(self) -> None:
        """Raise ValueError with a one-line message on a bad setting."""
        if not 1 <= self.scenes <= MAX_SCENES:
            raise ValueError(f"--scenes must be in 1..{MAX_SCENES} (got {self.scenes})")
        if not 1 <= self.frames <= 240:
            raise ValueError(f"--frames must be in 1..240 (got {self.frames})")
        if not 0.02 <= self.image_scale <= 1.0:
            raise ValueError(f"--image-scale must be in [0.02, 1] (got {self.image_scale})")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"--seed must be in 0..{MAX_SEED} (got {self.seed}): larger seeds put the world's "
                             "timestamps beyond MCAP's uint64 nanoseconds")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1 (got {self.workers})")
        if not self.version_name.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"--version must be v1.0-<letters, digits, - or _>, got {self.version!r}")
        if self.test_scenes < 0:
            raise ValueError(f"--test-scenes must be >= 0 (got {self.test_scenes})")
        n = self.n_val_scenes() + self.test_scenes
        if n >= self.scenes and (self.scenes > 1 or self.test_scenes):
            raise ValueError(f"--val-scenes and --test-scenes leave no training scene ({n} of {self.scenes})")

    def n_val_scenes(self) -> int:
        v = self.val_scenes
        if v < 0:
            return max(1, round(self.scenes / 3)) if self.scenes >= 2 else 0
        if 0 < v < 1:
            return max(1, round(self.scenes * v))
        if v != int(v):
            raise ValueError(f"--val-scenes must be a count or a fraction in (0, 1) (got {v})")
        return int(v)

    def scene_splits(self) -> list[str]:
        """Split of each scene in order: the training scenes, then the validation, then the test scenes."""
        n_val, n_test = self.n_val_scenes(), self.test_scenes
        return ["train"] * (self.scenes - n_val - n_test) + ["val"] * n_val + ["test"] * n_test

    @property
    def version(self) -> str:
        return f"v1.0-{self.version_name}"

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height)."""
        return round(1600 * self.image_scale), round(900 * self.image_scale)

    def identity(self) -> dict:
        """Settings that determine the bytes of the output (workers does not)."""
        d = asdict(self)
        d.pop("workers")
        if not d["test_scenes"]:
            d.pop("test_scenes")  # left out at 0: a world without test scenes has a train / val identity
        return d
