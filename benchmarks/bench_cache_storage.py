"""Feature-cache storage against the reference layout, and fidelity of the stored features, on the same data.

    .venv/bin/python benchmarks/bench_cache_storage.py [--workdir DIR] [--scenes 1] [--frames 3]
        [--image-scale 0.5] [--maskclip] [--maskclip-keyframes 1]

The reference layout (the LangOcc authors' code) stores fp16 L-dim teacher features at every LiDAR-projected ray
pixel: ``bytes = sum_cameras M * L * 2`` per keyframe. Ours stores the teacher's native-stride map as int8 + one
float32 scale per cell (plus the image, poses and rays). Both byte counts are taken from the same extracted cache,
and their ratio (ours / reference) is the headline; beside it the cosine between our stored features at the ray
pixels (bilinear on the stored int8 map) and the exact ones (bilinear on the float32 map the teacher produced, the
reference's "resize then sample"). Targets: ratio <= 1/4, cos >= 0.99.

Data: a synthetic world (``langocc synth``) at ``--image-scale`` (0.5 = 800 x 450 images; LiDAR 34,720 points,
nuScenes-like); teacher ``oracle`` (L = 384, stride 16 at 800 px = a 28 x 50 map like ViT-B/16 MaskCLIP at 448 x
800). ``--maskclip``: also the ``maskclip`` teacher with RANDOM weights (sizes and quantisation error are what it
shows, not semantics) at its default input 416 x 736 (L = 512), or at ``--maskclip-size``. The maskclip run embeds
a 2-prompt vocabulary only (the templated prompts take minutes through the CLIP text tower on a CPU and do not
change any number printed here).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import cv2
import numpy as np
from world import add_world_args, small_vocabulary, world_mcap  # benchmarks/world.py, beside this script

from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.feature_cache.encoding import sample_map
from langocc.pipeline.mcap_reader import list_scenes, open_scene
from langocc.pipeline.teachers import build_teacher
from langocc.pipeline.teachers.base import TeacherView


def measure(mcap: str, out: str, teacher_name: str, options: dict, image_size, max_keyframes=None,
            vocabulary=None) -> dict:
    teacher = build_teacher(teacher_name, **options)
    t0 = time.perf_counter()
    run_extraction(ExtractConfig(mcap_dir=mcap, out_dir=out, teacher=teacher_name, teacher_options=options,
                                 image_size=image_size, vocabulary=vocabulary), teacher=teacher)
    seconds = time.perf_counter() - t0
    cache = FeatureCache(out)
    L = cache.meta.feature_dim
    reference, ours_feat, ours_total, cos_all, n_kf, rays = 0, 0, 0, [], 0, 0
    manifest = cache.manifest
    for path, entry in zip(list_scenes(mcap), manifest["shards"]):
        ours_total += entry["bytes"]
        scene = cache.load_scene(entry["scene_name"])
        with open_scene(path) as src:
            teacher.begin_scene(src.info)
            for k, (kf_src, kf) in enumerate(zip(src.keyframes(), scene.keyframes)):
                n_kf += 1
                for cam in kf.cameras:
                    M = len(cam.ray_uv)
                    rays += M
                    reference += M * L * 2
                    h, w = cam.map_size
                    ours_feat += h * w * (L + 4)
                    if max_keyframes is not None and k >= max_keyframes:
                        continue
                    c = kf_src.cameras[cam.name]
                    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(c.jpeg, np.uint8), cv2.IMREAD_COLOR),
                                       cv2.COLOR_BGR2RGB)
                    ids = None if c.instance_png is None else cv2.imdecode(np.frombuffer(c.instance_png, np.uint8),
                                                                           cv2.IMREAD_UNCHANGED)
                    exact = teacher.encode_images([TeacherView(rgb, f"{scene.scene_name}/{kf.sample_token}/{cam.name}",
                                                               instance_ids=ids)])[0]
                    cos_all.append((cam.ray_features * sample_map(exact, cam.ray_uv, cam.image_size)).sum(1))
    cos = np.concatenate(cos_all)
    return {"teacher": cache.meta.teacher_id, "L": L, "map": f"{h}x{w}", "keyframes": n_kf,
            "rays_per_keyframe": rays / n_kf, "reference_MB_per_kf": reference / n_kf / 1e6,
            "ours_feature_MB_per_kf": ours_feat / n_kf / 1e6, "ours_total_MB_per_kf": ours_total / n_kf / 1e6,
            "cos_min": float(cos.min()), "cos_p01": float(np.quantile(cos, 0.01)), "cos_mean": float(cos.mean()),
            "n_cos": int(cos.size), "extract_s": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_world_args(ap, scenes=1, frames=3, image_scale=0.5)
    ap.add_argument("--cache-size", default="256x704")
    ap.add_argument("--maskclip", action="store_true")
    ap.add_argument("--maskclip-keyframes", type=int, default=1, help="keyframes whose cosines maskclip checks")
    ap.add_argument("--maskclip-size", default="416x736", help="maskclip input HxW")
    args = ap.parse_args()
    work = args.workdir or tempfile.mkdtemp(prefix="bench_cache_")
    mcap = world_mcap(work, args.scenes, args.frames, args.image_scale)
    size = tuple(int(v) for v in args.cache_size.split("x"))
    stride = max(1, round(32 * args.image_scale))
    rows = [("oracle", measure(mcap, os.path.join(work, f"cache-oracle-{time.time_ns()}"), "oracle",
                               {"stride": stride}, size))]
    if args.maskclip:
        vocab = small_vocabulary(work)
        msize = tuple(int(v) for v in args.maskclip_size.split("x"))
        rows.append((f"maskclip {args.maskclip_size} (random weights)",
                     measure(mcap, os.path.join(work, f"cache-maskclip-{time.time_ns()}"), "maskclip",
                             {"input_size": msize}, size, max_keyframes=args.maskclip_keyframes, vocabulary=vocab)))
    print(f"world: {args.scenes} scene(s) x {args.frames} keyframes, image scale {args.image_scale}; cache images "
          f"{args.cache_size}; workdir {work}")
    print("| teacher | L | map | rays/keyframe | reference fp16@rays MB/kf | ours features MB/kf | "
          "ratio ours / reference | ours whole row MB/kf | cos min | cos p1 | cos mean |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['L']} | {r['map']} | {r['rays_per_keyframe']:.0f} | {r['reference_MB_per_kf']:.2f} | "
              f"{r['ours_feature_MB_per_kf']:.3f} | {r['ours_feature_MB_per_kf'] / r['reference_MB_per_kf']:.3f} | "
              f"{r['ours_total_MB_per_kf']:.3f} | {r['cos_min']:.5f} | {r['cos_p01']:.5f} | {r['cos_mean']:.5f} |")


if __name__ == "__main__":
    main()
