"""``surgipose batch MANIFEST.csv [-- TRACK OPTIONS]``: ``surgipose track`` for every video a CSV lists.

One row per video: the columns ``video``, ``camera``, ``masks`` and ``out`` (required) and any other
``surgipose track`` option by its name (``tool``, ``mask_id``, ``max_frames``, ``config``, ``no_overlay``,
...; an empty cell leaves it unset; a flag's cell is true / false).  Options after ``--`` apply to
every row; a row's own cell wins.  Relative paths are relative to the manifest's folder.

Resumable: a row whose ``out`` holds a ``summary.json`` is done and skipped (``--force`` tracks it
again from scratch); one with a ``kinematics.csv`` but no summary (an interrupted run) is resumed.
A row that fails (a missing file, bad masks, ...) is reported and the others go on; the status of
every row is rewritten after each one into ``MANIFEST_status.csv`` beside the manifest (or
``--status FILE``): its line in the manifest, video, out, status (pending, done, skipped, failed,
interrupted), rows (in its kinematics.csv), frames, fps and the tracker's status counts (of this run:
a resumed row's new frames), seconds and the failure's message.  Exit code 0
when no row failed, 1 otherwise, 2 for a manifest that cannot be used (nothing is tracked then).
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import sys
import time
import traceback
from pathlib import Path

REQUIRED = ("video", "camera", "masks", "out")
PATHS = ("video", "camera", "masks", "out", "config")        # columns resolved against the manifest's folder
STATUS_COLS = ("line", "video", "out", "status", "rows", "frames", "fps", "tracked", "reinitialised", "lost", "no_mask",
               "seconds", "message")
INTERRUPTED = "stopped by the user (rerun the batch to resume)"
TRUE, FALSE = ("1", "true", "yes", "y", "on"), ("0", "false", "no", "n", "off")


def register(sub):
    p = sub.add_parser("batch", help="track every video a CSV manifest lists (video, camera, masks, out, ...): "
                                     "one output folder each, resumable, a status file",
                       description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("manifest", help="CSV with a header: video, camera, masks, out, and any surgipose track option")
    p.add_argument("--status", help="where the rows' statuses go (default: MANIFEST_status.csv beside it)")
    p.add_argument("--force", action="store_true", help="track rows again whose output is complete")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="videos tracked side by side, each in its own process with its share of the cores "
                        "(default 1; no progress bars then, a line per finished video)")
    p.add_argument("track_args", nargs=argparse.REMAINDER,
                   help="after --: surgipose track options for every row (e.g. -- --tool lnd.urdf --no-overlay)")
    p.set_defaults(func=run_batch)


def _track_parser():
    from ..cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["track"]


def _options(parser) -> dict:
    """The track parser's options: column name (dest) -> (option string, is a flag)."""
    return {a.dest: (a.option_strings[0], isinstance(a, argparse._StoreTrueAction))
            for a in parser._actions if a.option_strings and a.dest != "help"}


def read_manifest(path: Path, options: dict) -> list[dict]:
    """The manifest's rows as {column: cell} (cells stripped, empty ones dropped, paths made absolute,
    ``_line``: the row's line in the file); a manifest that cannot be used (unreadable, no header, a
    required column missing, an unknown column, two rows with one ``out``): a one-line SurgiposeError
    naming it."""
    from ..errors import SurgiposeError

    try:
        with open(path, newline="", encoding="utf-8-sig") as f:     # (a spreadsheet's byte-order mark)
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise SurgiposeError(f"{path}: cannot read the manifest ({getattr(e, 'strerror', None) or e})") from None
    reader = csv.DictReader(io.StringIO(text))
    cols = [c.strip() for c in (reader.fieldnames or [])]
    missing = [c for c in REQUIRED if c not in cols]
    if missing:
        raise SurgiposeError(f"{path}: the manifest has no column {', '.join(missing)} (its header must name "
                             f"{', '.join(REQUIRED)} and any other surgipose track option)")
    known = set(options) | {"video"}
    unknown = [c for c in cols if c not in known]
    if unknown:
        raise SurgiposeError(f"{path}: unknown column '{unknown[0]}' (not a surgipose track option; those are: "
                             f"{', '.join(sorted(known))})")
    rows, outs = [], {}
    for raw in reader:
        n = reader.line_num              # the manifest's line (a blank line is no row, but a line)
        if None in raw:
            raise SurgiposeError(f"{path}: line {n} has more cells than the header has columns")
        row = {k.strip(): v.strip() for k, v in raw.items() if v is not None and v.strip()}
        if not row:
            continue                     # a blank line
        for c in REQUIRED:
            if c not in row:
                raise SurgiposeError(f"{path}: line {n} has no {c}")
        for c in PATHS:
            if c in row:
                row[c] = os.path.abspath(path.parent / row[c])
        if "tool" in row and row["tool"] != "builtin":
            row["tool"] = os.path.abspath(path.parent / row["tool"])
        if row["out"] in outs:
            raise SurgiposeError(f"{path}: lines {outs[row['out']]} and {n} write to the same out folder {row['out']}")
        outs[row["out"]] = n
        row["_line"] = n
        rows.append(row)
    return rows


def _argv(row: dict, options: dict, common: list) -> list:
    """``surgipose track`` arguments of one manifest row: the common options first, the row's after them
    (a later value wins)."""
    from ..errors import SurgiposeError

    argv = [row["video"], *common]
    for k, v in row.items():
        if k in ("video", "_line"):
            continue
        opt, flag = options[k]
        if flag:
            if v.lower() in TRUE:
                argv.append(opt)
            elif v.lower() not in FALSE:
                raise SurgiposeError(f"line {row['_line']}: {k} is '{v}' (true or false)")
        else:
            argv += [opt, v]
    return argv


def _own_options(args) -> list:
    """The track options for every row, out of what follows the manifest on the command line: there
    (argparse hands all of it on) the batch's own --force / --status are taken first, and everything
    after a ``--`` is the track's."""
    rest = list(args.track_args)
    after = []
    if "--" in rest:
        k = rest.index("--")
        rest, after = rest[:k], rest[k + 1:]
    own = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    own.add_argument("--force", action="store_true")
    own.add_argument("--status")
    own.add_argument("--jobs", type=int)
    ns, rest = own.parse_known_args(rest)
    args.force = args.force or ns.force
    args.status = ns.status or args.status
    args.jobs = ns.jobs if ns.jobs is not None else args.jobs
    return rest + after


def _other_options(parser, argv: list, summary: Path) -> str:
    """For a row done before: "" where its summary.json's ``config_changes`` are what the row's options file
    changes now (or either cannot be told), else a note of both (the row is still skipped)."""
    from ..errors import SurgiposeError
    from .track import option_changes, run_options

    try:
        now = json.loads(json.dumps(option_changes(*run_options(_parse(parser, argv)))))
        before = json.loads(summary.read_text()).get("config_changes")
    except (SurgiposeError, OSError, ValueError, AttributeError):
        return ""
    if before is None or before == now:
        return ""
    return f"; done with other options ({json.dumps(before)} over the defaults, now {json.dumps(now)})"


def _write_status(path: Path, records: list):
    """The rows' statuses as CSV at ``path``, atomically."""
    from ..fileio import write_text

    f = io.StringIO()
    w = csv.DictWriter(f, STATUS_COLS)
    w.writeheader()
    for r in records:
        w.writerow({k: r.get(k, "") for k in STATUS_COLS})
    write_text(path, f.getvalue())


def _parse(parser, argv: list):
    """A row's ``surgipose track`` arguments parsed -> argparse namespace; a bad option: a SurgiposeError
    with argparse's own message (not printed)."""
    from ..errors import SurgiposeError

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return parser.parse_args(argv)
    except SystemExit:
        lines = [ln for ln in err.getvalue().splitlines() if "error:" in ln]
        raise SurgiposeError(lines[-1].split("error:", 1)[1].strip() if lines else "bad track options") from None


def _track_row(parser, argv: list, progress: bool = True) -> dict:
    """One row tracked (its ``surgipose track`` output kept out of the batch's) -> its status fields."""
    from .track import run_track

    args = _parse(parser, argv)
    args.progress = progress
    with contextlib.redirect_stdout(io.StringIO()):    # the summary JSON it prints is in summary.json
        run_track(args)
    from ..table import read_csv

    s = json.loads((Path(args.out) / "summary.json").read_text())
    sc = s.get("status_counts", {})
    # rows: the table's (a resumed row's earlier ones too); frames and the counts: this run's
    return dict(status="done", rows=len(read_csv(Path(args.out) / "kinematics.csv")), frames=s.get("frames"), fps=round(s["fps"], 2) if s.get("fps") else "",
                **{k: sc.get(k, 0) for k in ("tracked", "reinitialised", "lost", "no_mask")})


def run_row(argv: list, out: str, progress: bool = True, parser=None) -> dict:
    """One row, its failures caught (a SurgiposeError's message; any other error's, with its traceback in
    OUT/error.txt: the other rows go on) -> its status fields and seconds.  A KeyboardInterrupt passes."""
    from ..errors import SurgiposeError

    t0 = time.perf_counter()
    try:
        rec = _track_row(parser or _track_parser(), argv, progress)
    except SurgiposeError as e:
        rec = dict(status="failed", message=" ".join(str(e).split()))
    except Exception as e:                   # a bug on one video: reported, the others go on
        rec = dict(status="failed", message=f"{type(e).__name__}: {' '.join(str(e).split())} "
                                            f"(traceback in {Path(out) / 'error.txt'})")
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "error.txt").write_text(traceback.format_exc())
    rec["seconds"] = round(time.perf_counter() - t0, 2)
    return rec


def _worker_init(threads: int):
    """A --jobs worker: its share of the cores for the numeric libraries (set before they load); Ctrl-C is
    the batch's to handle (it stops the workers), not each worker's."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[v] = str(threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(threads)


def run_batch(args):
    from ..errors import SurgiposeError

    manifest = Path(args.manifest)
    parser = _track_parser()
    options = _options(parser)
    common = _own_options(args)
    if args.jobs < 1:
        raise SurgiposeError(f"--jobs {args.jobs}: must be >= 1")
    rows = read_manifest(manifest, options)
    argvs = []
    for row in rows:                     # every row's options made before the first is tracked
        try:
            argvs.append(_argv(row, options, common))
        except SurgiposeError as e:
            raise SurgiposeError(f"{manifest}: {e}") from None
    status = Path(args.status) if args.status else manifest.with_name(manifest.stem + "_status.csv")
    records = [{"line": r["_line"], "video": r["video"], "out": r["out"], "status": "pending"} for r in rows]
    _write_status(status, records)
    todo = []                            # (index, argv) of the rows to track
    for k, (row, argv, rec) in enumerate(zip(rows, argvs, records)):
        out = Path(row["out"])
        if (out / "summary.json").is_file() and not args.force:
            other = _other_options(parser, argv, out / "summary.json")
            rec.update(status="skipped", message="done before (summary.json there; --force tracks it again)" + other)
            if other:
                print(f"warning: {manifest}: line {row['_line']}: {rec['message']}", file=sys.stderr)
            continue
        if (out / "kinematics.csv").is_file() and not args.force:
            argv = argv + ["--resume"]               # an interrupted run: go on after its last row
        todo.append((k, argv))
    _write_status(status, records)
    n_done = 0

    def finished(k, rec):
        nonlocal n_done
        n_done += 1
        records[k].update(rec)
        _write_status(status, records)
        what = (f"failed: {rec['message']}" if rec["status"] == "failed" else
                f"{rec['frames']} frames, {rec['fps']} fps")
        print(f"[{n_done}/{len(todo)}] {rows[k]['video']} -> {rows[k]['out']}: {what}", file=sys.stderr)

    if args.jobs == 1 or len(todo) <= 1:
        for k, argv in todo:
            print(f"{rows[k]['video']} -> {rows[k]['out']}", file=sys.stderr)
            try:
                rec = run_row(argv, rows[k]["out"], parser=parser)
            except KeyboardInterrupt:
                records[k].update(status="interrupted", message=INTERRUPTED)
                _write_status(status, records)
                raise
            finished(k, rec)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        threads = max(1, (os.cpu_count() or 1) // args.jobs)
        # spawn: each worker starts clean (no thread state, CUDA or numba of this process copied over)
        pool = ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                   initargs=(threads,))
        futures = {pool.submit(run_row, argv, rows[k]["out"], False): k for k, argv in todo}
        reported = set()
        try:
            for f in as_completed(futures):
                finished(futures[f], f.result())
                reported.add(futures[f])
        except KeyboardInterrupt:
            # the workers ignore Ctrl-C (_worker_init): stopped here, their rows left to be resumed
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            for k in set(futures.values()) - reported:
                records[k].update(status="interrupted", message=INTERRUPTED)
            _write_status(status, records)
            raise
        pool.shutdown()
    counts = {s: sum(r["status"] == s for r in records) for s in ("done", "skipped", "failed")}
    print(f"batch: {counts['done']} tracked, {counts['skipped']} skipped (done before), {counts['failed']} failed; "
          f"statuses in {status}")
    return 1 if counts["failed"] else 0
