"""What a run logs: ``RUN_DIR/metrics.jsonl`` (one JSON line every ``train.log_every`` steps), TensorBoard event files
in ``RUN_DIR/tensorboard/`` (``train.tensorboard``) and the loss curve ``RUN_DIR/loss.png``. Only rank 0 writes.

TensorBoard gets every numeric field of a record as a scalar, grouped by :func:`scalar_tag` (``loss/``,
``optim/``, ``throughput/``, ``train/``), and every ``train.tensorboard_image_every`` records the picture of
:class:`RenderPreview`: one camera of a fixed training keyframe, its image, the teacher feature map and the
features rendered from the model's voxels at the map's cells, both as PCA colours in one basis.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

__all__ = ["MetricsLog", "RenderPreview", "pca_to_rgb", "plot_loss_curves", "scalar_tag"]

log = logging.getLogger(__name__)

SCALAR_GROUPS = {"loss": "loss", "carving_loss": "loss", "lr": "optim", "grad_norm": "optim",
                 "rays_per_s": "throughput", "samples_per_s": "throughput", "step_s": "throughput"}
"""Record field -> TensorBoard group (other fields go to ``train/``)."""


def scalar_tag(key: str) -> str:
    """TensorBoard tag of a record field: ``loss`` -> ``loss/loss``, ``lr`` -> ``optim/lr``, ``opacity`` ->
    ``train/opacity``."""
    return f"{SCALAR_GROUPS.get(key, 'train')}/{key}"


class MetricsLog:
    """The run's metric records: kept in :attr:`history` on every rank, written by the main one (``tensorboard``:
    also as TensorBoard scalars, and a picture at every ``image_every``-th record of the run; 0 = none)."""

    def __init__(self, run_dir: Path, is_main: bool, tensorboard: bool = True, image_every: int = 10):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.is_main = is_main
        self.tensorboard = tensorboard
        self.image_every = image_every
        self.history: list[dict] = []
        self.tb = None

    @property
    def tb_dir(self) -> Path:
        return self.path.parent / "tensorboard"

    def open(self, fresh: bool) -> None:
        """Start writing: a ``fresh`` run (step 0) starts a new file; a resumed one rewrites the file to its
        :attr:`history` (dropping lines written after the checkpoint it resumed from). Opens TensorBoard."""
        if not self.is_main:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fresh:
            self.path.unlink(missing_ok=True)
        else:
            tmp = self.path.with_name(f"metrics.jsonl.tmp-{os.getpid()}")
            tmp.write_text("".join(json.dumps(h) + "\n" for h in self.history))
            os.replace(tmp, self.path)
        if not self.tensorboard:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log.warning("train.tensorboard is on but tensorboard is not installed (pip install tensorboard): "
                        "no event files in %s", self.tb_dir)
            return
        # a resumed run drops the events after its checkpoint's step (TensorBoard shows the resumed curve only)
        purge = None if fresh or not self.history else int(self.history[-1]["step"]) + 1
        self.tb = SummaryWriter(log_dir=str(self.tb_dir), purge_step=purge)

    def log(self, record: dict, picture: Optional[Callable[[], Optional[np.ndarray]]] = None) -> None:
        """Keep ``record`` (a dict with ``step``); the main rank appends it to the file and to TensorBoard, and
        adds ``picture()`` (an (H, W, 3) uint8 image, or None) when a picture is due (:attr:`image_every`)."""
        self.history.append(record)
        if not self.is_main:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is None:
            return
        step = int(record["step"])
        for k, v in record.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "step":
                self.tb.add_scalar(scalar_tag(k), v, step)
        if picture is not None and self.image_every > 0 and len(self.history) % self.image_every == 0:
            image = picture()
            if image is not None:
                self.tb.add_image("render/teacher_vs_rendered", image, step, dataformats="HWC")
        self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None


def pca_to_rgb(reference: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    """(h, w, L) maps -> (h, w, 3) float32 in [0, 1], all in the PCA basis of ``reference``.

    ``x -> x / |x|``; ``p = (x - mu) V_3`` with mu and V_3 (the first 3 right singular vectors) of the reference's
    normalised cells; ``rgb = clip((p - q_1) / (q_99 - q_1), 0, 1)`` per component, q the 1 / 99 percentiles of
    the reference's p. Equal features get equal colours in every map.
    """
    def flat(m: np.ndarray) -> np.ndarray:
        x = np.asarray(m, dtype=np.float64).reshape(-1, m.shape[-1])
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    ref = flat(reference)
    mu = ref.mean(axis=0)
    _, _, vt = np.linalg.svd(ref - mu, full_matrices=False)
    basis = vt[:3].T
    if basis.shape[1] < 3:
        basis = np.pad(basis, ((0, 0), (0, 3 - basis.shape[1])))
    p_ref = (ref - mu) @ basis
    lo, hi = np.percentile(p_ref, 1, axis=0), np.percentile(p_ref, 99, axis=0)
    out = []
    for m in (reference, *others):
        p = (flat(m) - mu) @ basis
        out.append(np.clip((p - lo) / np.maximum(hi - lo, 1e-8), 0, 1).reshape(*m.shape[:2], 3).astype(np.float32))
    return out


class RenderPreview:
    """``preview(model, device)`` -> the rendered-vs-teacher picture of one camera of a fixed keyframe: an
    (H, 3 W + 8, 3) uint8 image of [camera image | teacher PCA | rendered PCA] (:func:`pca_to_rgb`, one basis).

    The keyframe is the first of ``scene_name`` in ``source``; the camera ``camera`` (else the first). The model
    runs in eval mode without gradients (no batch-norm statistics change, no random numbers drawn) and renders one
    ray through every teacher map cell centre (``render.stratified`` off). ``reduce`` maps teacher features into
    the model's space (a reducer); None for an RGB-head model or a source whose keyframes hold no feature maps.
    """

    def __init__(self, cfg, source, scene_name: str, reduce: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                 camera: str = "CAM_FRONT", height: int = 128):
        self.cfg = cfg
        self.source = source
        self.scene_name = scene_name
        self.reduce = reduce
        self.camera = camera
        self.height = height
        self._keyframe = None

    def keyframe(self):
        if self._keyframe is None:
            self._keyframe = next(iter(self.source.iter_keyframes(self.scene_name)))
        return self._keyframe

    def __call__(self, model, device) -> Optional[np.ndarray]:
        import cv2
        import torch

        from langocc.pipeline.formats.model_input import frames_kwargs, input_keyframes, model_input_tensors
        from langocc.rendering import camera_to_reference, rays_from_pixels, render_outputs

        if self.cfg.model.rgb_head:
            return None
        kf = self.keyframe()
        cams = [c for c in kf.cameras if c.name == self.camera] or list(kf.cameras[:1])
        if not cams or not hasattr(cams[0], "feature_map"):
            return None
        cam = cams[0]
        teacher = cam.feature_map()
        h, w, L = teacher.shape
        if self.reduce is not None:
            teacher = np.asarray(self.reduce(teacher.reshape(-1, L)), dtype=np.float32).reshape(h, w, -1)
        H, W = np.asarray(cam.image).shape[:2]
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        uv = np.stack([(jj + 0.5) * W / w - 0.5, (ii + 0.5) * H / h - 0.5], axis=-1).reshape(-1, 2)
        T_ref_cam = camera_to_reference(kf.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
        n_frames = self.cfg.data.num_input_frames
        _, *previous = input_keyframes([kf], 0, n_frames)

        def tensor(x) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)

        was_training = model.training
        model.eval()
        try:
            with torch.no_grad():
                images, K, T = model_input_tensors(kf, tuple(self.cfg.model.image_size), previous)
                out = model(images.to(device), K.to(device), T.to(device), **frames_kwargs(n_frames))
                o, d, _ = rays_from_pixels(tensor(uv), tensor(cam.K), tensor(T_ref_cam))
                res = render_outputs(out, [o], [d], self.cfg.grid, self.cfg.render, training=False)[0]
        finally:
            model.train(was_training)
        rendered = res.features.float().cpu().numpy().reshape(h, w, -1)
        if rendered.shape[-1] == teacher.shape[-1]:
            t_rgb, r_rgb = pca_to_rgb(teacher, rendered)
        else:  # no common basis: each map in its own
            (t_rgb,), (r_rgb,) = pca_to_rgb(teacher), pca_to_rgb(rendered)
        width = max(1, round(self.height * W / H))
        size = (width, self.height)
        panels = [cv2.resize(np.asarray(cam.image, dtype=np.uint8), size, interpolation=cv2.INTER_AREA)]
        for rgb in (t_rgb, r_rgb):
            panels.append(cv2.resize((rgb * 255).round().astype(np.uint8), size, interpolation=cv2.INTER_NEAREST))
        gap = np.full((self.height, 4, 3), 255, np.uint8)
        return np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)


def plot_loss_curves(history: Sequence[dict], path: Path) -> None:
    """PNG of the training loss (raw and smoothed) and the learning rate against the step (atomic write)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = np.array([h["step"] for h in history])
    loss = np.array([h["loss"] for h in history])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, loss, lw=0.8, alpha=0.5, label="loss")
    if len(loss) >= 5:
        k = max(2, len(loss) // 20)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1 :], smooth, lw=1.8, label=f"loss (mean of {k})")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log" if loss.min() > 0 else "linear")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(steps, [h["lr"] for h in history], color="gray", lw=0.8, ls="--", label="lr")
    ax2.set_ylabel("learning rate")
    ax.legend(loc="upper right")
    ax.set_title("training loss")
    fig.tight_layout()
    tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
