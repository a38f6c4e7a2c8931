"""Fast vs dense-reference volume rendering: time and peak memory of one training step, side by side.

One "training step" here = render the batch's rays from the voxel volumes (density [X,Y,Z], features [L,X,Y,Z] of
the config's grid and feature size), the cosine-guided MSE loss against unit teacher features, and backward to the
volumes. The same rays, samples (same generator seed) and volumes go to both renderers.

Rays: the six nuScenes cameras (their calibration is in :data:`CAMERAS`), intrinsics scaled to
``model.image_size``, pixels drawn uniformly at random, spread over the frames of the temporal horizon (ego moved
2.5 m per keyframe along x, as at ~5 m/s and 2 Hz).

Volumes (``--volume``):
  scene  a trained-model-like occupancy: ground (z < 0) and two rows of buildings (|y| > 12 m) plus cars with
         density 0.98, free space 0.01; random features.
  model  the output of an untrained LangOccNet(cfg) on random images (density ~ 0.5 everywhere: a worst case for
         early termination).

Time: both renderers in one subprocess, steps interleaved (reference, fast, reference, ...) after one warm-up
step each, median per renderer; so a change in machine load hits both alike.

Peak memory: each renderer runs in its own subprocess with ``MALLOC_MMAP_THRESHOLD_=65536`` (every tensor buffer
above 64 KiB is its own mmap, returned to the OS on free); the peak resident set (VmHWM) is reset through
``/proc/self/clear_refs`` right before the step and read after it, minus the resident set before the step. So the
number is the extra memory the step needs on top of the volumes (activations, saved tensors, gradients).

On CUDA (``--device cuda``) the peak is ``torch.cuda.max_memory_allocated`` during the step minus the memory
allocated before it, and rays/s are printed.

Prints the speed-up (reference / fast step time) and the peak memory ratio (fast / reference), both measured in
this one run, and the largest difference between the two renderers' outputs and gradients.

Usage: python benchmarks/bench_render.py [--config cpu] [--volume scene] [--rays N] [--repeats 3] [--threads 2]
                                         [--device cpu] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from langocc.config import load_config
from langocc.geometry import make_transform, scale_intrinsics
from langocc.losses import cos_guided_mse, ray_weights_from_opacity
from langocc.rendering import camera_to_reference, rays_from_pixels, render_rays, render_rays_reference

CAMERAS = {  # nuScenes n015 calibrated_sensor (translation m, rotation wxyz sensor->ego, fx, cx, cy at 1600x900)
    "CAM_FRONT": ([1.70079118954, 0.0159456324149, 1.51095763913],
                  [0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755],
                  1266.417203046554, 816.2670197447984, 491.50706579294757),
    "CAM_FRONT_RIGHT": ([1.5508477543, -0.493404796419, 1.49574800619],
                        [0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485],
                        1260.8474446004698, 807.968244525554, 495.3344268742088),
    "CAM_FRONT_LEFT": ([1.52387798135, 0.494631336551, 1.50932822144],
                       [0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068],
                       1272.5979470598488, 826.6154927353808, 479.75165386361925),
    "CAM_BACK": ([0.0283260309358, 0.00345136761476, 1.57910346144],
                 [0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578],
                 809.2209905677063, 829.2196003259838, 481.77842384512485),
    "CAM_BACK_LEFT": ([1.03569100218, 0.484795032713, 1.59097014818],
                      [0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753],
                      1256.7414812095406, 792.1125740759628, 492.7757465151356),
    "CAM_BACK_RIGHT": ([1.0148780988, -0.480568219723, 1.56239545128],
                       [0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798],
                       1259.5137405846733, 807.2529053838625, 501.19579884916527),
}


def camera_rig(image_size):
    H, W = image_size
    Ks, Ts = [], []
    for t, q, f, cx, cy in CAMERAS.values():
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        Ks.append(scale_intrinsics(K, W / 1600, H / 900))
        Ts.append(make_transform(t, q))
    return np.stack(Ks), np.stack(Ts)


def make_rays(cfg, n_rays, seed=0):
    H, W = cfg.model.image_size
    Ks, T_ego_cams = camera_rig((H, W))
    rng = np.random.default_rng(seed)
    horizon = cfg.data.horizon
    frame = rng.integers(-horizon, horizon + 1, n_rays)
    cam = rng.integers(0, len(Ks), n_rays)
    uv = np.stack([rng.uniform(0, W - 1, n_rays), rng.uniform(0, H - 1, n_rays)], 1)
    origins, dirs = np.zeros((n_rays, 3)), np.zeros((n_rays, 3))
    for k in np.unique(frame):
        T_world_ego_k = make_transform([2.5 * k, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        for n in range(len(Ks)):
            sel = (frame == k) & (cam == n)
            if sel.any():
                T_ref_cam = camera_to_reference(np.eye(4), T_world_ego_k, T_ego_cams[n])
                origins[sel], dirs[sel], _ = rays_from_pixels(uv[sel], Ks[n], T_ref_cam)
    return torch.tensor(origins, dtype=torch.float32), torch.tensor(dirs, dtype=torch.float32)


def make_volumes(cfg, kind, feature_dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    X, Y, Z = cfg.grid.shape
    if kind == "model":
        from langocc.model import LangOccNet

        cfg.model.feature_dim = feature_dim
        net = LangOccNet(cfg).eval()
        H, W = cfg.model.image_size
        Ks, Ts = camera_rig((H, W))
        with torch.no_grad():
            out = net(torch.rand(1, 6, 3, H, W, generator=g), torch.tensor(Ks, dtype=torch.float32)[None],
                      torch.tensor(Ts, dtype=torch.float32)[None])
        return out.density[0].contiguous(), out.features[0].permute(1, 2, 3, 0).contiguous()
    lo, vs = np.array(cfg.grid.bounds[:3]), np.array(cfg.grid.voxel_size)
    cx, cy, cz = (torch.tensor(lo[i] + (np.arange(s) + 0.5) * vs[i], dtype=torch.float32) for i, s in enumerate((X, Y, Z)))
    xx, yy, zz = torch.meshgrid(cx, cy, cz, indexing="ij")
    occ = (zz < 0.0) | ((yy.abs() > 12.0) & (zz < 5.0))
    for x0 in range(-35, 36, 9):  # parked cars on both sides
        for y0 in (-6.0, 6.0):
            occ |= ((xx - x0).abs() < 2.2) & ((yy - y0).abs() < 1.0) & (zz < 1.6)
    density = torch.where(occ, torch.tensor(0.98), torch.tensor(0.01))
    feats = torch.randn(X, Y, Z, feature_dim, generator=g)
    return density.contiguous(), feats


def _leaf_and_step(which, data, cfg):
    """The step closure of one renderer, its leaves and a function clearing their gradients.

    Each renderer gets the feature layout it is fastest with, so its gradient needs no layout copy: channels-last
    for the fast path (as the model's heads produce it), channels-first [L, X, Y, Z] (grid_sample's layout) for the
    reference.
    """
    render = render_rays if which == "fast" else render_rays_reference
    density = data["density"].clone().requires_grad_(True)
    if which == "fast":
        leaf = data["features_cl"].clone().requires_grad_(True)
        features = lambda: leaf.permute(3, 0, 1, 2)  # noqa: E731
    else:
        leaf = data["features_cl"].permute(3, 0, 1, 2).contiguous().requires_grad_(True)
        features = lambda: leaf  # noqa: E731
    origins, dirs, target = data["origins"], data["directions"], data["target"]
    kw = dict(near=cfg.render.near, far=cfg.render.far, n_samples=cfg.render.n_samples, stratified=True,
              density_scale=cfg.render.density_scale, importance_samples=cfg.render.importance_samples)
    if which == "fast":
        kw["early_stop_eps"] = cfg.render.early_stop_eps

    def step():
        res = render(density, features(), origins, dirs, cfg.grid, generator=torch.Generator().manual_seed(1), **kw)
        loss = cos_guided_mse(res.features, target, ray_weights_from_opacity(res.opacity))
        loss.backward()
        return res, loss

    def clear():
        density.grad = leaf.grad = None

    return step, clear, density, leaf


def sync_device(device: str) -> None:
    """Wait for the device's queued work (CUDA); nothing on the CPU."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def proc_status() -> dict:
    """Resident set now and its high-water mark (bytes), from /proc/self/status."""
    s = open("/proc/self/status").read()
    return {k: int(re.search(rf"{k}:\s+(\d+)", s).group(1)) * 1024 for k in ("VmRSS", "VmHWM")}


def peak_extra_memory(step, device: str):
    """``(step(), peak extra bytes)``: on CUDA the allocator's peak above what was allocated before the call; on the
    CPU the resident high-water mark (reset through /proc/self/clear_refs) minus the resident set before it."""
    if device.startswith("cuda"):
        sync_device(device)
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        out = step()
        sync_device(device)
        return out, torch.cuda.max_memory_allocated() - base
    base = proc_status()["VmRSS"]
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    out = step()
    return out, proc_status()["VmHWM"] - base


def load_step_data(path: str, device: str) -> dict:
    """The inputs a measurement subprocess gets from its parent (``torch.save``d dict), tensors on ``device``."""
    data = torch.load(path, weights_only=False)
    return {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in data.items()}


def time_steps(steps: dict, repeats: int, device: str) -> dict:
    """Wall and CPU seconds of each named step closure: one warm-up call each, then ``repeats`` rounds that call
    every closure once in turn (interleaved, so a load change on the machine hits all of them alike). Returns
    ``{name: {"step_s", "times", "cpu_s", "cpu_times"}}`` with medians."""
    import statistics

    times = {k: [] for k in steps}
    cpu = {k: [] for k in steps}
    for step in steps.values():
        step()
    for _ in range(repeats):
        for k, step in steps.items():
            sync_device(device)
            t0, c0 = time.perf_counter(), time.process_time()
            step()
            sync_device(device)
            times[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: {"step_s": statistics.median(t), "times": t, "cpu_s": statistics.median(cpu[k]), "cpu_times": cpu[k]}
            for k, t in times.items()}


def render_loss(net, cfg, data: dict, loss_fn, device: str, frames: int = 1):
    """One forward of ``net`` on ``data``'s cameras (``frames`` keyframes of them), rendered at its rays (fixed
    jitter) and scored against its targets: ``(RenderResult, loss)``."""
    from langocc.losses import ray_weights_from_opacity
    from langocc.pipeline.formats.model_input import frames_kwargs
    from langocc.rendering import render_outputs

    out = net(data["images"], data["K"], data["T_ego_cam"], **frames_kwargs(frames))
    res = render_outputs(out, [data["origins"]], [data["directions"]], cfg.grid, cfg.render, training=True,
                         generator=torch.Generator(device=device).manual_seed(1))[0]
    return res, loss_fn(res.features, data["target"], ray_weights_from_opacity(res.opacity)) * cfg.loss.weight


def optimizer_step(net, cfg, loss_of):
    """A training step as the trainer takes it: AdamW (``train.lr``, ``train.weight_decay``) on ``net``; each call
    zeroes the gradients, computes ``loss_of()``, back-propagates, clips to ``train.grad_clip`` and steps. Returns
    the step function (it returns the loss)."""
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = loss_of()
        loss.backward()
        if cfg.train.grad_clip:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.train.grad_clip)
        opt.step()
        return loss

    return step


def training_net(cfg, device: str):
    """``LangOccNet(cfg)`` as a training run builds it: seed 0, the density bias of ``train.density_init``, on
    ``device``, in train mode."""
    from langocc.model import LangOccNet
    from langocc.pipeline.train.initial_weights import init_density_bias

    torch.manual_seed(0)
    net = LangOccNet(cfg)
    if cfg.train.density_init is not None:
        init_density_bias(net, cfg.train.density_init)
    return net.to(device).train()


def add_step_args(ap: argparse.ArgumentParser) -> None:
    """The options every step benchmark takes (config, rays, L, repeats, threads, JSON, device, child plumbing)."""
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--rays", type=int, default=None, help="rays per step (default: rays_per_sample x batch_size)")
    ap.add_argument("--feature-dim", type=int, default=None, help="L (default: model.feature_dim)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)


def measure_variants(script: str, data: dict, names: list, args, extra: tuple = ()) -> dict:
    """Run ``script``'s children on ``data`` (saved to a temporary file): one memory child per name (``--child
    NAME``), then one child that times all of them interleaved (``--child time``). Returns ``{name: {child JSON,
    timing, step_ratio, cpu_ratio, memory_ratio}}``, the ratios to the first name."""
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "step.pt")
        torch.save(data, path)
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", OMP_NUM_THREADS=str(args.threads))
        common = ["--data", path, "--config", args.config, "--repeats", str(args.repeats), "--threads",
                  str(args.threads), "--device", args.device, *extra]
        if args.feature_dim:
            common += ["--feature-dim", str(args.feature_dim)]
        for name in names:
            results[name] = run_child([sys.executable, script, "--child", name, *common], env, name)
        timing = run_child([sys.executable, script, "--child", "time", *common], env, "time")
    base = None
    for name in names:
        r = results[name]
        r.update(timing[name])
        base = base or r
        r["step_ratio"] = r["step_s"] / base["step_s"]
        r["cpu_ratio"] = r["cpu_s"] / base["cpu_s"]
        r["memory_ratio"] = r["peak_bytes"] / base["peak_bytes"]
    return results


def measure_child(args, names, make_step):
    """The child side of :func:`measure_variants`: ``--child time`` prints the interleaved timing of every name's
    step and returns None; ``--child NAME`` warms NAME's step up (AdamW's state) and returns ``(loss, peak extra
    bytes, net)`` of one more step. ``make_step(name, data, args)`` returns ``(step, net)``."""
    torch.set_num_threads(args.threads)
    data = load_step_data(args.data, args.device)
    if args.child == "time":
        steps = {n: make_step(n, data, args)[0] for n in names}
        print("RESULT " + json.dumps(time_steps(steps, args.repeats, args.device)))
        return None
    step, net = make_step(args.child, data, args)
    step()
    loss, peak = peak_extra_memory(step, args.device)
    return loss, peak, net


def run_child(cmd: list, env: dict, which: str) -> dict:
    """Run one measurement subprocess and return the JSON of its ``RESULT`` line (exit with its stderr if none)."""
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not line:
        sys.exit(f"{which} run failed:\n{proc.stderr[-3000:]}")
    return json.loads(line[0][7:])


def child(args):
    torch.set_num_threads(args.threads)
    data = load_step_data(args.data, args.device)
    cfg = load_config(args.config)
    if args.child == "time":  # both renderers in one process, steps interleaved: load changes hit both alike
        runs = {w: _leaf_and_step(w, data, cfg) for w in ("reference", "fast")}
        times = {w: [] for w in runs}
        for w, (step, clear, _, _) in runs.items():  # warm-up
            step()
            clear()
        for _ in range(args.repeats):
            for w, (step, clear, _, _) in runs.items():
                sync_device(args.device)
                t0 = time.perf_counter()
                step()
                sync_device(args.device)
                times[w].append(time.perf_counter() - t0)
                clear()
        print("RESULT " + json.dumps({w: {"step_s": statistics.median(t), "times": t} for w, t in times.items()}))
        return

    step, clear, density, leaf = _leaf_and_step(args.child, data, cfg)

    step()  # warm-up
    clear()
    (res, loss), peak = peak_extra_memory(step, args.device)
    out = {"renderer": args.child, "peak_bytes": peak, "n_feature_samples": res.n_feature_samples, "loss": loss.item()}
    g_features = leaf.grad if args.child == "fast" else leaf.grad.permute(1, 2, 3, 0)
    torch.save({"features": res.features.detach().cpu(), "g_density": density.grad.cpu(),
                "g_features": g_features.cpu()},
               args.data + f".{args.child}.out")
    print("RESULT " + json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--volume", choices=["scene", "model"], default="scene")
    ap.add_argument("--rays", type=int, default=None, help="rays per step (default: rays_per_sample x batch_size)")
    ap.add_argument("--feature-dim", type=int, default=None, help="L (default: model.feature_dim)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--device", default="cpu", help="cpu | cuda (CUDA: peak = torch.cuda.max_memory_allocated)")
    ap.add_argument("--child", choices=["fast", "reference", "time"], help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)

    cfg = load_config(args.config)
    L = args.feature_dim or cfg.model.feature_dim
    n_rays = args.rays or cfg.data.rays_per_sample * cfg.train.batch_size
    torch.manual_seed(0)
    density, feats_cl = make_volumes(cfg, args.volume, L)
    origins, dirs = make_rays(cfg, n_rays)
    target = torch.nn.functional.normalize(torch.randn(n_rays, L, generator=torch.Generator().manual_seed(2)), dim=-1)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = str(Path(tmp) / "bench.pt")
        torch.save({"density": density, "features_cl": feats_cl, "origins": origins, "directions": dirs,
                    "target": target}, data)
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", OMP_NUM_THREADS=str(args.threads))
        for which in ("reference", "fast", "time"):
            cmd = [sys.executable, __file__, "--child", which, "--data", data, "--config", args.config,
                   "--repeats", str(args.repeats), "--threads", str(args.threads), "--device", args.device]
            results[which] = run_child(cmd, env, which)
        timing = results.pop("time")
        for which in ("reference", "fast"):
            results[which].update(timing[which])
        ref_out, fast_out = (torch.load(data + f".{w}.out") for w in ("reference", "fast"))
    diff = {k: (ref_out[k] - fast_out[k]).abs().max().item() for k in ref_out}
    ref, fast = results["reference"], results["fast"]
    speedup = ref["step_s"] / fast["step_s"]
    mem_ratio = fast["peak_bytes"] / ref["peak_bytes"]
    grad_bytes = feats_cl.numel() * feats_cl.element_size()  # the dense feature gradient both must return
    work_ratio = (fast["peak_bytes"] - grad_bytes) / (ref["peak_bytes"] - grad_bytes)
    X, Y, Z = cfg.grid.shape
    print(f"config={args.config} grid={X}x{Y}x{Z} L={L} rays={n_rays} samples/ray={cfg.render.n_samples} "
          f"volume={args.volume} device={args.device} threads={args.threads} torch={torch.__version__}")
    print(f"{'renderer':<10} {'step [s]':>9} {'peak extra [MiB]':>17} {'w/o feature grad':>17} {'feature lookups':>16}")
    for r in (ref, fast):
        print(f"{r['renderer']:<10} {r['step_s']:>9.3f} {r['peak_bytes'] / 2**20:>17.1f} "
              f"{(r['peak_bytes'] - grad_bytes) / 2**20:>17.1f} {r['n_feature_samples']:>16d}")
    if args.device.startswith("cuda"):
        print(f"rays/s: reference {n_rays / ref['step_s']:.0f}, fast {n_rays / fast['step_s']:.0f} ({torch.cuda.get_device_name()})")
    print(f"speed-up (reference / fast step time): {speedup:.2f}x")
    print(f"peak memory ratio (fast / reference):  {mem_ratio:.3f}   (the step's whole extra memory)")
    print(f"working memory ratio (fast / reference, without the {grad_bytes / 2**20:.0f} MiB L x X x Y x Z feature "
          f"gradient that both return): {work_ratio:.3f}")
    print("max |fast - reference|: " + ", ".join(f"{k} {v:.2e}" for k, v in diff.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": results, "speedup": speedup,
                                               "memory_ratio": mem_ratio, "working_memory_ratio": work_ratio,
                                               "feature_grad_bytes": grad_bytes, "max_abs_diff": diff}, indent=2))


if __name__ == "__main__":
    main()
