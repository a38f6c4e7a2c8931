"""One full training step, fast path vs dense reference: time and peak memory side by side, from one run.

The step is what ``Trainer.loss_of`` + backward does: ``LangOccNet(cfg)`` forward from the six camera images,
volume rendering of the sample's rays (:func:`langocc.rendering.render_outputs`), the config's loss
(``loss.name``, weight ``loss.weight``, zero weight for rays that miss the volume), backward to every parameter.
The two paths differ only in ``render.fast``:

  reference  ``render.fast: false``: the language head at every voxel (the dense [L, X, Y, Z] volume), the dense
             reference renderer (``render_rays_reference``);
  fast       ``render.fast: true``: the fast renderer over the factored feature volume (the head's last hidden
             activations + a constant channel, K + 1 channels), projected to L per ray; the dense volume is never
             formed.

Same initial weights (``train.density_init`` applied as the trainer does), images, rays, targets and stratified
samples (same generator seed) for both. Rays: as ``bench_render.py`` (the six nuScenes n015 cameras at
``model.image_size``, random pixels over the horizon's frames). Images: uniform noise. Targets: random unit vectors.

Time: both paths in one subprocess (one model copy each), steps interleaved (reference, fast, reference, ...)
after one warm-up step each; median of wall time (and of the process CPU time, which a loaded machine inflates
less). Peak memory: each path in its own subprocess with ``MALLOC_MMAP_THRESHOLD_=
65536``; VmHWM reset through ``/proc/self/clear_refs`` right before the measured step (after a warm-up step), read
after it, minus the resident set before it: the extra memory of the step (activations, saved tensors, the
gradients; the parameter gradients are freed before each step, as ``zero_grad(set_to_none=True)`` does).
``--device cuda``: ``torch.cuda.max_memory_allocated`` during the step minus the memory allocated before it.

Usage: python benchmarks/bench_train_step.py [--config cpu] [--rays N] [--feature-dim L] [--repeats 5]
                                             [--threads 2] [--device cpu] [--json out.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
from pathlib import Path

import torch
from bench_render import (camera_rig, load_step_data, make_rays, peak_extra_memory, render_loss,  # beside this script
                          run_child, time_steps)

from langocc.config import load_config
from langocc.losses import get_loss
from langocc.model import LangOccNet

PATHS = ("reference", "fast")


def _config(args, fast: bool):
    cfg = load_config(args.config)
    if args.feature_dim:
        cfg.model.feature_dim = args.feature_dim
    if args.backbone:  # the same step with another image encoder (ImageNet weights only where they install)
        cfg.model.backbone, cfg.model.pretrained = args.backbone, args.backbone.startswith("efficientnet")
    cfg.render.fast = fast
    return cfg


def _make_step(which, data, args):
    """A step closure for one path: its own model (the saved initial weights), returns (result, loss)."""
    cfg = _config(args, which == "fast")
    net = LangOccNet(cfg).to(args.device)
    net.load_state_dict(data["state"])
    net.train()
    loss_fn = get_loss(cfg.loss.name)

    def step():
        net.zero_grad(set_to_none=True)
        res, loss = render_loss(net, cfg, data, loss_fn, args.device)
        loss.backward()
        return res, loss

    return step, net


def child(args):
    torch.set_num_threads(args.threads)
    data = load_step_data(args.data, args.device)
    if args.child == "time":
        steps = {w: _make_step(w, data, args)[0] for w in PATHS}
        print("RESULT " + json.dumps(time_steps(steps, args.repeats, args.device)))
        return

    step, net = _make_step(args.child, data, args)
    step()  # warm-up
    net.zero_grad(set_to_none=True)
    (res, loss), peak = peak_extra_memory(step, args.device)
    grads = {n: p.grad.detach().cpu() for n, p in net.named_parameters() if p.grad is not None}
    torch.save({"features": res.features.detach().cpu(), "depth": res.depth.detach().cpu(), "loss": loss.item(),
                "grads": grads}, args.data + f".{args.child}.out")
    print("RESULT " + json.dumps({"path": args.child, "peak_bytes": peak, "n_feature_samples": res.n_feature_samples,
                                  "loss": loss.item()}))


def _compare(ref, fast):
    """Max abs differences, and the largest gradient difference relative to that tensor's max |grad|."""
    diff = {"features": (ref["features"] - fast["features"]).abs().max().item(),
            "depth": (ref["depth"] - fast["depth"]).abs().max().item(),
            "loss": abs(ref["loss"] - fast["loss"])}
    gmax, grel, worst = 0.0, 0.0, ""
    for name, a in ref["grads"].items():
        d = (a - fast["grads"][name]).abs().max().item()
        rel = d / max(a.abs().max().item(), 1e-30)
        gmax = max(gmax, d)
        if rel > grel:
            grel, worst = rel, f"{name}, max |grad| {a.abs().max().item():.2e}"
    if set(ref["grads"]) != set(fast["grads"]):
        raise SystemExit("the two paths produced gradients for different parameters")
    diff.update(param_grads=gmax, param_grads_rel=grel)
    return diff, worst


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--rays", type=int, default=None, help="rays per step (default: rays_per_sample x batch_size)")
    ap.add_argument("--feature-dim", type=int, default=None, help="L (default: model.feature_dim)")
    ap.add_argument("--backbone", default=None, help="model.backbone (default: the config's)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--child", choices=["fast", "reference", "time"], help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)

    cfg = _config(args, True)
    L = cfg.model.feature_dim
    n_rays = args.rays or cfg.data.rays_per_sample * cfg.train.batch_size
    torch.manual_seed(0)
    net = LangOccNet(cfg)
    if cfg.train.density_init is not None:
        from langocc.pipeline.train.initial_weights import init_density_bias

        init_density_bias(net, cfg.train.density_init)
    H, W = cfg.model.image_size
    Ks, Ts = camera_rig((H, W))
    origins, dirs = make_rays(cfg, n_rays)
    g = torch.Generator().manual_seed(2)
    data = {"state": copy.deepcopy(net.state_dict()), "images": torch.rand(1, len(Ks), 3, H, W, generator=g),
            "K": torch.tensor(Ks, dtype=torch.float32)[None], "T_ego_cam": torch.tensor(Ts, dtype=torch.float32)[None],
            "origins": origins, "directions": dirs,
            "target": torch.nn.functional.normalize(torch.randn(n_rays, L, generator=g), dim=-1)}
    if cfg.model.rgb_head or cfg.loss.name == "rgb_mse":
        sys.exit("this benchmark runs the language-feature step (model.rgb_head: false)")
    n_params = sum(p.numel() for p in net.parameters())
    del net
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "step.pt")
        torch.save(data, path)
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", OMP_NUM_THREADS=str(args.threads))
        for which in ("reference", "fast", "time"):
            cmd = [sys.executable, __file__, "--child", which, "--data", path, "--config", args.config,
                   "--repeats", str(args.repeats), "--threads", str(args.threads), "--device", args.device]
            if args.feature_dim:
                cmd += ["--feature-dim", str(args.feature_dim)]
            if args.backbone:
                cmd += ["--backbone", args.backbone]
            results[which] = run_child(cmd, env, which)
        timing = results.pop("time")
        for which in PATHS:
            results[which].update(timing[which])
        diff, worst = _compare(*(torch.load(path + f".{w}.out") for w in PATHS))
    ref, fast = results["reference"], results["fast"]
    speedup = ref["step_s"] / fast["step_s"]
    mem_ratio = fast["peak_bytes"] / ref["peak_bytes"]
    X, Y, Z = cfg.grid.shape
    print(f"config={args.config} grid={X}x{Y}x{Z} L={L} rays={n_rays} samples/ray={cfg.render.n_samples} "
          f"backbone={cfg.model.backbone} image={H}x{W}x{len(Ks)} params={n_params / 1e6:.2f}M "
          f"density_init={cfg.train.density_init} device={args.device} threads={args.threads} "
          f"torch={torch.__version__} load={os.getloadavg()[0]:.2f}")
    print(f"{'path':<10} {'step [s]':>9} {'CPU [s]':>8} {'peak extra [MiB]':>17} {'feature lookups':>16} {'loss':>10}")
    for which, r in results.items():
        print(f"{which:<10} {r['step_s']:>9.3f} {r['cpu_s']:>8.3f} {r['peak_bytes'] / 2**20:>17.1f} "
              f"{r['n_feature_samples']:>16d} {r['loss']:>10.6f}")
    if args.device.startswith("cuda"):
        print(f"rays/s: reference {n_rays / ref['step_s']:.0f}, fast {n_rays / fast['step_s']:.0f} "
              f"({torch.cuda.get_device_name()})")
    print(f"speed-up (reference / fast step time): {speedup:.2f}x   (target >= 3; process CPU time: "
          f"{ref['cpu_s'] / fast['cpu_s']:.2f}x)")
    print(f"peak memory ratio (fast / reference):  {mem_ratio:.3f}   (target <= 0.5)")
    print(f"max |fast - reference|: rendered features {diff['features']:.2e}, depth {diff['depth']:.2e}, "
          f"loss {diff['loss']:.2e}, parameter gradients {diff['param_grads']:.2e} (largest relative to the "
          f"tensor's max |grad|: {diff['param_grads_rel']:.2e}, {worst})")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": results, "speedup": speedup,
                                               "memory_ratio": mem_ratio, "max_abs_diff": diff,
                                               "load": os.getloadavg()}, indent=2))


if __name__ == "__main__":
    main()
