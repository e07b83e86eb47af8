"""Shared by every export: run folders, validation of frames, episodes, atomic output folders.

A RUN_DIR holds ``kinematics.csv`` (the kinematics table) and usually ``summary.json`` (``"video"``:
the source video, relative to the run folder or absolute; optional ``"task"``, ``"video_fps"``) and/or
``video.mp4``.  Invalid frames are rows with no estimate (NaN) or status ``lost`` / ``no_mask``;
missing frames are gaps in the ``frame`` column.  ``on_invalid``:

* ``fail``  - refuse the run (message names the first bad frames);
* ``skip``  - drop the bad rows, keep one episode (time jumps over the gap);
* ``split`` - cut the run at every bad stretch, one episode per valid piece (pieces shorter than
  ``min_length`` frames are dropped).
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SurgiposeError
from ..table import KinematicsTable, read_csv

DEFAULT_TASK = "surgical tool motion"


class ExportError(SurgiposeError):
    pass


@dataclass
class Run:
    dir: Path
    table: KinematicsTable
    summary: dict
    video: Path | None          # None when the run names no video and has no video.mp4

    @property
    def name(self) -> str:
        return self.dir.resolve().name


def load_run(run_dir: str | os.PathLike) -> Run:
    d = Path(run_dir)
    if not d.is_dir():
        raise ExportError(f"{d}: run folder not found")
    csv = d / "kinematics.csv"
    if not csv.is_file():
        raise ExportError(f"{d}: no kinematics.csv in the run folder")
    table = read_csv(csv)
    if len(table) == 0:
        raise ExportError(f"{d}: empty run (kinematics.csv has no rows)")
    summary = {}
    sp = d / "summary.json"
    if sp.is_file():
        try:
            summary = json.loads(sp.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ExportError(f"{sp}: invalid JSON ({e})") from None
        if not isinstance(summary, dict):
            raise ExportError(f"{sp}: expected a JSON object")
    video = None
    if summary.get("video"):
        v = Path(str(summary["video"])).expanduser()
        video = v if v.is_absolute() else (d / v)
        if not video.is_file() and (d / "video.mp4").is_file():
            video = d / "video.mp4"
    elif (d / "video.mp4").is_file():
        video = d / "video.mp4"
    return Run(d, table, summary, video)


@dataclass
class Episode:
    """One exported episode: consecutive rows of a run's table (after validation)."""

    name: str
    run: Run
    rows: np.ndarray                 # indices into run.table
    T: np.ndarray                    # (n, 4, 4) T_frame_tooltip (camera, or PSM base after hand-eye)
    dvrk: np.ndarray                 # (n, 3) wrist_pitch, wrist_yaw, jaw
    task: str
    fps: float
    frame_name: str = "camera"       # 'camera' (OpenCV endoscope frame) or 'psm_base'
    notes: list[str] = field(default_factory=list)

    @property
    def frames(self) -> np.ndarray:
        return self.run.table.frame[self.rows]

    @property
    def time_s(self) -> np.ndarray:
        return self.run.table.time_s[self.rows]

    @property
    def jaw(self) -> np.ndarray:
        return self.dvrk[:, 2]

    def __len__(self):
        return len(self.rows)


def _invalid_reasons(table: KinematicsTable) -> tuple[np.ndarray, list[str]]:
    """Per-row bad flag (invalid estimate or a gap before it) and a readable list of problems."""
    frames = table.frame
    order_ok = np.all(np.diff(frames) > 0)
    if not order_ok:
        dup = frames[1:][np.diff(frames) <= 0]
        raise ExportError(f"{table.source}: frame column is not strictly increasing (frame {int(dup[0])})")
    valid = table.valid
    problems = []
    bad = ~valid
    if bad.any():
        st = table.extras.get("status")
        idx = np.flatnonzero(bad)
        what = [f"{int(frames[i])} ({st[i]})" if st is not None and st[i] else f"{int(frames[i])} (no estimate)"
                for i in idx[:5]]
        problems.append(f"{len(idx)} invalid frame(s): {', '.join(what)}{' ...' if len(idx) > 5 else ''}")
    gaps = np.flatnonzero(np.diff(frames) > 1)
    if len(gaps):
        miss = int(np.sum(np.diff(frames)[gaps] - 1))
        first = [f"{int(frames[g]) + 1}..{int(frames[g + 1]) - 1}" for g in gaps[:3]]
        problems.append(f"{miss} missing frame(s): {', '.join(first)}{' ...' if len(gaps) > 3 else ''}")
    return bad, problems


def _task_for(run: Run, task: str | None, tasks: dict | None) -> str:
    if tasks:
        for key in (str(run.dir), run.name, str(run.dir.resolve())):
            if key in tasks:
                return str(tasks[key])
    if run.summary.get("task"):
        return str(run.summary["task"])
    return task or DEFAULT_TASK


def _fps_for(run: Run) -> float:
    """The video's frame rate (summary.json 'fps' of a track run is its processing speed, not this)."""
    if run.video is not None and run.video.is_file():
        from ..videoread import probe

        return probe(run.video).fps
    if run.summary.get("video_fps"):
        return float(run.summary["video_fps"])
    t = run.table.time_s
    dt = np.diff(t[np.isfinite(t)])
    if len(dt) and np.median(dt) > 0:
        return float(1.0 / np.median(dt))
    raise ExportError(f"{run.dir}: frame rate unknown (no video, no 'video_fps' in summary.json, no time_s)")


def episodes_from_runs(run_dirs, on_invalid: str = "fail", hand_eye: np.ndarray | None = None,
                       task: str | None = None, tasks: dict | None = None, min_length: int = 2,
                       log=None) -> list[Episode]:
    """Load, validate and cut runs into episodes (see the module doc for ``on_invalid``)."""
    if on_invalid not in ("fail", "skip", "split"):
        raise ExportError(f"--on-invalid must be skip, split or fail, not '{on_invalid}'")
    if not run_dirs:
        raise ExportError("no run folders given")
    log = log or (lambda m: None)
    eps: list[Episode] = []
    for rd in run_dirs:
        run = load_run(rd)
        table = run.table
        if hand_eye is not None:
            from ..handeye import table_to_base_frame

            table = table_to_base_frame(table, hand_eye)
            run = Run(run.dir, table, run.summary, run.video)
        bad, problems = _invalid_reasons(table)
        if problems and on_invalid == "fail":
            raise ExportError(f"{run.dir}: " + "; ".join(problems) + " (use --on-invalid skip or split)")
        if problems:
            log(f"{run.dir}: " + "; ".join(problems) + f" -> {on_invalid}")
        good = np.flatnonzero(~bad)
        if on_invalid == "split":
            # break at invalid rows and at gaps in the frame numbers
            pieces, cur = [], []
            for i in range(len(table)):
                if bad[i]:
                    if cur:
                        pieces.append(cur)
                    cur = []
                    continue
                if cur and table.frame[i] - table.frame[cur[-1]] > 1:
                    pieces.append(cur)
                    cur = []
                cur.append(i)
            if cur:
                pieces.append(cur)
            pieces = [np.asarray(p) for p in pieces]
        else:
            pieces = [good] if len(good) else []
        kept = [p for p in pieces if len(p) >= min_length]
        if len(kept) < len(pieces):
            log(f"{run.dir}: dropped {len(pieces) - len(kept)} piece(s) shorter than {min_length} frames")
        if not kept:
            raise ExportError(f"{run.dir}: no valid stretch of at least {min_length} frames to export")
        fps = _fps_for(run)
        tk = _task_for(run, task, tasks)
        dv = table.dvrk
        for k, rows in enumerate(kept):
            name = run.name if len(kept) == 1 else f"{run.name}_part{k:02d}"
            eps.append(Episode(name, run, rows, table.T_camera_tooltip[rows], dv[rows], tk, fps,
                               "psm_base" if hand_eye is not None else "camera"))
    names = [e.name for e in eps]
    if len(set(names)) != len(names):      # same folder name from different parents
        for i, e in enumerate(eps):
            e.name = f"{i:03d}_{e.name}"
    return eps


def next_pose_targets(n: int) -> np.ndarray:
    """Index of the absolute action target for each step: the next step (the last repeats itself)."""
    return np.minimum(np.arange(n) + 1, n - 1)


@contextlib.contextmanager
def atomic_output_dir(out: str | os.PathLike, overwrite: bool = False):
    """Yield a temp folder beside ``out``; on success it replaces ``out``, on error it is removed."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise ExportError(f"{out}: already exists (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink()


def episode_frames(ep: Episode, size: tuple[int, int] | None = None):
    """Yield the RGB frames (uint8 H x W x 3) of an episode's rows from its video, in order (the tracked
    part of each frame where summary.json has a ``"region"``: one half of a stereo video)."""
    import cv2

    from ..videoread import iter_frames

    if ep.run.video is None:
        raise ExportError(f"{ep.run.dir}: no video (set \"video\" in summary.json or put video.mp4 in the run)")
    if not ep.run.video.is_file():
        raise ExportError(f"{ep.run.dir}: video {ep.run.video} not found")
    want = [int(f) for f in ep.frames]
    pos = 0
    last = -1
    region = ep.run.summary.get("region")      # the part of each frame that was tracked (track --stereo)
    if region is not None:
        try:
            region = tuple(int(v) for v in region)
        except (TypeError, ValueError):
            region = ()
        if len(region) != 4:
            raise ExportError(f"{ep.run.dir / 'summary.json'}: \"region\" must be [x0, y0, width, height]")
    for i, rgb, _t in iter_frames(ep.run.video, start=want[0], stop=want[-1] + 1, region=region):
        last = i
        if i != want[pos]:
            continue
        if size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(size):
            rgb = cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA)
        yield rgb
        pos += 1
        if pos == len(want):
            return
    raise ExportError(f"{ep.run.video}: the video ends at frame {last} but the table needs frame {want[pos]}")


def parse_size(text: str | None) -> tuple[int, int] | None:
    """'WxH' -> (W, H)."""
    if not text:
        return None
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ExportError(f"--resize '{text}': expected WIDTHxHEIGHT, e.g. 320x240") from None
    if w <= 0 or h <= 0:
        raise ExportError(f"--resize '{text}': sizes must be positive")
    return w, h
