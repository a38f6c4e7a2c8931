"""One full training step with temporal stereo off and on: time and peak memory side by side, from one run, as
ratios to the monocular one-keyframe step.

Variants: ``mono-1`` (``data.num_input_frames: 1``, monocular LSS), ``mono-2`` (2 input keyframes, their lifted
volumes averaged, no stereo), ``stereo-2`` (2 input keyframes, ``model.temporal_stereo: true`` with
``model.stereo_cost: correlation``: the current keyframe's depth refined by the group-wise correlation against the
previous one, :mod:`langocc.model.stereo`) and ``authors-2`` (the same with ``stereo_cost: authors``: BEVStereo's
SAD cost of the stride-4 backbone maps into the depth net, :mod:`langocc.model.stereo_authors`); ``camera-1`` and
``camera-authors-2`` are ``mono-1`` and ``authors-2`` with ``model.depth_net: camera_aware`` (BEVDepth's
camera-aware depth net with its ASPP, :mod:`langocc.model.depth_net`); ``paper-3`` is the ``paper`` preset's
lifting: 3 input keyframes (t-2 the stereo reference of t-1, not lifted), BEVStereo's cost, the camera-aware net
and the concatenated volumes. Everything else is the config's (default: the cpu preset). The step is the
trainer's: ``zero_grad``, ``LangOccNet`` forward from the 6F camera images (``n_frames=F``), volume rendering of
the sample's rays (:func:`langocc.rendering.render_outputs`), the config's loss, backward, gradient clipping and an
AdamW step.

Inputs as ``bench_train_step.py``: the nuScenes camera rig, images of uniform noise, rays over the horizon with the
ego driving 2.5 m per keyframe along x (keyframe t-f's cameras are the rig f x 2.5 m behind, posed in ego(t0)),
random unit targets; the same for every variant. Time: all variants in one subprocess, steps interleaved after one
warm-up step each, median wall and process CPU time. Peak memory: each variant in its own subprocess
with ``MALLOC_MMAP_THRESHOLD_=65536``, the resident high-water mark of the measured step (after a warm-up step)
minus the resident set before it; ``--device cuda``: ``torch.cuda.max_memory_allocated`` above the memory
allocated before the step.

Usage: python benchmarks/bench_stereo_step.py [--config cpu] [--rays N] [--repeats 5] [--threads 1]
                                              [--device cpu] [--json out]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch
from bench_render import (add_step_args, camera_rig, make_rays, measure_child, measure_variants,  # beside this
                          optimizer_step, render_loss, training_net)

from langocc.config import load_config
from langocc.losses import get_loss

_OFF = {"temporal_stereo": False, "stereo_cost": "correlation", "depth_net": "plain", "temporal_fusion": "mean",
        "stereo_reference_frame": False}
VARIANTS = {
    "mono-1": (1, {}),
    "mono-2": (2, {}),
    "stereo-2": (2, {"temporal_stereo": True}),
    "authors-2": (2, {"temporal_stereo": True, "stereo_cost": "authors"}),
    "camera-1": (1, {"depth_net": "camera_aware"}),
    "camera-authors-2": (2, {"temporal_stereo": True, "stereo_cost": "authors", "depth_net": "camera_aware"}),
    "paper-3": (3, {"temporal_stereo": True, "stereo_cost": "authors", "depth_net": "camera_aware",
                    "temporal_fusion": "concat", "stereo_reference_frame": True}),
}
"""name -> (data.num_input_frames, model overrides on :data:`_OFF`); the first is the baseline of the ratios."""
EGO_STEP = 2.5
"""Metres the ego drives along x per keyframe (as ``bench_render.make_rays``)."""
VARIANT_KEYFRAMES = range(max(frames for frames, _ in VARIANTS.values()))
"""The keyframes t, t-1, ... whose cameras the inputs hold (a variant reads its first ``num_input_frames``)."""


def _config(args, variant: str):
    frames, model = VARIANTS[variant]
    over = {"model": {**_OFF, **model}, "data": {"num_input_frames": frames}}
    if args.feature_dim:
        over["model"]["feature_dim"] = args.feature_dim
    return load_config(args.config, over)


def _make_step(variant, data, args):
    """A step closure for one variant (its own model and AdamW), returns the loss; and the model."""
    cfg = _config(args, variant)
    frames = cfg.data.num_input_frames
    net = training_net(cfg, args.device)
    loss_fn = get_loss(cfg.loss.name)
    n = data["images"].shape[1] // len(VARIANT_KEYFRAMES) * frames  # the current keyframe's cameras, then t-1's, ...
    cams = {**data, "images": data["images"][:, :n], "K": data["K"][:, :n], "T_ego_cam": data["T_ego_cam"][:, :n]}
    step = optimizer_step(net, cfg, lambda: render_loss(net, cfg, cams, loss_fn, args.device, frames)[1])
    return step, net


def child(args):
    measured = measure_child(args, list(VARIANTS), _make_step)
    if measured is None:
        return
    loss, peak, net = measured
    n_params = sum(p.numel() for p in net.parameters())
    stereo = net.encoder.stereo
    n_stereo = sum(p.numel() for p in stereo.parameters()) if stereo is not None else 0
    print("RESULT " + json.dumps({"peak_bytes": peak, "loss": loss.item(), "params": n_params,
                                  "stereo_params": n_stereo}))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_step_args(ap)
    args = ap.parse_args()
    if args.child:
        return child(args)

    cfg = _config(args, "mono-1")
    if cfg.model.rgb_head or cfg.loss.name == "rgb_mse":
        sys.exit("this benchmark runs the language-feature step (model.rgb_head: false)")
    L = cfg.model.feature_dim
    n_rays = args.rays or cfg.data.rays_per_sample * cfg.train.batch_size
    H, W = cfg.model.image_size
    Ks, Ts = camera_rig((H, W))
    K = torch.tensor(Ks, dtype=torch.float32)
    T = torch.tensor(Ts, dtype=torch.float32)
    Ts_all = []
    for f in VARIANT_KEYFRAMES:  # keyframe t-f: the rig f x 2.5 m behind, in ego(t0)
        T_f = T.clone()
        T_f[:, 0, 3] -= EGO_STEP * f
        Ts_all.append(T_f)
    origins, dirs = make_rays(cfg, n_rays)
    g = torch.Generator().manual_seed(2)
    n_kf = len(VARIANT_KEYFRAMES)
    data = {"images": torch.rand(1, n_kf * len(Ks), 3, H, W, generator=g), "K": torch.cat([K] * n_kf)[None],
            "T_ego_cam": torch.cat(Ts_all)[None], "origins": origins, "directions": dirs,
            "target": torch.nn.functional.normalize(torch.randn(n_rays, L, generator=g), dim=-1)}
    results = measure_variants(__file__, data, list(VARIANTS), args, ())
    X, Y, Z = cfg.grid.shape
    print(f"config={args.config} grid={X}x{Y}x{Z} L={L} rays={n_rays} image={H}x{W}x{len(Ks)} "
          f"feature_stride={cfg.model.feature_stride} depth_bins={cfg.model.depth_bins} device={args.device} "
          f"threads={args.threads} repeats={args.repeats} torch={torch.__version__} load={os.getloadavg()[0]:.2f}")
    print(f"{'variant':<16} {'frames':>6} {'stereo':>11} {'depth net':>12} {'params [M]':>10} {'stereo [k]':>10} "
          f"{'step [s]':>9} {'CPU [s]':>8} {'peak extra [MiB]':>17} {'step ratio':>10} {'CPU ratio':>9} "
          f"{'memory ratio':>12}")
    for v, r in results.items():
        frames, model = VARIANTS[v]
        m = {**_OFF, **model}
        stereo = m["stereo_cost"] if m["temporal_stereo"] else "off"
        print(f"{v:<16} {frames:>6} {stereo:>11} {m['depth_net']:>12} {r['params'] / 1e6:>10.2f} "
              f"{r['stereo_params'] / 1e3:>10.1f} {r['step_s']:>9.3f} {r['cpu_s']:>8.3f} "
              f"{r['peak_bytes'] / 2**20:>17.1f} {r['step_ratio']:>10.2f} {r['cpu_ratio']:>9.2f} "
              f"{r['memory_ratio']:>12.2f}")
    print("ratios are to mono-1 (step time, process CPU time, peak extra memory of the step)")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": results, "load": os.getloadavg()},
                                              indent=2))


if __name__ == "__main__":
    main()
