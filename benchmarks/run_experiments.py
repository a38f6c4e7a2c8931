"""The paper's experiments on the quickstart synthetic world: train + evaluate one run per row, collect the tables.

    .venv/bin/python benchmarks/run_experiments.py --work DIR [--minutes M] [--jobs 2] [--only ROW,...]
                                                  [--no-start-after HH:MM] [--report PATH] [--png PATH]

1. World: ``langocc quickstart --out DIR/qs --train-minutes M`` (synth -> ingest -> extract-features (oracle) ->
   fit-reducer L'=128 -> pretrain (LiDAR carving) -> train the Reduced model from it -> evaluate); its stages are
   resumable and it also gives the quickstart numbers. The rows below wait only for its first four stages (world,
   MCAPs, cache, reducer) and train from random weights (``WORK/rows``); with ``--init lidar-carving`` each row is
   the quickstart's recipe instead (``WORK/rows_carving``): a LiDAR-carving pretrain of its architecture
   (``WORK/pretrain_carving/<arch>``, shared by the rows that differ only in loss or horizon, same step budget),
   then the row's own run from it with ``train.init_from`` at the quickstart's fine-tune lr.
2. Rows: ``langocc train --config DIR/cpu_preset.yaml`` (a byte copy of ``langocc/configs/cpu.yaml`` taken at the
   first start, its git commit recorded in ``DIR/preset.json``) plus the row's ``--set`` overrides and the same
   wall-clock budget ``--set train.max_minutes=M`` for every row, then ``langocc evaluate ... --split val
   --retrieval DIR/qs/dataroot/retrieval --every 2`` on the held-out val scenes. Rows that share a setting share a
   run (the default row is the preset's loss (mse, unit voxel features), the preset's horizon, the Full space). A row whose ``eval.json``
   exists is skipped; a run folder without ``checkpoint.pt`` (interrupted) is started again from scratch so that
   every row gets exactly its budget.
3. Report: every figure is read from the rows' ``eval.json`` (and the run's ``metrics.jsonl`` for the steps
   reached); written as Markdown (``--report``, default ``DIR/results_tables.md``) with the commands of each row,
   and a PNG of the ablations (``--png``).

With ``--jobs 2`` two rows run at a time, each with ``train.num_threads=1`` and ``OMP_NUM_THREADS=1`` for evaluate.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[1]
from langocc.pipeline.quickstart import CARVING_PRETRAIN_SETS, FINETUNE_LR  # noqa: E402 (the recipe lives once)

INITS = ("none", "lidar-carving")
LANGOCC = [str(Path(sys.executable).with_name("langocc"))] if Path(sys.executable).with_name("langocc").exists() \
    else [sys.executable, "-m", "langocc.cli.main"]
PRESET = REPO / "langocc" / "configs" / "cpu.yaml"
LONG_MINUTES = 30.0  # wall-clock cap of the supplementary Full run (the preset's whole schedule: its train.epochs)
EVAL_EVERY = 2  # as the quickstart: every 2nd val keyframe plus every keyframe of the retrieval benchmark


@dataclass
class Row:
    """One training run + its evaluation."""

    name: str
    label: str
    sets: list[str] = field(default_factory=list)
    reducer_dim: Optional[int] = None
    baseline: bool = False
    """Also score the teacher-projection (MaskCLIP row) baseline in this row's evaluation."""
    minutes: Optional[float] = None
    """This row's own training budget (None = --minutes); only the supplementary long run has one."""
    geometry_only: bool = False
    """No language head (RGB rendering): scored by :func:`evaluate_geometry` (geometric IoU only)."""
    pretrain_sets: Optional[list[str]] = None
    """``--init lidar-carving``: the overrides this row's pretrain needs (None = its ``model.*`` overrides). Rows
    with the same reducer and pretrain overrides share one pretrain run."""

    def pretrain_overrides(self) -> list[str]:
        return list(self.pretrain_sets if self.pretrain_sets is not None else
                    [s for s in self.sets if s.startswith("model.")])

    def pretrain_key(self) -> str:
        """``full`` / ``reduced<L'>``, suffixed with the row's name when it needs overrides of its own."""
        base = "full" if self.reducer_dim is None else f"reduced{self.reducer_dim}"
        return f"{base}_{self.name}" if self.pretrain_overrides() else base


def make_rows(default_horizon: int) -> dict[str, Row]:
    """All distinct runs. Table cells refer to them by name (shared where the setting is the same)."""
    rows = [
        Row("full", "LangOcc (Full)", baseline=True),
        Row("reduced128", "LangOcc (Reduced, L'=128)", reducer_dim=128, baseline=True),
        # the preset's loss is mse on the unnormalised rendered feature with unit voxel features (docs/training.md);
        # the other two losses of the paper on the same model, and the anchor's formulation (normalised rendered
        # feature, cos-guided MSE, unbounded voxel features)
        Row("loss_cos_guided", "loss = cos_guided_mse", ["loss.name=cos_guided_mse"]),
        Row("loss_cosine", "loss = cosine", ["loss.name=cosine"]),
        Row("anchor_loss", "anchor formulation (normalised, cos-guided)",
            ["model.unit_features=false", "loss.name=cos_guided_mse", "loss.normalize_pred=true"]),
    ]
    for h in (0, 4, 8, 12):
        if h != default_horizon:
            rows.append(Row(f"horizon{h}", f"horizon = {h}", [f"data.horizon={h}"]))
    for d in (16, 32, 64):
        rows.append(Row(f"reduced{d}", f"LangOcc (Reduced, L'={d})", reducer_dim=d))
    rows.append(Row("rgb", "RGB rendering (SH colour head, rgb_mse)", ["model.rgb_head=true", "loss.name=rgb_mse"],
                    geometry_only=True, pretrain_sets=["model.rgb_head=true", "loss.name=rgb_mse"]))
    rows.append(Row("full_long", "LangOcc (Full), the preset's whole schedule (<= 30 min)", baseline=True, minutes=LONG_MINUTES))
    rows.append(Row("reduced128_long", "LangOcc (Reduced, L'=128), the preset's whole schedule (<= 25 min)", reducer_dim=128, minutes=25.0))
    return {r.name: r for r in rows}


def rows_dir(work: Path, init: str) -> Path:
    """Where the rows of an initialisation live: ``WORK/rows`` (random weights), ``WORK/rows_carving``."""
    return work / ("rows" if init == "none" else "rows_carving")


def horizon_row(h: int, default_horizon: int) -> str:
    return "full" if h == default_horizon else f"horizon{h}"


# ----------------------------------------------------------------------------------------------------- helpers
def now() -> str:
    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=False).stdout.strip()


def fmt_cmd(cmd: list[str]) -> str:
    """The command as a user types it in the repository root."""
    if cmd[:len(LANGOCC)] == LANGOCC:
        cmd = ["langocc"] + cmd[len(LANGOCC):]
    elif cmd[:2] == [sys.executable, str(Path(__file__).resolve())]:
        cmd = [".venv/bin/python", "benchmarks/run_experiments.py"] + cmd[2:]
    return " ".join(shlex.quote(c) for c in cmd)


_print_lock = threading.Lock()


def say(msg: str) -> None:
    with _print_lock:
        print(f"[{now()}] {msg}", flush=True)


def run_logged(cmd: list[str], log: Path, env: Optional[dict] = None) -> float:
    """Run a command with its output in ``log``; returns seconds; raises on a non-zero exit."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with open(log, "a") as f:
        f.write(f"\n$ {fmt_cmd(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO, env=env).returncode
    if rc != 0:
        raise RuntimeError(f"exit {rc}: {fmt_cmd(cmd)} (log {log})")
    return time.time() - t0


# ------------------------------------------------------------------------------------------------------- world
class World:
    def __init__(self, work: Path, minutes: float):
        self.work = work
        self.qs = work / "qs"
        self.minutes = minutes
        self.cache = self.qs / "cache"
        self.mcap = self.qs / "mcap"
        self.retrieval = self.qs / "dataroot" / "retrieval"
        self.pid_file = work / "quickstart.pid"

    def quickstart_cmd(self) -> list[str]:
        return LANGOCC + ["quickstart", "--out", str(self.qs), "--train-minutes", str(self.minutes)]

    def world_ready(self) -> bool:
        from langocc.pipeline.quickstart import QuickstartOptions, plan, stage_complete

        stages = plan(QuickstartOptions(out=self.qs, train_minutes=self.minutes))
        return all(stage_complete(self.qs, s) for s in stages[:4])

    def quickstart_done(self) -> bool:
        return (self.qs / "eval" / "eval.json").is_file() and (self.qs / "quickstart.json").is_file()

    def _running_pid(self) -> Optional[int]:
        try:
            pid = int(self.pid_file.read_text().split()[0])
            os.kill(pid, 0)
            return pid
        except (OSError, ValueError, IndexError):
            return None

    def start_quickstart(self) -> Optional[subprocess.Popen]:
        """Start the quickstart unless it is complete or already running (pid file)."""
        if self.quickstart_done():
            say("quickstart: complete, skipped")
            return None
        pid = self._running_pid()
        if pid is not None:
            say(f"quickstart: already running (pid {pid})")
            return None
        self.work.mkdir(parents=True, exist_ok=True)
        log = open(self.work / "quickstart.log", "a")
        say(f"quickstart: {fmt_cmd(self.quickstart_cmd())}")
        p = subprocess.Popen(self.quickstart_cmd(), stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        atomic_write(self.pid_file, f"{p.pid}\n")
        return p

    def wait_world(self, poll: float = 10.0) -> None:
        while not self.world_ready():
            if self._running_pid() is None and not self.world_ready():
                raise RuntimeError(f"the quickstart is not running and its world stages are incomplete ({self.qs}); "
                                   f"see {self.work / 'quickstart.log'}")
            time.sleep(poll)

    def reducer(self, dim: int) -> Path:
        return self.qs / "reducer.pt" if dim == 128 else self.work / "reducers" / f"reducer{dim}.pt"

    def fit_reducer_cmd(self, dim: int) -> list[str]:
        return LANGOCC + ["fit-reducer", "--cache", str(self.cache), "--dim", str(dim), "--out", str(self.reducer(dim))]


def snapshot_preset(work: Path) -> Path:
    """Copy the cpu preset once (first start) and record its git commit; later starts reuse the copy."""
    copy, meta = work / "cpu_preset.yaml", work / "preset.json"
    if copy.is_file() and meta.is_file():
        return copy
    text = PRESET.read_text()
    commit = git("log", "-1", "--format=%H", "--", str(PRESET.relative_to(REPO)))
    clean = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", str(PRESET.relative_to(REPO))], cwd=REPO).returncode == 0
    atomic_write(copy, text)
    atomic_write(meta, json.dumps({"preset": str(PRESET.relative_to(REPO)), "commit": commit,
                                   "working_tree_equals_commit": clean, "head": git("rev-parse", "HEAD"),
                                   "copied": now()}, indent=1) + "\n")
    return copy


# -------------------------------------------------------------------------------------------------------- rows
class Runner:
    def __init__(self, world: World, rows: dict[str, Row], jobs: int, no_start_after: Optional[dt.datetime],
                 steps: Optional[int] = None, init: str = "none"):
        if init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {init!r}")
        self.init = init
        """``lidar-carving``: every row = the quickstart's recipe (a LiDAR-carving pretrain, shared by the rows of
        one architecture, then the row's training from its weights at the quickstart's fine-tune lr)."""
        self._pretrain_locks: dict[str, threading.Lock] = {}
        self.world = world
        self.rows = rows
        self.jobs = jobs
        self.steps = steps
        """Fixed optimizer-step budget of every row (``train.max_steps``, no wall-clock limit); None = minutes."""
        self.no_start_after = no_start_after
        self.preset = snapshot_preset(world.work)
        self._reducer_lock = threading.Lock()

    def row_dir(self, row: Row) -> Path:
        return rows_dir(self.world.work, self.init) / row.name

    def pretrain_dir(self, row: Row) -> Path:
        return self.world.work / "pretrain_carving" / row.pretrain_key()

    def _train_cmd(self, row: Row, out: Path, sets: list[str]) -> list[str]:
        w = self.world
        train = LANGOCC + ["train", "--cache", str(w.cache), "--config", str(self.preset), "--out", str(out)]
        if row.reducer_dim is not None:
            train += ["--reducer", str(w.reducer(row.reducer_dim))]
        if self.steps is not None and row.minutes is None:
            sets = list(sets) + [f"train.max_steps={self.steps}", "train.max_minutes=null"]
        else:
            sets = list(sets) + [f"train.max_minutes={row.minutes or w.minutes}"]
        if self.jobs > 1:
            sets.append("train.num_threads=1")
        for s in sets:
            train += ["--set", s]
        return train

    def commands(self, row: Row) -> dict[str, list[str]]:
        w, d = self.world, self.row_dir(row)
        sets = list(row.sets)
        pre = None
        if self.init == "lidar-carving":
            pre = self._train_cmd(row, self.pretrain_dir(row) / "run",
                                  row.pretrain_overrides() + list(CARVING_PRETRAIN_SETS))
            sets += [f"train.init_from={self.pretrain_dir(row) / 'run' / 'checkpoint.pt'}", f"train.lr={FINETUNE_LR}"]
        train = self._train_cmd(row, d / "run", sets)
        ev = LANGOCC + ["evaluate", "--checkpoint", str(d / "run" / "checkpoint.pt"), "--cache", str(w.cache),
                        "--mcap", str(w.mcap), "--retrieval", str(w.retrieval), "--split", "val",
                        "--every", str(EVAL_EVERY), "--name", row.label, "--out", str(d / "eval")]
        if not row.baseline:
            ev.append("--no-baseline")
        if row.geometry_only:  # langocc evaluate needs a language head: geometry-only path of this script
            ev = [sys.executable, str(Path(__file__).resolve()), "--geometry-only", "--checkpoint",
                  str(d / "run" / "checkpoint.pt"), "--cache", str(w.cache), "--mcap", str(w.mcap), "--retrieval",
                  str(w.retrieval), "--split", "val", "--every", str(EVAL_EVERY), "--name", row.label,
                  "--out", str(d / "eval")]
        cmds = {}
        if row.reducer_dim is not None and row.reducer_dim != 128:
            cmds["fit-reducer"] = w.fit_reducer_cmd(row.reducer_dim)
        if pre is not None:
            cmds["pretrain"] = pre
        cmds["train"], cmds["evaluate"] = train, ev
        return cmds

    def run_row(self, row: Row) -> str:
        d = self.row_dir(row)
        if (d / "eval" / "eval.json").is_file():
            say(f"{row.name}: eval.json exists, skipped")
            return "skipped"
        if self.no_start_after is not None and dt.datetime.now(dt.timezone.utc) > self.no_start_after:
            say(f"{row.name}: not started (after --no-start-after)")
            return "late"
        self.world.wait_world()
        cmds = self.commands(row)
        env = dict(os.environ)
        if self.jobs > 1:
            env["OMP_NUM_THREADS"] = "1"
        rec = {"row": row.name, "label": row.label, "commands": {k: fmt_cmd(v) for k, v in cmds.items()},
               "minutes": row.minutes or self.world.minutes, "jobs": self.jobs, "started": now(), "loadavg_start": loadavg()}
        if "fit-reducer" in cmds:
            with self._reducer_lock:
                if not self.world.reducer(row.reducer_dim).is_file():
                    self.world.reducer(row.reducer_dim).parent.mkdir(parents=True, exist_ok=True)  # fit-reducer needs it
                    rec["fit_reducer_s"] = round(run_logged(cmds["fit-reducer"], d / "fit_reducer.log", env), 1)
        if "pretrain" in cmds:
            pd = self.pretrain_dir(row)
            with self._reducer_lock:
                lock = self._pretrain_locks.setdefault(row.pretrain_key(), threading.Lock())
            with lock:  # rows of one architecture wait for their shared pretrain
                if not (pd / "run" / "checkpoint.pt").is_file():
                    if (pd / "run").exists():
                        shutil.rmtree(pd / "run")
                    say(f"{row.name}: pretrain {row.pretrain_key()} (LiDAR carving)")
                    pd.mkdir(parents=True, exist_ok=True)
                    s = round(run_logged(cmds["pretrain"], pd / "train.log", env), 1)
                    atomic_write(pd / "pretrain.json", json.dumps({"command": fmt_cmd(cmds["pretrain"]), "train_s": s,
                                                                   "finished": now()}, indent=1) + "\n")
        if not (d / "run" / "checkpoint.pt").is_file():
            if (d / "run").exists():
                shutil.rmtree(d / "run")  # interrupted: start again so the row gets exactly its budget
            say(f"{row.name}: train ({self.steps} steps)" if self.steps is not None and row.minutes is None
                else f"{row.name}: train ({row.minutes or self.world.minutes} min)")
            rec["train_s"] = round(run_logged(cmds["train"], d / "train.log", env), 1)
        rec["loadavg_after_train"] = loadavg()
        say(f"{row.name}: evaluate")
        rec["evaluate_s"] = round(run_logged(cmds["evaluate"], d / "evaluate.log", env), 1)
        rec["finished"], rec["loadavg_end"] = now(), loadavg()
        atomic_write(d / "row.json", json.dumps(rec, indent=1) + "\n")
        say(f"{row.name}: done")
        return "done"

    def run(self, names: list[str]) -> dict[str, str]:
        status: dict[str, str] = {}

        def one(name: str) -> None:
            try:
                status[name] = self.run_row(self.rows[name])
            except Exception as e:  # one failed row must not stop the others
                say(f"{name}: FAILED {e}")
                status[name] = f"failed: {e}"

        with ThreadPoolExecutor(max_workers=self.jobs) as pool:
            list(pool.map(one, names))
        return status


# ---------------------------------------------------------------------------------- geometry-only evaluation
def evaluate_geometry(checkpoint: Path, cache_dir: Path, mcap_dir: Path, retrieval_dir: Optional[Path], split: str,
                      every: int, out_dir: Path, name: str, tau: float = 0.1) -> Path:
    """Geometric IoU of a model without a language head (``model.rgb_head``), which ``langocc evaluate`` refuses.

    Same keyframes (every N-th of each ``split`` scene + every keyframe of the retrieval benchmark), same model
    input and trilinear query at the Occ3D voxel centres inside mask_camera as ``langocc evaluate``; the
    prediction is ``free (17) if density < tau else 'others' (0)``, so only the geometric IoU (occupied vs free,
    :class:`langocc.metrics.occupancy.OccupancyAccumulator`) is meaningful; mIoU and retrieval are not scored.
    Writes ``out_dir/eval.json`` in the layout of ``langocc evaluate`` (``miou`` None, ``retrieval`` None).
    """
    import numpy as np
    from collections import defaultdict

    from langocc.metrics.occupancy import FREE_CLASS, OccupancyAccumulator
    from langocc.pipeline.evaluate import DEFAULT_TAUS, OCC3D_GRID, _mcap_index, load_for_inference, predict_keyframe, query_points
    from langocc.pipeline.eval_scoring import voxel_centres
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.pipeline.mcap_reader import open_scene

    t0 = time.time()
    model, cfg, state = load_for_inference(checkpoint, "cpu")
    cache = FeatureCache(cache_dir)
    retrieval_tokens: set = set()
    if retrieval_dir is not None:
        from langocc.pipeline.pop3d import SPLITS, read_benchmark

        retrieval_tokens = {e.token for e in read_benchmark(Path(retrieval_dir), split if split in SPLITS else "all")}
    taus = sorted(set(DEFAULT_TAUS) | {tau})
    acc = {t: OccupancyAccumulator() for t in taus}
    centres = voxel_centres(OCC3D_GRID).reshape(-1, 3)
    mcaps = _mcap_index(Path(mcap_dir))
    n_done = 0
    for entry in (s for s in cache.scenes() if s.split == split):
        by_token = {kf.sample_token: kf for kf in cache.load_scene(entry).keyframes}
        with open_scene(mcaps[entry.scene_name]) as mscene:
            for gkf in mscene.keyframes():
                ckf = by_token.get(gkf.sample_token)
                if ckf is None or gkf.occ is None:
                    continue
                in_bench = gkf.sample_token in retrieval_tokens or (
                    gkf.lidar is not None and gkf.lidar.sample_data_token in retrieval_tokens)
                if every > 1 and gkf.index % every != 0 and not in_bench:
                    continue
                outputs = predict_keyframe(model, cfg, ckf)
                mask = np.asarray(gkf.occ.mask_camera).astype(bool)
                idx = np.flatnonzero(mask.ravel())
                dens, _ = query_points(model, outputs, centres[idx])
                dens = dens.float().cpu().numpy()
                gt = np.asarray(gkf.occ.semantics).ravel()[idx]
                for t in taus:
                    acc[t].add(np.where(dens < t, FREE_CLASS, 0).astype(np.uint8), gt)
                n_done += 1
    sc = {t: acc[t].scores() for t in taus}
    result = {
        "method": name, "tau": tau,
        "occupancy": {"miou": None, "geometric_iou": float(sc[tau].geometric_iou), "per_class_iou": {},
                      "n_voxels": int(sc[tau].n_voxels),
                      "note": "geometry-only (RGB head): occupied voxels predicted as 'others'; mIoU not scored"},
        "tau_sweep": [{"tau": t, "geometric_iou": float(sc[t].geometric_iou), "miou": None} for t in taus],
        "retrieval": None, "baseline_teacher_projection": None,
        "meta": {"checkpoint": str(checkpoint), "checkpoint_step": int(state.get("step", -1)), "cache": str(cache_dir),
                 "split": split, "n_keyframes": n_done, "n_keyframes_with_occ3d": n_done,
                 "config_name": cfg.name, "rgb_head": bool(cfg.model.rgb_head), "seconds": round(time.time() - t0, 1),
                 "evaluator": "benchmarks/run_experiments.py --geometry-only"},
    }
    out = Path(out_dir) / "eval.json"
    atomic_write(out, json.dumps(result, indent=2) + "\n")
    return out


def geometry_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="run_experiments.py --geometry-only")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--mcap", type=Path, required=True)
    ap.add_argument("--retrieval", type=Path, default=None)
    ap.add_argument("--split", default="val")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--name", default="RGB rendering")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    print(evaluate_geometry(a.checkpoint, a.cache, a.mcap, a.retrieval, a.split, a.every, a.out, a.name))
    return 0


# ------------------------------------------------------------------------------------------------------ report
def load_eval(path: Path) -> Optional[dict]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def pct(x, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and x != x):
        return "-"
    return f"{100.0 * x:.{digits}f}"


def train_steps(run_dir: Path) -> Optional[int]:
    steps = None
    try:
        for line in (run_dir / "metrics.jsonl").read_text().splitlines():
            if line.strip():
                steps = json.loads(line).get("step", steps)
    except (OSError, ValueError):
        pass
    return steps


def best_tau(ev: dict) -> tuple[Optional[float], Optional[float]]:
    sweep = ev.get("tau_sweep") or []
    if not sweep:
        return None, None
    b = max(sweep, key=lambda s: s.get("geometric_iou") or 0.0)
    return b.get("geometric_iou"), b.get("tau")


def all_occupied_iou(ev: dict) -> Optional[float]:
    """Geometric IoU of predicting every scored voxel occupied: GT-occupied / scored voxels (from the confusion)."""
    conf = (ev.get("occupancy") or {}).get("confusion")
    if not conf:
        return None
    total = sum(sum(r) for r in conf)
    return sum(sum(r) for r in conf[:17]) / total if total else None


def chance_map(ev: dict, visible: bool) -> Optional[float]:
    """Expected AP of a random scorer = mean over queries of the positive rate (in-grid, or visible in-grid)."""
    qs = (ev.get("retrieval") or {}).get("per_query") or []
    kp, kn = ("n_positive_visible", "n_visible") if visible else ("n_positive_in_grid", "n_in_grid")
    rates = [q[kp] / q[kn] for q in qs if q.get(kn)]
    return sum(rates) / len(rates) if rates else None


class Report:
    def __init__(self, work: Path, rows: dict[str, Row], default_horizon: int, runner: Runner):
        self.work, self.rows, self.h0, self.runner = work, rows, default_horizon, runner
        self.rows_dir = rows_dir(work, runner.init)
        self.evals = {n: load_eval(self.rows_dir / n / "eval" / "eval.json") for n in rows}
        self.qs = load_eval(work / "qs" / "eval" / "eval.json")

    def ev(self, name: str) -> Optional[dict]:
        return self.evals.get(name)

    def metric(self, name: str, key: str):
        e = self.ev(name)
        if e is None:
            return None
        if key == "iou":
            return e["occupancy"]["geometric_iou"]
        if key == "miou":
            return e["occupancy"]["miou"]
        if key == "best_iou":
            return best_tau(e)[0]
        if key in ("map", "map_visible"):
            return (e.get("retrieval") or {}).get(key)
        if key == "all_occupied_iou":
            return all_occupied_iou(e)
        if key in ("chance_map", "chance_map_visible"):
            return chance_map(e, key.endswith("visible"))
        if key.startswith("base_"):
            return (e.get("baseline_teacher_projection") or {}).get(key[5:])
        raise KeyError(key)

    def steps(self, name: str) -> str:
        e = self.ev(name)
        if e is None:
            return "-"
        s = e.get("meta", {}).get("checkpoint_step")
        return str(s) if s is not None else str(train_steps(self.rows_dir / name / "run"))

    def table(self, header: list[str], body: list[list[str]]) -> str:
        out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        out += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(out)

    def transposed(self, title: str, cols: list[tuple[str, str]], metrics: list[tuple[str, str]]) -> str:
        """Paper layout: one column per setting, one line per metric (% values); cols = (header, row name)."""
        header = [title] + [h for h, _ in cols]
        body = [[m] + [pct(self.metric(r, k)) for _, r in cols] for m, k in metrics]
        body.append(["training steps reached"] + [self.steps(r) for _, r in cols])
        body.append(["run"] + [f"`{r}`" for _, r in cols])
        return self.table(header, body)

    def markdown(self) -> str:
        preset = json.loads((self.work / "preset.json").read_text())
        L = []
        L.append(f"Generated by `benchmarks/run_experiments.py --work {self.work}` at {now()} from the rows' eval.json "
                 f"files. Every row: `--config` = the cpu preset `{preset['preset']}` at commit `{preset['commit'][:10]}` "
                 f"(copied to `{self.work / 'cpu_preset.yaml'}`; working tree equal to that commit: "
                 f"{preset['working_tree_equals_commit']}), training budget "
                 + (f"`train.max_steps` = {self.runner.steps} optimizer steps (no wall-clock limit; the quickstart: "
                    f"{self.runner.world.minutes:g} min;" if self.runner.steps is not None else
                    f"`train.max_minutes` = {self.runner.world.minutes:g} min wall clock (")
                 + f" the supplementary `full_long` / `reduced128_long`: "
                 f"{LONG_MINUTES:g} / {self.rows['reduced128_long'].minutes:g}), "
                 f"evaluation on the val split (every {EVAL_EVERY}nd keyframe + all retrieval keyframes). "
                 f"Values in %.\n")
        if self.runner.init == "lidar-carving":
            L.append(f"Initialisation `--init lidar-carving` (the quickstart's recipe): every row trains from a pretrain "
                     f"of its architecture (`--set {' --set '.join(CARVING_PRETRAIN_SETS)}`, the same step budget, "
                     f"`{self.work / 'pretrain_carving'}/<arch>/run`, shared by the rows that differ only in loss or "
                     f"horizon) with `train.init_from` and `train.lr={FINETUNE_LR:g}`; the steps and times below are the "
                     f"rows' own runs, those of the pretrains are in their `pretrain.json`.\n")
        # quickstart
        if self.qs is not None:
            q = self.qs
            bi, bt = best_tau(q)
            L.append("### Quickstart numbers\n")
            L.append(f"`langocc quickstart --out {self.work / 'qs'} --train-minutes {self.runner.world.minutes}` "
                     f"({q['method']}, {q['meta'].get('n_keyframes')} val keyframes, "
                     f"checkpoint step {q['meta'].get('checkpoint_step')}):\n")
            L.append(self.table(["Method", "IoU (tau=%g)" % q["tau"], "mIoU", "best IoU of the tau sweep", "mAP", "mAP (v)"],
                                [["Teacher projected onto LiDAR (MaskCLIP row)", "-", "-", "-",
                                  pct((q.get("baseline_teacher_projection") or {}).get("map"), 1),
                                  pct((q.get("baseline_teacher_projection") or {}).get("map_visible"), 1)],
                                 [q["method"], pct(q["occupancy"]["geometric_iou"]), pct(q["occupancy"]["miou"]),
                                  f"{pct(bi)} (tau={bt})", pct((q.get("retrieval") or {}).get("map"), 1),
                                  pct((q.get("retrieval") or {}).get("map_visible"), 1)]]))
            L.append("")
        # open vocabulary
        L.append("### Open-vocabulary retrieval (paper Table 1)\n")
        body = [["Teacher projected onto LiDAR (MaskCLIP row)", "L", pct(self.metric("full", "base_map"), 1),
                 pct(self.metric("full", "base_map_visible"), 1), "-", "`full` (baseline of its evaluation)"]]
        body.append(["Chance (random scores = mean positive rate of the queries)", "-",
                     pct(self.metric("full", "chance_map"), 1), pct(self.metric("full", "chance_map_visible"), 1), "-",
                     "`full` (from its per-query counts)"])
        for n in ("full", "reduced128"):
            body.append([self.rows[n].label, "C", pct(self.metric(n, "map"), 1), pct(self.metric(n, "map_visible"), 1),
                         self.steps(n), f"`{n}`"])
        L.append(self.table(["Method", "Mode", "mAP", "mAP (v)", "steps", "run"], body))
        e = self.ev("full")
        if e is not None and e.get("retrieval"):
            r = e["retrieval"]
            L.append(f"\n{r.get('n_queries')} val queries; {r.get('n_without_positive')} without an in-grid positive.\n")
        # occ3d
        L.append("### Zero-shot semantic occupancy, Occ3D format (paper Table 2)\n")
        body = []
        for n in ("full", "reduced128"):
            bi, bt = best_tau(self.ev(n)) if self.ev(n) else (None, None)
            body.append([self.rows[n].label, "C", pct(self.metric(n, "iou")), pct(self.metric(n, "miou")),
                         f"{pct(bi)} (tau={bt})", self.steps(n), f"`{n}`"])
        body.append(["All voxels occupied (trivial reference)", "-", pct(self.metric("full", "all_occupied_iou")), "-", "-",
                     "-", "`full` (from its confusion matrix)"])
        L.append(self.table(["Method", "Mode", "IoU (tau=0.1)", "mIoU", "best IoU of the tau sweep", "steps", "run"], body))
        L.append("\nPer class (% IoU, tau = 0.1, mask_camera; '-' = class absent from the val GT and never predicted):\n")
        classes = None
        body = []
        for n in ("full", "reduced128"):
            e = self.ev(n)
            if e is None:
                continue
            pc = e["occupancy"]["per_class_iou"]
            classes = classes or list(pc)
            body.append([self.rows[n].label, pct(self.metric(n, "iou")), pct(self.metric(n, "miou"))]
                        + [pct(pc.get(c)) for c in classes])
        if classes:
            L.append(self.table(["Method", "IoU", "mIoU"] + classes, body))
        L.append("")
        # ablations
        m3 = [("IoU", "iou"), ("mIoU", "miou"), ("mAP (v)", "map_visible")]
        L.append(f"In every ablation table: IoU of 'all voxels occupied' = {pct(self.metric('full', 'all_occupied_iou'))}, "
                 f"chance mAP (v) = {pct(self.metric('full', 'chance_map_visible'))} (same val keyframes and queries "
                 "for every run).\n")
        L.append("### Ablation: loss (paper Table 3)\n")
        L.append(self.transposed("Loss", [("MSE", "full"), ("CosSim", "loss_cosine"), ("Cos-guided MSE", "loss_cos_guided"), ("Cos-guided MSE, normalised, unbounded (anchor)", "anchor_loss")],
                                 m3 + [("best IoU of the tau sweep", "best_iou")]))
        L.append("\n### Ablation: temporal horizon (paper Table 4)\n")
        L.append(self.transposed("Horizon", [(str(h), horizon_row(h, self.h0)) for h in (0, 4, 8, 12)],
                                 m3 + [("best IoU of the tau sweep", "best_iou")]))
        L.append("\n### Ablation: subspace dimension L' (paper Table 5; full = the teacher's L = "
                 f"{(self.ev('full') or {}).get('meta', {}).get('cache_feature_dim', '?')})\n")
        L.append(self.transposed("L'", [("16", "reduced16"), ("32", "reduced32"), ("64", "reduced64"),
                                        ("128", "reduced128"), ("full", "full")],
                                 m3 + [("best IoU of the tau sweep", "best_iou")]))
        L.append("\n### Geometry supervision: RGB rendering vs feature rendering (paper Sec. 4.5)\n")
        L.append(self.transposed("Supervision", [("RGB (SH head, rgb_mse)", "rgb"), ("features (the preset's loss)", "full")],
                                 [("IoU", "iou"), ("best IoU of the tau sweep", "best_iou")]))
        # supplementary long run
        L.append("\n### Supplementary: Full and Reduced trained for the preset's whole schedule\n"
                 "\n(no step limit: the preset's `train.epochs` or the row's wall-clock limit, whichever comes first; "
                 "the steps reached are in the table)\n")
        budget = f"{self.runner.steps} steps" if self.runner.steps is not None else f"{self.runner.world.minutes:g} min"
        L.append(self.transposed("Run", [(f"Full, {budget}", "full"),
                                         (f"Full, whole schedule (<= {LONG_MINUTES:g} min)", "full_long"),
                                         (f"Reduced, {budget}", "reduced128"),
                                         (f"Reduced, whole schedule (<= {self.rows['reduced128_long'].minutes:g} min)", "reduced128_long")],
                                 [("IoU", "iou"), ("best IoU of the tau sweep", "best_iou"), ("mIoU", "miou"),
                                  ("mAP", "map"), ("mAP (v)", "map_visible"),
                                  ("teacher projection mAP (v)", "base_map_visible")]))
        # targets
        L.append("\n### Targets (held-out val scenes)\n")
        iou = self.metric("full", "iou")
        ours_v, base_v = self.metric("full", "map_visible"), self.metric("full", "base_map_visible")
        long_iou, long_v = self.metric("full_long", "iou"), self.metric("full_long", "map_visible")
        red_v = self.metric("reduced128", "map_visible")
        L.append(f"- geometric IoU >= 50 (Full, tau = 0.1): {pct(iou)} -> "
                 f"{'met' if iou is not None and iou >= 0.5 else 'NOT met'}; "
                 f"best over the tau sweep: {pct(self.metric('full', 'best_iou'))}; "
                 f"Reduced: {pct(self.metric('reduced128', 'iou'))}; all voxels occupied: "
                 f"{pct(self.metric('full', 'all_occupied_iou'))}.")
        L.append(f"- ours > teacher projection on mAP (v): Full {pct(ours_v, 1)}, Reduced {pct(red_v, 1)} vs "
                 f"teacher {pct(base_v, 1)} -> "
                 f"{'met' if None not in (ours_v, base_v) and ours_v > base_v else 'NOT met'} "
                 f"(chance: {pct(self.metric('full', 'chance_map_visible'), 1)}).")
        L.append(f"- with the preset's whole schedule (`full_long`, {self.steps('full_long')} steps): IoU {pct(long_iou)} -> "
                 f"{'met' if long_iou is not None and long_iou >= 0.5 else 'NOT met'}; mAP (v) {pct(long_v, 1)} vs teacher "
                 f"{pct(self.metric('full_long', 'base_map_visible'), 1)} -> "
                 f"{'met' if None not in (long_v, base_v) and long_v > base_v else 'NOT met'}.\n")
        # budgets + commands
        L.append("### Runs: budget, steps, times, commands\n")
        body = []
        for n, row in self.rows.items():
            rj = load_eval(self.rows_dir / n / "row.json") or {}
            body.append([f"`{n}`", row.label, str(rj.get("minutes", "-")), self.steps(n), str(rj.get("train_s", "-")),
                         str(rj.get("evaluate_s", "-")), str(rj.get("started", "-")),
                         "/".join(str(x) for x in rj.get("loadavg_start", [])[:1] + rj.get("loadavg_end", [])[:1]) or "-"])
        L.append(self.table(["run", "setting", "train.max_minutes", "steps reached", "train s", "evaluate s", "started",
                             "load avg start/end"], body))
        L.append("\nExact commands of each run (`langocc` = `.venv/bin/langocc`; as recorded in the run's `row.json`, "
                 "else as this invocation would run them):\n")
        for n, row in self.rows.items():
            L.append(f"`{n}` ({row.label}):\n```")
            recorded = (load_eval(self.rows_dir / n / "row.json") or {}).get("commands")
            for cmd in (recorded or self.runner.commands(row)).values():
                L.append(cmd if isinstance(cmd, str) else fmt_cmd(cmd))
            L.append("```")
        return "\n".join(L) + "\n"

    def png(self, path: Path) -> Path:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        groups = [
            ("loss", [("MSE", "full"), ("CosSim", "loss_cosine"), ("Cos-guided", "loss_cos_guided"), ("anchor", "anchor_loss")]),
            ("horizon", [(str(h), horizon_row(h, self.h0)) for h in (0, 4, 8, 12)]),
            ("L'", [("16", "reduced16"), ("32", "reduced32"), ("64", "reduced64"), ("128", "reduced128"), ("full", "full")]),
            ("geometry supervision", [("RGB", "rgb"), ("features", "full")]),
        ]
        metrics = [("IoU (tau=0.1)", "iou"), ("best-tau IoU", "best_iou"), ("mIoU", "miou"), ("mAP (v)", "map_visible")]
        fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 4.2))
        for ax, (title, cols) in zip(axes, groups):
            x = np.arange(len(cols))
            wbar = 0.8 / len(metrics)
            for i, (mname, key) in enumerate(metrics):
                vals = [self.metric(r, key) for _, r in cols]
                if title == "geometry supervision" and key in ("miou", "map_visible"):
                    vals = [v if r != "rgb" else None for v, (_, r) in zip(vals, cols)]
                y = [100.0 * v if v is not None else np.nan for v in vals]
                ax.bar(x + (i - (len(metrics) - 1) / 2) * wbar, y, wbar, label=mname)
            ref_iou, ref_map = self.metric("full", "all_occupied_iou"), self.metric("full", "chance_map_visible")
            if ref_iou is not None:
                ax.axhline(100.0 * ref_iou, color="C0", ls="--", lw=0.8, label="IoU of 'all occupied'")
            if ref_map is not None:
                ax.axhline(100.0 * ref_map, color="C3", ls=":", lw=0.8, label="chance mAP (v)")
            ax.set_xticks(x, [f"{c}\n({self.steps(r)} steps)" for c, r in cols])
            ax.set_title(f"ablation: {title}")
            ax.set_ylabel("%")
            ax.grid(axis="y", alpha=0.3)
        axes[0].legend(fontsize=8)
        budget = (f"{self.runner.steps} optimizer steps" if self.runner.steps is not None
                  else f"{self.runner.world.minutes} min of CPU training")
        fig.suptitle(f"LangOcc on the synthetic world, held-out val scenes, {budget} per run "
                     "(values from each run's eval.json)", fontsize=10)
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}{path.suffix}")
        fig.savefig(tmp, dpi=110)
        plt.close(fig)
        os.replace(tmp, path)
        return path


# -------------------------------------------------------------------------------------------------------- main
def main(argv: Optional[list[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--geometry-only"]:
        return geometry_main(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="Work folder (world, runs, evaluations; rerun to resume).")
    ap.add_argument("--minutes", type=float, default=3.0, help="train.max_minutes of every run (and of the quickstart).")
    ap.add_argument("--steps", type=int, default=None,
                    help="Fixed train.max_steps of every row instead of the wall-clock --minutes (comparable rows on a "
                         "machine whose load changes; the quickstart keeps --minutes).")
    ap.add_argument("--jobs", type=int, default=1, choices=(1, 2), help="Rows at a time (2: one thread each).")
    ap.add_argument("--only", default=None, help="Comma-separated rows (default all; see --list).")
    ap.add_argument("--list", action="store_true", help="Print the rows and their commands, run nothing.")
    ap.add_argument("--report-only", action="store_true", help="Only write the report from existing eval.json files.")
    ap.add_argument("--no-quickstart", action="store_true", help="Do not start the quickstart (world must exist).")
    ap.add_argument("--no-start-after", default=None, help="HH:MM (UTC, today): start no row after this time.")
    ap.add_argument("--init", default="none", choices=INITS,
                    help="none: rows from random weights (WORK/rows); lidar-carving: the quickstart's recipe, a LiDAR-"
                         "carving pretrain per architecture then the row from its weights (WORK/rows_carving).")
    ap.add_argument("--report", type=Path, default=None, help="Markdown tables (default WORK/results_tables.md).")
    ap.add_argument("--png", type=Path, default=None, help="Ablation bar charts (default WORK/results_ablations.png).")
    a = ap.parse_args(argv)

    from langocc.config import load_config

    work = a.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    world = World(work, a.minutes)
    preset = snapshot_preset(work)
    h0 = load_config(str(preset)).data.horizon
    rows = make_rows(h0)
    names = list(rows) if not a.only else [n.strip() for n in a.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in rows]
    if unknown:
        ap.error(f"unknown rows {unknown}; rows: {', '.join(rows)}")
    deadline = None
    if a.no_start_after:
        hh, mm = (int(x) for x in a.no_start_after.split(":"))
        deadline = dt.datetime.now(dt.timezone.utc).replace(hour=hh, minute=mm, second=0, microsecond=0)
    runner = Runner(world, rows, a.jobs, deadline, steps=a.steps, init=a.init)
    if a.list:
        for n in names:
            print(f"{n}: {rows[n].label}")
            for c in runner.commands(rows[n]).values():
                print("    " + fmt_cmd(c))
        return 0
    if not a.report_only:
        say(f"work {work}, {a.minutes} min per run, jobs {a.jobs}, load {loadavg()}, rows {names}")
        qs_proc = None if a.no_quickstart else world.start_quickstart()
        status = runner.run(names)
        if qs_proc is not None:
            qs_proc.wait()
        say(f"status: {json.dumps(status)}")
    rep = Report(work, rows, h0, runner)
    md_path = a.report or work / "results_tables.md"
    atomic_write(md_path, rep.markdown())
    png_path = rep.png(a.png or work / "results_ablations.png")
    say(f"report: {md_path}, {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
