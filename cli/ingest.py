"""``langocc ingest``: nuScenes tables (+ Occ3D labels) -> one MCAP per scene and manifest.json."""
from __future__ import annotations

import click


@click.command("ingest")
@click.option("--dataroot", required=True, type=click.Path(file_okay=False), help="nuScenes dataroot (holds v1.0-*/, samples/).")
@click.option("--version", "version", required=True, help="Table folder, e.g. v1.0-trainval, v1.0-mini, v1.0-synth.")
@click.option("--occ3d", "occ3d_dir", type=click.Path(file_okay=False), default=None,
              help="Occ3D gts/ folder (<scene_name>/<sample_token>/labels.npz): adds /occupancy/gt.")
@click.option("--scenes", default=None, help="Comma-separated scene names (default: all).")
@click.option("--sweeps", is_flag=True, help="Also write the non-keyframe camera and LiDAR sweeps.")
@click.option("--num-shards", default=1, show_default=True, type=click.IntRange(min=1), help="Split the scenes across this many machines.")
@click.option("--shard-index", default=0, show_default=True, type=click.IntRange(min=0), help="Which share this machine ingests (0-based).")
@click.option("--compression", default="lz4", show_default=True, type=click.Choice(["none", "lz4", "zstd"]), help="MCAP chunk compression of the Occ3D grid chunks and of packed chunks over 64 KiB (smaller packed chunks are stored uncompressed).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1), help="Scenes ingested in parallel (processes).")
@click.option("--hash-inputs", is_flag=True, help="Also record input_sha256 (sha256 of every input file's content) in the manifest.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Output folder for <scene>.mcap + manifest.json.")
def command(dataroot, version, occ3d_dir, scenes, sweeps, num_shards, shard_index, compression, workers, hash_inputs, out_dir) -> None:
    """Write one Foxglove-readable MCAP per nuScenes scene (resumable: finished scenes are skipped)."""
    from tqdm import tqdm

    from langocc.pipeline.ingest import Ingest, IngestConfig

    if not 0 <= shard_index < num_shards:
        raise click.BadParameter(f"need 0 <= --shard-index < --num-shards, got {shard_index} / {num_shards}")
    cfg = IngestConfig(
        dataroot=dataroot,
        version=version,
        out_dir=out_dir,
        occ3d_dir=occ3d_dir,
        scenes=[s.strip() for s in scenes.split(",") if s.strip()] if scenes else None,
        sweeps=sweeps,
        num_shards=num_shards,
        shard_index=shard_index,
        compression=compression,
        workers=workers,
        hash_inputs=hash_inputs,
    )
    stage = Ingest(cfg)
    selected = stage.selected_scenes()
    with tqdm(total=len(selected), unit="scene", desc="ingest", disable=None) as bar:
        def on_scene(result) -> None:
            bar.set_postfix_str(f"{result.scene_name} {result.status}")
            bar.update(1)

        report = stage.run(on_scene=on_scene)
    click.echo(f"{len(report.written)} scene(s) written, {len(report.skipped)} already done -> {out_dir}")
