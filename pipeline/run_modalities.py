"""What a trained model used, read from its run's actual configuration: at training time and at test time.

Training always uses the cameras (the model's input) and the 2D teacher's feature maps (the rendering targets;
camera RGB for the ``rgb_head`` baseline). LiDAR enters training in three ways, each recorded:

* ``data.ray_source: lidar``: the rendered rays are the pixels that LiDAR points project to (as the authors'
  code draws them); the LiDAR depth itself is not a loss;
* ``loss.lidar_carving_weight > 0``: a space-carving loss on the density from the LiDAR beams;
* ``loss.depth_supervision_weight > 0``: BEVDepth's depth loss on the depth distribution from the LiDAR returns.

A run started from another checkpoint (``train.init_from``) inherits what that checkpoint's training used, so
the chain of ``init_from`` checkpoints is followed. At test time the model sees the cameras of
``data.num_input_frames`` keyframes and nothing else; retrieval is scored at LiDAR points because that is the
benchmark's protocol (POP-3D), not an input of the model.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

CAMERA = "camera"
TEACHER = "2D teacher features"
RGB = "camera RGB targets"
LIDAR_RAYS = "LiDAR (which pixels are rendered)"
LIDAR_CARVING = "LiDAR (space-carving loss)"
LIDAR_DEPTH = "LiDAR (depth loss)"


@dataclass
class Modalities:
    """What a model used at training time (its whole ``init_from`` chain) and at test time."""

    train: list[str] = field(default_factory=list)
    test: list[str] = field(default_factory=list)
    init_chain: list[str] = field(default_factory=list)
    """The ``train.init_from`` checkpoints followed, nearest first ("(missing) PATH" where one is gone)."""

    @property
    def train_uses_lidar(self) -> bool:
        return any(m.startswith("LiDAR") for m in self.train)

    def code(self, which: str) -> str:
        """Short table code: ``C`` (cameras only) or ``C+L`` (cameras and LiDAR) for ``train`` / ``test``."""
        mods = self.train if which == "train" else self.test
        return "C+L" if any(m.startswith("LiDAR") for m in mods) else "C"

    def to_dict(self) -> dict:
        return asdict(self)


def _of_config(cfg: dict) -> list[str]:
    """Training modalities of one run's config dict (``config_to_dict`` layout)."""
    model, loss, data = cfg.get("model", {}), cfg.get("loss", {}), cfg.get("data", {})
    out = [CAMERA, RGB if model.get("rgb_head") else TEACHER]
    if data.get("ray_source", "lidar") == "lidar":
        out.append(LIDAR_RAYS)
    if float(loss.get("lidar_carving_weight") or 0.0) > 0:
        out.append(LIDAR_CARVING)
    if float(loss.get("depth_supervision_weight") or 0.0) > 0:
        out.append(LIDAR_DEPTH)
    return out


def _read_config(path: Path) -> dict:
    from langocc.pipeline.formats.checkpoint import load_checkpoint

    return load_checkpoint(path, map_location="cpu", mmap=True).get("config", {})


def run_modalities(cfg: dict, read_config: Callable[[Path], dict] = _read_config, max_depth: int = 8) -> Modalities:
    """:class:`Modalities` of a run from its config dict, following ``train.init_from`` up to ``max_depth``
    checkpoints (``read_config(path)`` gives a checkpoint's config dict)."""
    train = _of_config(cfg)
    chain: list[str] = []
    init: Optional[str] = (cfg.get("train") or {}).get("init_from")
    while init and len(chain) < max_depth:
        path = Path(init)
        if not path.is_file():
            chain.append(f"(missing) {path}")
            break
        chain.append(str(path))
        parent = read_config(path)
        train += [m for m in _of_config(parent) if m not in train]
        init = (parent.get("train") or {}).get("init_from")
    frames = int((cfg.get("data") or {}).get("num_input_frames", 1))
    test = [CAMERA if frames == 1 else f"{CAMERA} ({frames} keyframes)"]
    return Modalities(train=train, test=test, init_chain=chain)
