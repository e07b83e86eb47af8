"""Tracker: statuses, no_mask frames, incremental CSV + resume, and the CLI's checks."""
import shutil

import numpy as np
import pytest
import torch

from surgipose.camera import Camera


@pytest.fixture(scope="module")
def video(tmp_path_factory, builtin_tool):
    from surgipose.synth.video import render_video

    cam = Camera(np.array([[450.0, 0, 159.5], [0, 450.0, 119.5], [0, 0, 1]]), 320, 240)
    out = tmp_path_factory.mktemp("trackvid")
    paths = render_video(out / "v", builtin_tool, cam, "tissue_lift", n_frames=60, seed=2)   # 2 s of motion
    return cam, paths


def _run(builtin_tool, cam, paths, out_csv, drop=(), resume=False, stop=8, initial=True):
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.track import track_frames
    from surgipose.videoread import iter_frames

    gt = read_csv(paths["gt"])
    ms = MaskSource(paths["masks"])
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    masks = lambda i: None if i in drop else ms[i]
    init = (gt.T_camera_shaft[0], gt.q[0]) if initial else None
    return gt, track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, stop), masks, out_csv,
                            resume=resume, initial=init)


def _recording(ms, now):
    """A mask callback that reads ``ms`` and records each frame asked in ``now`` (with ``read_ahead=0``,
    the frame the tracker works on)."""
    def mask(i):
        now.append(i)
        return ms[i]
    return mask


def _tip_blob(m, radius):
    """A mask with a disc of ``radius`` px added at its rightmost pixel (the tool tip in these videos)."""
    ys, xs = np.nonzero(m)
    k = int(np.argmax(xs))
    yy, xx = np.mgrid[: m.shape[0], : m.shape[1]]
    return m | ((yy - ys[k]) ** 2 + (xx - xs[k]) ** 2 <= radius ** 2)


def _patch_search(monkeypatch, trk, now, alts, recheck, scan=lambda *a, **k: None, gain=False):
    """The tracker's wrist / jaw search replaced by ``recheck`` and ``scan``, and each frame's second start
    (``_one``'s ``alt``, with its ``alt_gain`` where ``gain``) recorded in ``alts`` under the frame being
    fitted (``now[-1]``: the mask callback appends it)."""
    one = trk._one

    def spy(*a, **k):
        if k.get("alt") is not None:
            alts[now[-1]] = (*k["alt"], k.get("alt_gain", 1.0)) if gain else k["alt"]
        return one(*a, **k)

    monkeypatch.setattr(trk, "joint_recheck", recheck)
    monkeypatch.setattr(trk, "jaw_scan", scan)
    monkeypatch.setattr(trk, "_one", spy)


def _blob_at_20(ms, now):
    """The mask callback of the search tests: records the frame being fitted in ``now``; frame 20's mask
    gains a 4-px blob at the tip (a cost rise there runs the wrist / jaw search)."""
    def mask(i):
        now.append(i)
        return _tip_blob(ms[i], 4) if i == 20 else ms[i]
    return mask


def _answer_at_20(now, dq):
    """A wrist / jaw search (``joint_recheck``'s signature) whose answer at frame 20 is the track's state with
    its joints moved by ``dq``, at cost 0 (a win); no answer elsewhere."""
    def recheck(renderer, model, camera, m, win, Ks, obs, T, q, ccfg):
        return (T, q + np.asarray(dq, float), 0.0, 1.0) if now[-1] == 20 else None
    return recheck


def _assert_information_matches(info, renderer, cam, est, masks, cfg=None):
    """The information the tracker made as it wrote each row equals what tracked_information computes
    from the written table (every valid row; its state read back from the CSV)."""
    from surgipose.track import tracked_information

    H, cost = tracked_information(renderer, est, cam, masks, cfg)
    rows = [i for i in range(len(est)) if est.valid[i]]
    assert rows and sorted(info) == sorted(int(est.frame[i]) for i in rows)
    for i in rows:
        h, c = info[int(est.frame[i])]
        np.testing.assert_allclose(h, H[i], rtol=1e-9, atol=1e-12 * np.abs(H[i]).max())
        assert c == pytest.approx(cost[i], rel=1e-9, abs=1e-15)


def test_track_statuses_and_accuracy(tmp_path, builtin_tool, video):
    from surgipose.evaluate import evaluate
    from surgipose.table import read_csv

    cam, paths = video
    gt, summ = _run(builtin_tool, cam, paths, tmp_path / "k.csv", drop=(3,))
    assert summ["frames"] == 8 and summ["status_counts"]["no_mask"] == 1
    est = read_csv(tmp_path / "k.csv")
    st = list(est.extras["status"])
    assert st[3] == "no_mask" and np.isnan(est.T_camera_tooltip[3]).all()      # reported, not faked
    assert all(s in ("tracked", "reinitialised") for i, s in enumerate(st) if i != 3)
    # each fitted row's standard deviations (information_sd); none for the frame without a mask
    sd = np.stack([np.asarray(est.extras[c], float) for c in ("pitch_sd", "yaw_sd", "jaw_sd", "tip_sd")], 1)
    fit = np.delete(sd, 3, 0)
    assert np.isnan(sd[3]).all() and np.isfinite(fit).all() and np.all(fit > 0)
    assert np.all(fit[:, :3] < 1.0) and np.all(fit[:, 3] < 0.02)
    from surgipose.table import KinematicsTable

    gt8 = KinematicsTable(gt.frame[:8], gt.time_s[:8], gt.T_camera_shaft[:8], gt.q[:8], gt.T_camera_tooltip[:8],
                          {k: v[:8] for k, v in gt.extras.items()})
    res = evaluate(est, gt8, model=builtin_tool)
    assert res["n_failed"] == 1
    assert res["ade_mm"] < 5.0


def test_searches_back_off_while_no_tool_is_found(tmp_path, builtin_tool, video, monkeypatch):
    """Masks of something else for 12 frames: three searches find no tool, then the frames between
    searches are reported lost without one (1, 2, 4 frames: each search costs seconds); the tool's own
    masks are searched again as the back-off allows and tracked.  (The searches on the other masks
    fail at once here, as the coarse estimator does on a mask it cannot read: the schedule is tested.)"""
    import cv2

    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.track import track_frames
    from surgipose.videoread import iter_frames

    cam, paths = video
    ms = MaskSource(paths["masks"])
    blob = np.zeros((cam.height, cam.width), bool)
    cv2.circle(blob.view(np.uint8), (60, 170), 40, 1, -1)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    real, calls = trk.coarse_estimate, []

    def coarse(renderer, model, camera, mask, *a, **k):
        calls.append(len(calls))
        if mask.sum() == blob.sum() and (mask == blob).all():
            raise ValueError("no tool in this mask")
        return real(renderer, model, camera, mask, *a, **k)

    monkeypatch.setattr(trk, "coarse_estimate", coarse)
    summ = track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 16),
                        lambda i: blob if i < 12 else ms[i], tmp_path / "k.csv")
    st = list(read_csv(tmp_path / "k.csv").extras["status"])
    assert st[:12] == ["lost"] * 12 and summ["lost_unsearched"] == 7     # searched on frames 0, 1, 2, 4, 7
    assert st[12] == "reinitialised" and st[13:] == ["tracked"] * 3 and len(calls) == 6
    calls.clear()
    summ = track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 13), lambda i: blob if i < 12 else ms[i],
                        tmp_path / "k0.csv", trk.TrackConfig(lost_backoff_after=0))        # off: every frame
    assert summ["lost_unsearched"] == 0 and len(calls) == 13


@pytest.mark.parametrize("two_pass", [False, True])
def test_track_cli_warns_when_most_frames_are_lost(tmp_path, video, monkeypatch, capsys, two_pass):
    """(--two-pass: no estimate to track backward from; kinematics.csv is the forward pass's rows.)"""
    import json

    import cv2

    import surgipose.track as trk
    from surgipose.cli import main

    cam, paths = video
    (tmp_path / "m").mkdir()
    for i in range(6):
        blob = np.zeros((cam.height, cam.width), np.uint8)
        cv2.circle(blob, (60 + 5 * i, 170), 40, 255, -1)
        cv2.imwrite(str(tmp_path / "m" / f"{i:05d}.png"), blob)

    def no_tool(*a, **k):
        raise ValueError("no tool in this mask")

    monkeypatch.setattr(trk, "coarse_estimate", no_tool)
    assert main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(tmp_path / "m"),
                 "--out", str(tmp_path / "o"), "--no-overlay", "--max-frames", "6"] + ["--two-pass"] * two_pass) == 0
    err = capsys.readouterr().err
    assert "warning: 6 of 6 frames with a mask are lost (no fit): is builtin the instrument" in err
    from surgipose.table import read_csv

    assert list(read_csv(tmp_path / "o" / "kinematics.csv").extras["status"]) == ["lost"] * 6
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary.get("backward", {}).get("note") == ("no estimate to track backward from" if two_pass else None)


def test_track_resume_continues_after_last_row(tmp_path, builtin_tool, video):
    from surgipose.table import read_csv

    cam, paths = video
    out = tmp_path / "k.csv"
    _run(builtin_tool, cam, paths, out, stop=4)
    with open(out, "a") as f:
        f.write("4,0.13,0.01")          # an interrupted, partial row
    _, summ = _run(builtin_tool, cam, paths, out, resume=True, initial=False, stop=8)
    est = read_csv(out)
    assert list(est.frame) == list(range(8))
    assert summ["frames"] == 4          # only frames 4..7 were processed on resume


def test_a_resumed_run_continues_its_last_rows_track(tmp_path, builtin_tool, video):
    """A resume takes over what its table tells of the track (the last row's motion, what the video's fits
    cost, the search schedules' last frames): the frames after the interruption are fitted as the
    uninterrupted run fits them (before, the first of them started unmoved and without the priors)."""
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.track import TrackConfig, track_frames
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt = read_csv(paths["gt"])
    ms = MaskSource(paths["masks"])
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = TrackConfig(joint_recheck_every=0, twin_frames=0, backfill=0, report_sd=False)
    init = (gt.T_camera_shaft[0], gt.q[0])

    def run(out, stop, resume=False):
        return track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, stop), lambda i: ms[i], out, cfg,
                            resume=resume, initial=init)

    run(tmp_path / "whole.csv", 10)
    run(tmp_path / "cut.csv", 6)
    assert run(tmp_path / "cut.csv", 10, resume=True)["frames"] == 4
    whole, cut = read_csv(tmp_path / "whole.csv"), read_csv(tmp_path / "cut.csv")
    assert list(cut.frame) == list(range(10)) and list(cut.extras["status"]) == list(whole.extras["status"])
    np.testing.assert_allclose(cut.T_camera_tooltip, whole.T_camera_tooltip, atol=1e-9)
    np.testing.assert_allclose(cut.q, whole.q, atol=1e-9)


def test_the_resumed_track_read_from_a_table():
    """What a resume takes over (track._resumed_track): the last estimate, the motion only between two
    consecutive tracked rows, the last 15 tracked costs, the last re-initialisation, a jaw hidden within
    the regain window (and the searches due where the last row shows it again)."""
    from surgipose.table import KinematicsTable
    from surgipose.track import TrackConfig, _resumed_track

    n = 20
    T = np.repeat(np.eye(4)[None], n, 0)
    T[:, 2, 3] = 0.1 + 0.001 * np.arange(n)
    q = np.zeros((n, 3))
    status = np.array(["reinitialised"] + ["tracked"] * 16 + ["no_mask", "reinitialised", "tracked"], dtype=object)
    T[17] = np.nan
    q[17] = np.nan
    loss = np.arange(n, dtype=float)
    sd = np.full(n, np.radians(5.0))
    t = KinematicsTable(np.arange(n), np.arange(n) / 30.0, T, q, T.copy(),
                        {"status": status, "loss": loss, "jaw_sd": sd})
    cfg = TrackConfig()
    got = _resumed_track(t, lambda k: k, cfg)
    assert got["prev_ok"] == 19 and got["last_init"] == 18 and got["prev"][0][2, 3] == T[19, 2, 3]
    assert got["vel"] is not None and got["vel"][1][2, 3] == T[18, 2, 3]      # 18 -> 19: consecutive, 19 tracked
    assert got["recent"] == [float(k) for k in range(3, 17)] + [19.0]        # tracked rows only, the last 15
    assert got["blind_at"] is None and got["regain"] == 0
    status[19] = "reinitialised"                                               # a jump, not motion
    assert _resumed_track(t, lambda k: k, cfg)["vel"] is None
    status[19] = "tracked"
    sd[10] = np.radians(60.0)                                                  # hidden at 10, seen at 11
    assert _resumed_track(t, lambda k: k, cfg)["blind_at"] is None
    sd[11:] = np.radians(30.0)                                                 # ... not seen after it: still hidden
    assert _resumed_track(t, lambda k: k, cfg)["blind_at"] == 10
    sd[19] = np.radians(5.0)                                                   # the last row shows it again
    got = _resumed_track(t, lambda k: k, cfg)
    assert got["blind_at"] is None and got["regain"] == cfg.regain_checks
    assert _resumed_track(t, lambda k: k, TrackConfig(regain_window=5))["regain"] == 0   # too long ago
    status[:] = "lost"
    assert _resumed_track(t, lambda k: k, cfg) is None


def test_track_cli_rejects_mismatched_camera(tmp_path, video, capsys):
    from surgipose.camera_io import write_ros_camera_info
    from surgipose.cli import main

    cam, paths = video
    bad = Camera.default()
    write_ros_camera_info(bad, tmp_path / "cam.yaml")
    rc = main(["track", str(paths["video"]), "--camera", str(tmp_path / "cam.yaml"), "--masks", str(paths["masks"]),
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "640x480" in err[0]


def test_track_cli_rejects_an_even_smoothing_window_before_tracking(tmp_path, video, capsys):
    from surgipose.cli import main

    cam, paths = video
    rc = main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
               "--out", str(tmp_path / "o"), "--smooth", "4"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--smooth 4" in err[0] and not (tmp_path / "o").exists()


def test_track_cli_options_file(tmp_path, video, capsys):
    """--config sets tracker options (here: no standard deviations), summary.json lists what differs
    from the defaults, a resumed run with other options warns, and a bad file stops before any output."""
    import json

    from surgipose.cli import main
    from surgipose.table import read_csv

    cam, paths = video
    (tmp_path / "a.yaml").write_text("report_sd: false\ntwin_margin: 0.2\nsmooth: {window: 3, method: median}\n")
    args = ["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
            "--out", str(tmp_path / "o"), "--no-overlay", "--max-frames", "4"]
    assert main(args + ["--config", str(tmp_path / "a.yaml")]) == 0
    summ = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summ["config_changes"] == {"report_sd": False, "twin_margin": 0.2,
                                      "smooth": {"window": 3, "method": "median"}}
    # the file's smoother: a 3-frame running median of the table (dVRK joints, shaft origin)
    assert summ["smoothed"]["window_frames"] == 3 and summ["smoothed"]["method"] == "median"
    sm = read_csv(tmp_path / "o" / "kinematics_smoothed.csv")
    raw = read_csv(tmp_path / "o" / "kinematics.csv")
    np.testing.assert_allclose(sm.dvrk[1], np.median(raw.dvrk[:3], axis=0), atol=1e-9)
    np.testing.assert_allclose(sm.T_camera_shaft[1, :3, 3], np.median(raw.T_camera_shaft[:3, :3, 3], axis=0), atol=1e-9)
    args += ["--smooth", "0"]
    assert summ["config_file"] == str(tmp_path / "a.yaml")
    import surgipose
    import torch

    # what produced the numbers (surgipose.environment.versions)
    assert summ["versions"]["surgipose"] == surgipose.__version__ and summ["versions"]["torch"] == torch.__version__
    est = read_csv(tmp_path / "o" / "kinematics.csv")
    assert len(est) == 4 and np.isnan(est.extras["jaw_sd"]).all()      # (the column stays, empty)
    assert json.loads((tmp_path / "o" / "options.json").read_text())["config_changes"] == summ["config_changes"]
    capsys.readouterr()
    (tmp_path / "o" / "summary.json").unlink()            # as if interrupted: options.json tells what it used
    assert main(args[:-3] + ["6", "--smooth", "0", "--resume"]) == 0      # the defaults now: the warning says so
    err = capsys.readouterr().err
    assert "the run before used other tracker options" in err and '"twin_margin": 0.2' in err
    assert len(read_csv(tmp_path / "o" / "kinematics.csv")) == 6
    (tmp_path / "b.yaml").write_text("twin_margn: 0.2\n")
    bad = [str(tmp_path / "o2") if a == str(tmp_path / "o") else a for a in args]
    bad += ["--config", str(tmp_path / "b.yaml")]
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "b.yaml: unknown key 'twin_margn'" in err[0] and "twin_margin" in err[0]
    assert not (tmp_path / "o2").exists()


def test_overlay_video_and_trajectory_plot(tmp_path, builtin_tool, video):
    from surgipose.overlay import write_overlay, write_trajectory_plot
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    _run(builtin_tool, cam, paths, tmp_path / "k.csv", drop=(2,))
    est = read_csv(tmp_path / "k.csv")
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    ov = write_overlay(paths["video"], est, builtin_tool, r, cam, tmp_path / "overlay.mp4")
    frames = list(iter_frames(ov))
    assert len(frames) == len(list(iter_frames(paths["video"])))
    # frame 0 is tracked: its drawn contour is green (status colour), frame 2 (no mask) has none
    f0, f2 = frames[0][1].astype(int), frames[2][1].astype(int)
    green = lambda f: ((f[..., 1] > 180) & (f[..., 0] < 80) & (f[..., 2] < 80)).sum()
    assert green(f0) > 50 and green(f2) < green(f0) / 5
    png = write_trajectory_plot(est, tmp_path / "trajectory.png")
    assert png.stat().st_size > 10_000 and not (tmp_path / "trajectory.partial.png").exists()


@pytest.mark.parametrize("win_at,expected", [(None, [0, 10, 30]), (10, [0, 10, 15, 25])])
def test_joint_recheck_gap_doubles_until_a_search_wins(tmp_path, builtin_tool, video, monkeypatch, win_at, expected):
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    calls, now = [], []

    mask = _recording(ms, now)

    def recheck(renderer, model, camera, mask, win, Ks, obs, T, q, ccfg):
        frame = now[-1]
        calls.append(frame)
        return (T, q, 0.0, 1.0) if frame == win_at else None      # a "win": cost 0 at the tracked state

    monkeypatch.setattr(trk, "joint_recheck", recheck)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    summ = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 45), mask,
                            tmp_path / "k.csv", trk.TrackConfig(twin_frames=0, joint_recheck_every=5, read_ahead=0),  # frame marked by the mask callback
                            initial=(gt.T_camera_shaft[0], gt.q[0]))
    assert summ["status_counts"]["tracked"] == 45
    assert calls == expected           # gaps 5, 10, 20 ... frames; back to 5 after a win
    assert summ["joint_checks"] == {"run": len(expected), "kept": int(win_at is not None)}


@pytest.mark.parametrize("jaw_step,ratio,gain,blob,kept", [
    (0.7, 0.85, 0.8, 0, False), (0.7, 0.5, 0.8, 0, True), (0.2, 0.85, 0.8, 0, True), (0.7, 0.85, 0.0, 0, True),
    (0.7, 0.85, 0.8, 4, True), (0.7, 0.5, 0.8, 7, False)])
def test_a_noisy_videos_scheduled_search_keeps_a_jump_on_strong_evidence_only(
        tmp_path, builtin_tool, video, monkeypatch, jaw_step, ratio, gain, blob, kept):
    """On a noisy video (the cones cost 7e-4 here, above clean_cost) the scheduled wrist / jaw search's
    answer that jumps from the track (jaw_1 +40 deg: the dVRK jaw by 40, more than ``jump_joint_deg``) is
    kept only where it costs under ``noisy_jump_gain`` (0.8) x the track's fit of that frame and the frame
    is not suspect (a 7-px blob at the tip: 4.4x the recent cost); a smaller step needs the usual 0.9 x, and
    so does a jump where a cost rise ran the search (a 4-px blob, 1.6x: the answer is the next frame's
    second start, as in the test below)."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, checks, alts, won, own = [], [], {}, {}, {}

    def mask(i):
        now.append(i)
        m = ms[i]
        return _tip_blob(m, blob) if blob and i == 20 else m

    def recheck(renderer, model, camera, m, win, Ks, obs, T, q, ccfg):
        checks.append(now[-1])
        if now[-1] != 20 or "cost" not in own:
            return None
        won["state"] = (T, q + np.array([0.0, jaw_step, 0.0]))
        return (*won["state"], ratio * own["cost"], 1.0)     # ratio x the track's own fit of frame 20

    _patch_search(monkeypatch, trk, now, alts, recheck)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0 if blob == 4 else 10,
                          joint_rise_noisy=1.5 if blob == 4 else 0.0, noisy_jump_gain=gain,
                          read_ahead=0)      # the mask callback marks the frame being fitted
    run = lambda out: trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 22), mask, out, cfg,
                                       initial=(gt.T_camera_shaft[0], gt.q[0]))
    run(tmp_path / "own.csv")            # the track's own fit of frame 20 (no answer yet)
    own["cost"] = float(read_csv(tmp_path / "own.csv").extras["loss"][20])
    checks.clear()
    alts.clear()
    summ = run(tmp_path / "k.csv")
    assert checks == ([20] if blob == 4 else [0, 20]) and summ["joint_checks"]["kept"] == int(kept)
    est = read_csv(tmp_path / "k.csv")
    if not kept:                         # neither that frame's fit nor the next frame's start
        assert np.abs(est.q[20] - won["state"][1]).max() > 0.3
        assert all(np.abs(a[1] - won["state"][1]).max() > 0.3 for a in alts.values())
    elif blob == 4:                      # the rise's search: the next frame's second start
        np.testing.assert_array_equal(alts[21][1], won["state"][1])
    else:                                # the scheduled search's answer replaces the frame's fit
        assert est.extras["loss"][20] == pytest.approx(ratio * own["cost"])
        np.testing.assert_allclose(est.q[20], won["state"][1], atol=1e-6)


@pytest.mark.parametrize("rise,clean,expected", [(3.0, 1e-2, [20]), (0.0, 1e-2, []), (3.0, 1e-4, [])])
def test_a_cost_rise_on_a_clean_video_searches_the_jaws(tmp_path, builtin_tool, video, monkeypatch, rise, clean,
                                                         expected):
    """A fit costing 3x the recent ones (a frame whose mask is dilated) runs the wrist / jaw search with
    the jaw scan, on a clean video only (recent costs under clean_cost; the cones cost 7e-4 on this
    video), never with joint_rise 0."""
    import scipy.ndimage as ndi

    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, scans = [], []

    def mask(i):
        now.append(i)
        m = ms[i]
        return ndi.binary_dilation(m, iterations=3) if i == 20 else m

    def scan(renderer, model, camera, m, win, T, q, ccfg, yaw=True):
        scans.append(now[-1])
        return None

    motion, qv = trk._motion, []

    def spy(vel, q_velocity):
        qv.append(q_velocity)
        return motion(vel, q_velocity)

    monkeypatch.setattr(trk, "jaw_scan", scan)
    monkeypatch.setattr(trk, "_motion", spy)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, joint_rise=rise, jaw_scan=True, clean_cost=clean,
                          read_ahead=0)      # the mask callback marks the frame being fitted
    summ = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 24), mask, tmp_path / "k.csv", cfg,
                            initial=(gt.T_camera_shaft[0], gt.q[0]))
    assert scans == expected
    assert summ["joint_checks"]["run"] == len(expected)
    # the joints' velocity predicts their start on the clean video only
    assert (cfg.q_velocity in qv) == (clean > 1e-3) and set(qv) <= {0.0, cfg.q_velocity}


@pytest.mark.parametrize("radius,rise,defer,expected", [(4, 1.5, True, [20]), (7, 1.5, True, []), (4, 0.0, True, []),
                                                         (4, 1.5, False, [20])])
def test_a_smaller_cost_rise_on_a_noisy_video_searches_and_the_next_frame_decides(
        tmp_path, builtin_tool, video, monkeypatch, radius, rise, defer, expected):
    """On a noisy video (recent costs above clean_cost; the cones cost 7e-4 here) a fit costing 1.5x - 2x
    the recent median (a 4-px blob at the tip: 1.6x) runs the wrist / jaw search, jaw scan included; a
    frame costing more (a 7-px blob: 4.4x, a bad mask) is left to the suspect rule.  The search's
    winning answer is not that frame's fit but the next frame's second start (``alt``, kept where it fits
    that frame 10 % better than the track, ``joint_gain``); with
    ``joint_rise_defer`` off it replaces the frame's fit, as on a clean video."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, checks, scans, alts = [], [], [], {}

    def mask(i):
        now.append(i)
        m = ms[i]
        return _tip_blob(m, radius) if i == 20 else m

    won = {}

    def recheck(renderer, model, camera, m, win, Ks, obs, T, q, ccfg):
        checks.append(now[-1])
        won["state"] = (T, q + np.array([0.0, 0.2, 0.0]))
        return (*won["state"], 0.0, 1.0)          # a "win": cost 0

    _patch_search(monkeypatch, trk, now, alts, recheck, lambda *a, **k: scans.append(now[-1]) and None, gain=True)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, joint_rise_noisy=rise, joint_rise_defer=defer,
                          read_ahead=0)      # the mask callback marks the frame being fitted
    summ = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 24), mask, tmp_path / "k.csv", cfg,
                            initial=(gt.T_camera_shaft[0], gt.q[0]))
    assert checks == expected and scans == expected
    assert summ["joint_checks"] == {"run": len(expected), "kept": len(expected)}
    est = read_csv(tmp_path / "k.csv")
    if not expected:                              # (a suspect frame's next one may still start from the good
        assert not won                            # state before it: TrackConfig.second_start)
    elif defer:                                   # frame 20 keeps its own fit; frame 21 also starts from the answer,
        assert est.extras["loss"][20] > 0 and list(alts) == [21]     # which must fit it 10 % better to be kept
        np.testing.assert_array_equal(alts[21][1], won["state"][1])
        assert alts[21][2] == cfg.joint_gain
    else:
        assert est.extras["loss"][20] == 0.0 and not alts
        np.testing.assert_allclose(est.q[20], won["state"][1], atol=1e-6)


@pytest.mark.parametrize("confirm,favour,adopted", [(2, {21}, None), (2, {21, 22}, 22), (1, {21}, 21)])
def test_a_deferred_answer_that_jumps_must_win_two_frames_in_a_row(tmp_path, builtin_tool, video, monkeypatch,
                                                                    confirm, favour, adopted):
    """A noisy video's deferred search answer that jumps from the track (both jaws +40 deg: the dVRK yaw by
    more than ``jump_joint_deg``) is kept only once its fit has won ``joint_rise_confirm`` (2) frames in a
    row; until then the frame keeps the track's fit and the answer's fit is the next frame's second start.
    The answer's basin (a yaw 20 deg or more above the truth's) is made to cost a tenth on the ``favour``
    frames: a noise-favoured wrong yaw that wins one frame and loses the next is never taken."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, alts = [], {}

    mask = _blob_at_20(ms, now)
    recheck = _answer_at_20(now, [0.0, 0.7, 0.7])

    lm = trk.refine_lm
    yaw = lambda q: (q[..., 1] + q[..., 2]) / 2

    def favoured(*a, **k):
        res = lm(*a, **k)
        if now[-1] in favour and float(yaw(res.q[0])) > yaw(gt.q[now[-1]]) + 0.35:
            res.loss = res.loss * 0.1
        return res

    _patch_search(monkeypatch, trk, now, alts, recheck)
    monkeypatch.setattr(trk, "refine_lm", favoured)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, joint_rise_confirm=confirm, read_ahead=0)
    summ = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 24), mask, tmp_path / "k.csv", cfg,
                            initial=(gt.T_camera_shaft[0], gt.q[0]))
    est = read_csv(tmp_path / "k.csv")
    off = yaw(est.q) - yaw(gt.q[: len(est)])         # the yaw's error: ~0.7 rad where the answer was taken
    assert 21 in alts and yaw(alts[21][1]) > yaw(gt.q[20]) + 0.6      # frame 21 starts from the answer too
    assert (22 in alts) == (confirm == 2)            # held at 21: its fit there is frame 22's second start
    taken = [i for i in range(20, 24) if off[i] > 0.35]
    assert (taken[0] if taken else None) == adopted      # (an exact mask may pull it back later)
    assert summ["second_starts"]["held"] == (1 if confirm == 2 else 0)


@pytest.mark.parametrize("lines", [1, 2])
def test_a_noisy_videos_search_refines_noisy_jaw_lines_of_the_scan(tmp_path, builtin_tool, video, monkeypatch, lines):
    """On a noisy video the search refines the best ``TrackConfig.noisy_jaw_lines`` of the jaw scan's lines
    (2: each jaw's; a jaw hidden behind the other parts can be the second line's).  Here the second line's
    fit is made to cost nothing: it is the answer where it is refined, and never refined with 1."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, alts, scanned, refined = [], {}, {}, []

    mask = _blob_at_20(ms, now)

    def scan(renderer, model, camera, m, win, T, q, ccfg, yaw=True):
        assert not yaw                                # noisy: the two jaws' lines alone
        scanned["q"] = np.array([q + [0.0, 0.2, 0.0], q + [0.0, 0.0, -0.2]])
        return scanned["q"]

    lm = trk.refine_lm

    def spy(renderer, model, Ks, obs, T0, q0, lcfg, **kw):
        res = lm(renderer, model, Ks, obs, T0, q0, lcfg, **kw)
        hit = [k for k, ql in enumerate(scanned.get("q", [])) if now[-1] == 20 and np.allclose(q0.numpy(), ql)]
        refined.extend(hit)
        if hit == [1]:
            res.loss = res.loss * 0.0
        return res

    _patch_search(monkeypatch, trk, now, alts, lambda *a, **k: None, scan)
    monkeypatch.setattr(trk, "refine_lm", spy)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, joint_rise_defer=False, noisy_jaw_lines=lines,
                          read_ahead=0)
    summ = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 22), mask, tmp_path / "k.csv", cfg,
                            initial=(gt.T_camera_shaft[0], gt.q[0]))
    assert sorted(refined) == list(range(lines)) and summ["joint_checks"]["run"] == 1
    loss = read_csv(tmp_path / "k.csv").extras["loss"][20]
    assert (loss == 0.0) == (lines == 2)          # the second line's fit is frame 20's where it was refined


@pytest.mark.parametrize("name", ["noisy_jaw_lines", "twin_margin", "twin_max_frames"])
def test_track_rejects_a_negative_count_or_margin(tmp_path, builtin_tool, video, name):
    import surgipose.track as trk

    cam, paths = video
    with pytest.raises(ValueError, match=name):
        trk.track_frames(None, builtin_tool, cam, [], lambda i: None, tmp_path / "k.csv",
                         trk.TrackConfig(**{name: -1}))


@pytest.mark.parametrize("favour", ["held", "moved"])
def test_a_deferred_answer_is_fitted_from_its_state_and_moved_with_the_track(tmp_path, builtin_tool, video,
                                                                             monkeypatch, favour):
    """The next frame fits a deferred search answer twice: from the answer's own state and from it moved by
    the track's constant-velocity step (as the track's own start is); the lower cost of the two is the
    second start's fit.  Here each of them in turn is made to cost nothing, and that fit must be kept."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, alts, starts = [], {}, []

    mask = _blob_at_20(ms, now)
    recheck = _answer_at_20(now, [0.0, 0.3, 0.3])

    lm = trk.refine_lm

    def spy(renderer, model, Ks, obs, T0, q0, lcfg, **kw):
        res = lm(renderer, model, Ks, obs, T0, q0, lcfg, **kw)
        if now[-1] == 21 and 21 in alts and np.allclose(q0.numpy(), alts[21][1]):
            moved = not np.allclose(T0.numpy()[:3, 3], alts[21][0][:3, 3])
            starts.append(moved)
            if moved == (favour == "moved"):
                res.loss = res.loss * 0.0
        return res

    _patch_search(monkeypatch, trk, now, alts, recheck)
    monkeypatch.setattr(trk, "refine_lm", spy)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, joint_rise_confirm=1, read_ahead=0)
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 23), mask, tmp_path / "k.csv", cfg,
                     initial=(gt.T_camera_shaft[0], gt.q[0]))
    assert sorted(starts) == [False, True]            # both starts fitted at frame 21
    est = read_csv(tmp_path / "k.csv")
    assert est.extras["loss"][21] == 0.0              # and the cheaper one kept


@pytest.mark.parametrize("grace,expected", [(1, [8]), (0, [7])])
def test_a_suspect_fit_after_a_one_frame_mask_gap_waits_for_the_next_frame(tmp_path, builtin_tool, video,
                                                                           monkeypatch, grace, expected):
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, calls = [], []

    def mask(i):
        now.append(i)
        return None if i == 6 else ms[i]

    suspect, coarse = trk._suspect, trk.coarse_estimate
    monkeypatch.setattr(trk, "_suspect", lambda cfg, usual: 1e-12 if now[-1] in (7, 8) else suspect(cfg, usual))
    monkeypatch.setattr(trk, "coarse_estimate", lambda *a, **k: calls.append(now[-1]) or coarse(*a, **k))
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, gap_grace=grace, lost_factor=1e12, read_ahead=0)   # frames 7, 8: suspect, not far off
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 10), mask, tmp_path / "k.csv", cfg,
                     initial=(gt.T_camera_shaft[0], gt.q[0]))
    assert calls == expected           # after the gap the search waits for a second suspect frame
    est = read_csv(tmp_path / "k.csv")
    st = list(est.extras["status"])
    assert st[6] == "no_mask" and all(s in ("tracked", "reinitialised") for s in st[7:])


@pytest.mark.parametrize("second", [True, False])
def test_the_frame_after_a_suspect_one_also_starts_from_the_good_state_before_it(tmp_path, builtin_tool, video,
                                                                                monkeypatch, second):
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, alts, fits = [], {}, []

    mask = _recording(ms, now)

    suspect, one, refine_lm = trk._suspect, trk._one, trk.refine_lm
    monkeypatch.setattr(trk, "_suspect", lambda cfg, usual: 1e-12 if now[-1] == 5 else suspect(cfg, usual))

    def spy(*a, **k):
        alts[now[-1]] = k.get("alt")
        return one(*a, **k)

    def lm(renderer, model, Ks, obs, T, q, cfg, **kw):
        fits.append((now[-1], np.asarray(T).copy()))
        return refine_lm(renderer, model, Ks, obs, T, q, cfg, **kw)

    monkeypatch.setattr(trk, "_one", spy)
    monkeypatch.setattr(trk, "refine_lm", lm)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, lost_factor=1e12, second_start=second,   # frame 5: suspect, not far off
                          read_ahead=0)      # the mask callback marks the frame being fitted
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 8), mask, tmp_path / "k.csv", cfg,
                     initial=(gt.T_camera_shaft[0], gt.q[0]))
    est = read_csv(tmp_path / "k.csv")
    assert [f for f, a in alts.items() if a is not None] == ([6] if second else [])
    if second:
        np.testing.assert_allclose(alts[6][0], est.T_camera_shaft[4], atol=1e-9)     # frame 4's state
        starts = [T for f, T in fits if f == 6]
        assert any(np.allclose(T[:3, 3], est.T_camera_shaft[4][:3, 3]) for T in starts)   # and it was fitted
    assert list(est.extras["status"]) == ["tracked"] * 8


@pytest.mark.parametrize("guard", [True, False])
def test_a_reinitialisation_that_jumps_right_after_a_tracked_frame_is_lost(tmp_path, builtin_tool, video, monkeypatch,
                                                                          guard):
    """Frames 5 and 6 fit as suspect (one suspect frame waits for the next before the coarse search), and
    at frame 6 the search answers a state 40 deg away that fits worse than a suspect frame: the tool cannot
    have moved so far in one frame, so frame 6 is "lost" and frame 7 is tracked from frame 5's state
    (``jump_deg`` 0: the jump is taken as a re-initialisation)."""
    import surgipose.track as trk
    from surgipose.coarse import CoarseResult
    from surgipose.geometry import rotvec_to_matrix
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now = []

    mask = _recording(ms, now)

    suspect = trk._suspect
    monkeypatch.setattr(trk, "_suspect", lambda cfg, usual: 1e-12 if now[-1] in (5, 6) else suspect(cfg, usual))
    T_jump = gt.T_camera_shaft[6].copy()
    T_jump[:3, :3] = rotvec_to_matrix([np.radians(40.0), 0.0, 0.0]) @ T_jump[:3, :3]

    def coarse(renderer, model, camera, m, rgb, cfg, fine=None):
        assert now[-1] == 6
        return CoarseResult(T_jump, gt.q[6].copy(), 1e-9, 0.95, 1, 0.0, (0, 0, 10, 10))

    monkeypatch.setattr(trk, "coarse_estimate", coarse)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, backfill=0, lost_factor=1e12, jump_deg=20.0 if guard else 0.0,   # no "far" frame
                          read_ahead=0)
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 8), mask, tmp_path / "k.csv", cfg,
                     initial=(gt.T_camera_shaft[0], gt.q[0]))
    est = read_csv(tmp_path / "k.csv")
    st = list(est.extras["status"])
    if guard:
        assert st == ["tracked"] * 6 + ["lost", "tracked"]
        assert np.isnan(est.T_camera_shaft[6]).all()
        assert np.linalg.norm(est.T_camera_tooltip[7][:3, 3] - gt.T_camera_tooltip[7][:3, 3]) < 3e-3   # the jump: ~13 mm
    else:
        assert st[6] == "reinitialised"
        np.testing.assert_allclose(est.T_camera_shaft[6], T_jump, atol=1e-12)


def test_jumps_measures_shaft_joint_and_tip_motion(builtin_tool):
    import surgipose.track as trk
    from surgipose.geometry import rotvec_to_matrix
    from surgipose.joints import q_dvrk_to_model

    cfg = trk.TrackConfig()
    T = np.eye(4)
    T[2, 3] = 0.1
    q = q_dvrk_to_model([0.2, -0.1, 0.5])
    a = (T, q)
    moved = lambda dT=np.eye(4), dq=(0, 0, 0): (dT @ T, q_dvrk_to_model(np.add([0.2, -0.1, 0.5], dq)))
    assert not trk._jumps(builtin_tool, a, a, cfg)
    def about_shaft_origin(deg, shift=(0.0, 0.0, 0.0)):
        M = np.eye(4)
        M[:3, :3] = rotvec_to_matrix([0.0, np.radians(deg), 0.0])
        M[:3, 3] = -M[:3, :3] @ T[:3, 3] + T[:3, 3] + shift
        return M

    assert not trk._jumps(builtin_tool, a, moved(about_shaft_origin(5.0, (0.002, 0, 0)), (0.1, 0.1, 0.1)), cfg)
    turn = about_shaft_origin(25.0)
    assert trk._jumps(builtin_tool, a, moved(turn), cfg)
    assert trk._jumps(builtin_tool, a, moved(dq=(0.0, np.radians(35.0), 0.0)), cfg)     # wrist yaw
    shift = np.eye(4)
    shift[1, 3] = 0.011
    assert trk._jumps(builtin_tool, a, moved(shift), cfg)
    assert not trk._jumps(builtin_tool, a, moved(shift), trk.TrackConfig(jump_deg=0.0))


def test_joints_start_from_their_constant_velocity_prediction(builtin_tool, video, monkeypatch):
    import surgipose.track as trk
    from surgipose.crop import make_views
    from surgipose.joints import q_dvrk_to_model, q_model_to_dvrk
    from surgipose.masks import MaskSource
    from surgipose.refine import RefineError
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    cfg = trk.TrackConfig(q_velocity=0.8)
    T1, T0 = gt.T_camera_shaft[5], gt.T_camera_shaft[4]
    q1, q0 = q_dvrk_to_model([0.3, 0.2, 0.4]), q_dvrk_to_model([0.2, 0.25, 0.3])
    vel = (T1, T0, q1, q0)
    step, qstep = trk._motion(vel, 0.8)
    np.testing.assert_allclose(step, T1[:3, 3] - T0[:3, 3])
    np.testing.assert_allclose(qstep, 0.8 * (q1 - q0))
    assert trk._motion(vel, 0.0)[1] is None
    assert trk._motion(None, 0.8)[1] is None
    lim = builtin_tool.spec.limits
    np.testing.assert_allclose(trk._stepped((T1, q1), qstep, lim)[1], q1 + qstep, atol=1e-12)
    far = trk._stepped((T1, q1), np.array([0.0, 3.0, 3.0]), lim)[1]    # past the yaw limit: projected onto it
    assert lim.contains(far) and q_model_to_dvrk(far)[1] == pytest.approx(lim.yaw[1])
    # the frame's LM starts there (and the translation moved by the step)
    starts = []

    def lm(renderer, model, K, obs, T, q, c=None, terms=True):
        starts.append((np.asarray(T, float), np.asarray(q, float)))
        raise RefineError("stop here")

    monkeypatch.setattr(trk, "refine_lm", lm)
    m = ms[6]
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    views = make_views(cam, m, None, cfg.crop_size, cfg.full_size)
    for predict in (True, False):          # predicted on a clean video only (the tracker's predict_q)
        starts.clear()
        out = trk._one(r, builtin_tool, cam, m, None, (T1, q1), vel, cfg, no_coarse=True, views=views,
                       predict_q=predict)
        assert out[0] == "lost"
        # a failed (or suspect) fit from the prediction is fitted again from the joints held
        expect = [q1 + 0.8 * (q1 - q0), q1] if predict else [q1]
        assert len(starts) == len(expect)
        for (T, q), qe in zip(starts, expect):
            np.testing.assert_allclose(q, qe, atol=1e-12)
            np.testing.assert_allclose(T[:3, 3], T1[:3, 3] + step, atol=1e-12)
            np.testing.assert_allclose(T[:3, :3], T1[:3, :3], atol=1e-12)     # the rotation is not predicted


def test_rotation_prior_follows_the_video_cost_and_waits_after_a_reinitialisation(tmp_path, builtin_tool, video,
                                                                                monkeypatch):
    """Each frame's LMs hold the rotation with TrackConfig.rot_prior x the median cost of the recent
    tracked frames (over the frames since the start state: halved after a one-frame mask gap), and
    not at all for rot_prior_after frames after a re-initialisation; the joints' prior is at least
    q_prior x that cost; _held leaves the config alone."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    ms = MaskSource(paths["masks"])
    now, w = [], {}

    def mask(i):
        now.append(i)
        return None if i == 7 else ms[i]

    refine_lm = trk.refine_lm

    def lm(renderer, model, Ks, obs, T, q, cfg, **kw):
        w.setdefault(now[-1], set()).add((cfg.w_prior_rot, cfg.w_prior_q))
        return refine_lm(renderer, model, Ks, obs, T, q, cfg, **kw)

    monkeypatch.setattr(trk, "refine_lm", lm)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, rot_prior=20.0, rot_prior_after=3, read_ahead=0)
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 10), mask, tmp_path / "k.csv", cfg)
    est = read_csv(tmp_path / "k.csv")
    st, loss = list(est.extras["status"]), np.asarray(est.extras["loss"], float)
    assert st[:8] == ["reinitialised"] + ["tracked"] * 6 + ["no_mask"] and st[8] in ("tracked", "reinitialised")
    q0 = cfg.lm.w_prior_q
    assert all(w[i] == {(0.0, q0)} for i in (1, 2, 3))
    if st[8] == "reinitialised":          # (this clean video's frame after the gap is: the wait starts over)
        assert w[9] == {(0.0, q0)}
    for i, gap in ((4, 1), (5, 1), (6, 1), (8, 2)) + (((9, 1),) if st[8] == "tracked" else ()):
        tracked = [k for k in range(1, i) if st[k] == "tracked"][-15:]
        c = float(np.median(loss[tracked])) / gap
        assert len(w[i]) == 1 and w[i].pop() == pytest.approx((20.0 * c, max(q0, cfg.q_prior * c)), rel=1e-9), i
    base = trk.TrackConfig()
    assert trk._held(base, 0.0) is base and trk._held(trk.TrackConfig(rot_prior=0.0, q_prior=0.0), 1e-3).lm.w_prior_rot == 0.0
    held, low = trk._held(base, 1e-2), trk._held(base, 1e-5)
    for k in ("lm", "fine_lm", "exact_lm"):
        assert getattr(held, k).w_prior_rot == pytest.approx(base.rot_prior * 1e-2)
        assert getattr(held, k).w_prior_q == pytest.approx(max(base.q_prior * 1e-2, getattr(base, k).w_prior_q))
        assert getattr(low, k).w_prior_q == getattr(base, k).w_prior_q      # never below the config's own
    assert base.lm.w_prior_rot == 0.0 and base.q_prior * 1e-2 > base.lm.w_prior_q


@pytest.mark.parametrize("held_better", [True, False])
def test_a_suspect_fit_while_the_priors_wait_is_also_fitted_held(tmp_path, builtin_tool, video, monkeypatch,
                                                                 held_better):
    """While the priors wait after a re-initialisation (rot_prior_after), a suspect tracked fit is
    fitted again from the same start with the priors on (no coarse fallback), and the lower cost is
    the frame's row (its iterations summed); frames that are not suspect are fitted once."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    ms = MaskSource(paths["masks"])
    now, calls = [], []

    mask = _recording(ms, now)

    one = trk._one

    def fake(renderer, model, camera, m, rgb, prev, vel, cfg, *a, **k):
        res = one(renderer, model, camera, m, rgb, prev, vel, cfg, *a, **k)
        if now[-1] == 4 and res[0] == "tracked":
            held = cfg.lm.w_prior_rot > 0
            res = (*res[:3], res[3] * (50.0 if not held else 1.0 if held_better else 100.0), *res[4:])
            calls.append((held, k.get("no_coarse", False), res[3], res[5]))
        elif now[-1] > 0:
            calls.append((cfg.lm.w_prior_rot > 0, k.get("no_coarse", False), None, None))
        return res

    monkeypatch.setattr(trk, "_one", fake)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, backfill=0, rot_prior_after=10, read_ahead=0)
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 7), mask, tmp_path / "k.csv", cfg)
    est = read_csv(tmp_path / "k.csv")
    st, loss, its = list(est.extras["status"]), np.asarray(est.extras["loss"], float), est.extras["iterations"]
    assert st == ["reinitialised"] + ["tracked"] * 6
    f4 = [c for c in calls if c[2] is not None]
    assert [c[:2] for c in f4] == [(False, False), (True, True)]       # free, then held without the coarse search
    if held_better:                        # (a kept 50x frame is a glitch: the next frames start two back)
        assert sum(c[:2] == (True, True) for c in calls) == 1           # only the suspect frame is fitted twice
    free, held = f4
    keep = held if held_better else free
    assert loss[4] == pytest.approx(keep[2], rel=1e-6)
    assert int(float(its[4])) == (free[3] + held[3] if held_better else free[3])


@pytest.mark.parametrize("confirm,found,misses", [((3, 9), True, 4), ((3, 9), False, 4), ((), True, 4),
                                                  ((3, 9), True, 0)])
def test_a_costly_first_search_is_confirmed_a_few_frames_later(tmp_path, builtin_tool, video, monkeypatch, confirm,
                                                              found, misses):
    """The first frame's search settles in the roll twin (cost 5e-3, over max_cost) and the track follows
    it at what then looks like this video's usual cost (3.6e-3, the truth's 8e-4). TrackConfig.confirm_after
    runs the search again 3 frames later, which finds the tool; the frames before are fitted again backward
    from it. A search that finds nothing better leaves the track (frame 9 is not searched: the track costs
    under max_cost there). Off (or confirm_misses spent): the twin is tracked throughout."""
    import surgipose.track as trk
    from surgipose.coarse import CoarseResult
    from surgipose.geometry import rotation_angle
    from surgipose.joints import roll_twin
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, calls = [], []

    mask = _recording(ms, now)

    def coarse(*a, **k):           # first the twin, then the truth of the frame asked
        calls.append(now[-1])
        if len(calls) == 1 or not found:
            return CoarseResult(*roll_twin(gt.T_camera_shaft[0], gt.q[0]), 5e-3, 0.9, 1, 0.0, None)
        return CoarseResult(gt.T_camera_shaft[now[-1]].copy(), gt.q[now[-1]].copy(), 1e-4, 0.98, 1, 0.0, None)

    monkeypatch.setattr(trk, "coarse_estimate", coarse)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, read_ahead=0, confirm_after=confirm,
                          confirm_misses=misses)
    confirm = confirm if misses else ()
    s = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 12), mask, tmp_path / "k.csv", cfg)
    est = read_csv(tmp_path / "k.csv")
    st = list(est.extras["status"])
    rot = np.degrees([rotation_angle(a[:3, :3], b[:3, :3]) for a, b in zip(est.T_camera_tooltip, gt.T_camera_tooltip)])
    assert s["confirmations"] == {"run": int(bool(confirm)), "kept": int(bool(confirm) and found)}
    if confirm and not found:
        assert calls == [0, 3] and st == ["reinitialised"] + ["tracked"] * 11 and rot.min() > 170.0   # (frame 9: 2.7e-3)
    elif confirm:
        assert calls == [0, 3] and st == ["reinitialised", "tracked", "tracked", "reinitialised"] + ["tracked"] * 8
        assert rot.max() < 3.0 and s["backfilled_rows"] >= 3      # frames 0-2 too
        assert float(est.extras["loss"][:3].astype(float).max()) < 1.5e-3
    else:
        assert calls == [0] and st == ["reinitialised"] + ["tracked"] * 11
        assert rot.min() > 170.0


@pytest.mark.parametrize("backfill", [10, 0])
def test_frames_after_a_reinitialisation_are_fitted_again_backward(tmp_path, builtin_tool, video, monkeypatch,
                                                                  backfill):
    """A re-initialisation 2 mm off (what a near tie of the silhouette leaves) is tracked back onto the
    tool within a few frames; TrackConfig.backfill then fits the frames since it again backward from
    the settled track and replaces the rows that fit better, the re-initialisation's own included (its
    status kept); every row is written once, in order. Off (0): the rows stay as tracked."""
    import surgipose.track as trk
    from surgipose.coarse import CoarseResult
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    off = gt.T_camera_shaft[0].copy()
    off[:3, 3] += [0.002, 0.0, 0.0]
    monkeypatch.setattr(trk, "coarse_estimate", lambda *a, **k: CoarseResult(off, gt.q[0].copy(), 2e-3, 0.9, 1, 0.0, None))
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, backfill=backfill, max_cost=1e9, suspect_factor=1e9)
    s = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 14), lambda i: ms[i], tmp_path / "k.csv", cfg)
    est = read_csv(tmp_path / "k.csv")
    assert list(est.frame) == list(range(14))
    st = list(est.extras["status"])
    assert st == ["reinitialised"] + ["tracked"] * 13
    err = np.linalg.norm(est.T_camera_tooltip[:, :3, 3] - gt.T_camera_tooltip[:14, :3, 3], axis=1) * 1e3
    assert err[5:].max() < 0.7                        # settled (within this clip's spread: a backward fit the cost
                                                      # accepts may be 0.6 mm off where the forward one was 0.45)
    if backfill:
        assert s["backfilled_rows"] >= 1 and err[:4].max() < 1.0      # the re-initialisation's row too
        assert float(est.extras["loss"][0]) < 1e-3
    else:
        assert s["backfilled_rows"] == 0 and err[0] > 1.5


def test_track_backward_tracks_from_the_last_estimate_to_the_first_frame_and_resumes(tmp_path, builtin_tool, video):
    """The backward pass continues from the forward table's last estimate (frame 10; frame 11 has no mask)
    to frame 0, writes its rows as it goes, frame 9 first with the frames' own numbers, keys the
    information by them, follows the tool, and a resume continues after its last complete row."""
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.track import TrackConfig, track_backward

    cam, paths = video
    gt, _ = _run(builtin_tool, cam, paths, tmp_path / "f.csv", drop=(11,), stop=12)
    fw = read_csv(tmp_path / "f.csv")
    assert list(fw.extras["status"][-1:]) == ["no_mask"]
    ms = MaskSource(paths["masks"])
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = TrackConfig(twin_frames=0)
    info = {}
    s = track_backward(r, builtin_tool, cam, fw, lambda i: ms[i], tmp_path / "b.csv", cfg, information=info)
    bw = read_csv(tmp_path / "b.csv")
    assert list(bw.frame) == list(range(9, -1, -1)) and s["frames"] == 10
    assert sorted(info) == list(range(10))
    assert set(bw.extras["status"]) == {"tracked"}
    err = np.linalg.norm(bw.T_camera_tooltip[:, :3, 3] - gt.T_camera_tooltip[9::-1, :3, 3], axis=1) * 1e3
    assert err.max() < 1.5
    np.testing.assert_allclose(bw.time_s, gt.time_s[9::-1])
    lines = (tmp_path / "b.csv").read_text().splitlines()
    (tmp_path / "b.csv").write_text("\n".join(lines[:6]) + "\n5,0.1,0.01")      # 5 rows and a partial one
    s2 = track_backward(r, builtin_tool, cam, fw, lambda i: ms[i], tmp_path / "b.csv", cfg, resume=True)
    assert s2["frames"] == 5 and list(read_csv(tmp_path / "b.csv").frame) == list(range(9, -1, -1))
    with pytest.raises(ValueError, match="no estimate"):
        fw.extras["status"][:] = "no_mask"
        track_backward(r, builtin_tool, cam, fw, lambda i: ms[i], tmp_path / "c.csv", cfg)


def test_merge_passes_keeps_the_better_fitting_row_but_not_the_roll_twin(builtin_tool):
    """A backward row replaces the forward one where it costs under tie x as much (or the forward frame
    has no estimate), unless it is the forward state rolled 180 deg about the shaft; a replaced row with
    a forward estimate keeps the forward status."""
    from runs_helpers import make_table, smooth_trajectory

    from surgipose.geometry import rotvec_to_matrix
    from surgipose.table import KinematicsTable
    from surgipose.track import merge_passes

    fw = make_table(builtin_tool, 7, seed=1, status=["reinitialised"] + ["tracked"] * 3 + ["lost", "tracked", "tracked"])
    fw.extras["loss"] = np.array([1.0, 1.0, 1.0, 1.0, np.nan, 1.0, 1.0])
    T = fw.T_camera_shaft.copy()
    _, T_b, q_b = smooth_trajectory(7, seed=2)
    T_b[3] = T[3].copy()
    T_b[3, :3, :3] = T[3, :3, :3] @ rotvec_to_matrix([0.0, 0.0, np.pi])       # the twin's roll
    keep = [0, 1, 2, 3, 4, 5]                                                   # frame 6 not tracked backward
    bw = KinematicsTable.from_states(builtin_tool, np.arange(6)[::-1], fw.time_s[keep][::-1], T_b[keep][::-1],
                                     q_b[keep][::-1], {"status": np.array(["tracked"] * 6, dtype=object),
                                                       "loss": np.array([0.5, 1.04, 1.2, 0.5, 0.5, 0.5])[::-1]})
    out, taken = merge_passes(fw, bw, tie=1.05)
    # frame: 0 cheaper, 1 within the tie, 2 dearer, 3 twin, 4 forward lost, 5 cheaper, 6 forward only
    assert taken.tolist() == [True, True, False, False, True, True, False]
    assert out.extras["status"].tolist() == ["reinitialised", "tracked", "tracked", "tracked", "tracked", "tracked",
                                             "tracked"]
    np.testing.assert_allclose(out.extras["loss"], [0.5, 1.04, 1.0, 1.0, 0.5, 0.5, 1.0])
    for i in range(7):
        src = (T_b[i], q_b[i]) if taken[i] else (fw.T_camera_shaft[i], fw.q[i])
        np.testing.assert_allclose(out.T_camera_shaft[i], src[0])
        np.testing.assert_allclose(out.q[i], src[1])
        np.testing.assert_allclose(out.T_camera_tooltip[i], src[0] @ builtin_tool.tooltip_numpy(src[1]), atol=1e-12)
    assert out.valid.all() and not fw.valid[4]
    assert merge_passes(fw, bw, tie=0.4)[1].tolist() == [False, False, False, False, True, False, False]


def test_midpoint_rows_take_the_state_halfway_where_it_fits_as_well_but_not_across_twins(builtin_tool):
    """Where the two passes sit on either side of the truth, the state halfway between them (geodesic
    rotation, averaged position and joints) fits the mask better and replaces the merged row, with its own
    loss, IoU and standard deviations; a midpoint that fits worse than tie x the better pass, a roll twin,
    a frame without a mask or without a backward row, and backward_midpoint 0 leave the row as it was."""
    from dataclasses import replace

    from runs_helpers import smooth_trajectory

    from surgipose.geometry import rotvec_to_matrix
    from surgipose.joints import roll_twin
    from surgipose.render.mesh import MeshRenderer
    from surgipose.smooth import SD_COLS
    from surgipose.table import KinematicsTable
    from surgipose.track import TrackConfig, merge_passes, midpoint_rows, tracked_information

    cam = Camera(np.array([[450.0, 0, 159.5], [0, 450.0, 119.5], [0, 0, 1]]), 320, 240)
    _, T, q = smooth_trajectory(5)
    r = MeshRenderer(builtin_tool)
    masks = {i: r.render(torch.tensor(T[i])[None], torch.tensor(q[i])[None], torch.tensor(cam.K),
                         (240, 320)).alpha[0].numpy() > 0.5 for i in range(4)}       # frame 4: no mask

    def moved(i, s):         # the truth turned, shifted and its yaw changed by s x (2 deg, 0.3 mm, 4 deg)
        Ti = T[i].copy()
        Ti[:3, :3] = rotvec_to_matrix(s * np.radians([0.0, 2.0, 0.0])) @ Ti[:3, :3]
        Ti[:3, 3] += s * np.array([3e-4, 0.0, 0.0])
        return Ti, q[i] + s * np.radians([0.0, 4.0, 4.0])

    Tf, qf, Tb, qb = T.copy(), q.copy(), T.copy(), q.copy()
    (Tf[0], qf[0]), (Tb[0], qb[0]) = moved(0, 1.0), moved(0, -1.0)          # either side: halfway is the truth
    Tb[1], qb[1] = moved(1, -6.0)                                           # forward right, backward far off
    Tf[2], qf[2] = moved(2, 1.0)
    Tb[2], qb[2] = roll_twin(*moved(2, -1.0))                               # the roll twin
    (Tf[3], qf[3]), (Tb[3], qb[3]) = moved(3, 1.0), moved(3, -1.0)          # no backward row for frame 3
    (Tf[4], qf[4]), (Tb[4], qb[4]) = moved(4, 1.0), moved(4, -1.0)          # no mask
    ex = lambda n: {"status": np.array(["tracked"] * n, dtype=object), "loss": np.ones(n), "iou": np.zeros(n),
                    **{c: np.zeros(n) for c in SD_COLS}}
    fw = KinematicsTable.from_states(builtin_tool, np.arange(5), np.arange(5) / 30.0, Tf, qf, ex(5))
    keep = [4, 2, 1, 0]
    bw = KinematicsTable.from_states(builtin_tool, np.array(keep), np.arange(4) / 30.0, Tb[keep], qb[keep], ex(4))
    merged, _ = merge_passes(fw, bw)
    cfg = TrackConfig()
    out, mid, info = midpoint_rows(r, builtin_tool, cam, fw, bw, merged, masks.get, cfg)
    assert mid.tolist() == [True, False, False, False, False] and list(info) == [0]
    np.testing.assert_allclose(out.T_camera_shaft[0], T[0], atol=1e-9)
    np.testing.assert_allclose(out.q[0], q[0], atol=1e-9)
    np.testing.assert_allclose(out.T_camera_tooltip[0], T[0] @ builtin_tool.tooltip_numpy(q[0]), atol=1e-9)
    assert out.extras["loss"][0] < 1e-2 and out.extras["iou"][0] > 0.97 and (out.extras["jaw_sd"][0] > 0)
    _, c_fw = tracked_information(r, fw, cam, masks.get, cfg)
    assert info[0][1] < 0.5 * c_fw[0]                          # the midpoint's own information and cost
    for i in range(1, 5):
        np.testing.assert_array_equal(out.T_camera_shaft[i], merged.T_camera_shaft[i])
        np.testing.assert_array_equal(out.T_camera_tooltip[i], merged.T_camera_tooltip[i])
        assert out.extras["loss"][i] == merged.extras["loss"][i]
    # the masks read ahead in a background thread (read_ahead) or one after another: the same rows; a mask
    # that cannot be read is raised here, not lost in the thread
    same, mid0, _ = midpoint_rows(r, builtin_tool, cam, fw, bw, merged, masks.get, replace(cfg, read_ahead=0))
    assert mid0.tolist() == mid.tolist()
    np.testing.assert_array_equal(same.T_camera_shaft, out.T_camera_shaft)

    def unreadable(i):
        if i == 1:
            raise OSError("masks/000001.png: cannot be read")
        return masks.get(i)

    with pytest.raises(OSError, match="000001.png"):
        midpoint_rows(r, builtin_tool, cam, fw, bw, merged, unreadable, cfg)
    assert not midpoint_rows(r, builtin_tool, cam, fw, bw, merged, masks.get,
                             replace(cfg, backward_midpoint=0.0))[1].any()
    with pytest.raises(ValueError, match="backward_midpoint must be >= 0"):
        replace(cfg, backward_midpoint=-1.0).check()


def test_track_cli_two_pass_writes_both_passes_and_their_merge(tmp_path, video, monkeypatch):
    """--two-pass: kinematics_forward.csv and kinematics_backward.csv hold each pass's rows, kinematics.csv
    each frame's row of one of them (summary.json counts the backward ones); a resumed run that tracks
    further forward starts its backward pass over from the new last frame."""
    import json

    from surgipose.cli import main
    from surgipose.table import read_csv

    cam, paths = video
    out = tmp_path / "o"
    args = ["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
            "--out", str(out), "--no-overlay", "--two-pass"]
    assert main(args + ["--max-frames", "8"]) == 0
    assert list(read_csv(out / "kinematics_backward.csv").frame) == list(range(6, -1, -1))
    assert main(args + ["--max-frames", "14", "--resume"]) == 0
    fw, bw, k = (read_csv(out / f"kinematics{n}.csv") for n in ("_forward", "_backward", ""))
    assert list(fw.frame) == list(range(14)) and list(k.frame) == list(range(14))
    assert list(bw.frame) == list(range(12, -1, -1))
    bwf = {int(f): i for i, f in enumerate(bw.frame)}
    from_bw = halfway = 0
    for i in range(14):
        same_f = np.allclose(k.T_camera_tooltip[i], fw.T_camera_tooltip[i])
        same_b = i in bwf and np.allclose(k.T_camera_tooltip[i], bw.T_camera_tooltip[bwf[i]])
        mid = i in bwf and np.allclose(k.T_camera_shaft[i, :3, 3], (fw.T_camera_shaft[i, :3, 3]
                                                                    + bw.T_camera_shaft[bwf[i], :3, 3]) / 2)
        assert same_f or same_b or mid
        from_bw += same_b and not same_f
        halfway += mid and not (same_f or same_b)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["backward"]["frames"] == 13 and summary["backward"]["rows_taken"] >= from_bw
    assert summary["backward"]["rows_midpoint"] >= halfway
    assert json.loads((out / "options.json").read_text())["config_changes"] == {"backward_pass": True}
    assert (out / "kinematics_smoothed.csv").is_file()
    # interrupted in the backward pass: the forward rows stand, an earlier run's kinematics.csv is gone
    import surgipose.track as trk

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(trk, "track_backward", stop)
    assert main(args + ["--max-frames", "5"]) == 130
    assert not (out / "kinematics.csv").exists() and not (out / "summary.json").exists()
    assert list(read_csv(out / "kinematics_forward.csv").frame) == list(range(5))


def test_frames_without_rgb_when_nothing_reads_colour(video):
    from dataclasses import replace

    from surgipose.track import TrackConfig
    from surgipose.videoread import iter_frames

    cam, paths = video
    full = list(iter_frames(paths["video"]))
    bare = list(iter_frames(paths["video"], rgb=False))
    assert [(i, t) for i, _, t in bare] == [(i, t) for i, _, t in full] and all(f is None for _, f, _ in bare)
    assert full[0][1].shape == (cam.height, cam.width, 3)
    from surgipose.videoread import LazyImage, image_of

    lazy = list(iter_frames(paths["video"], rgb="lazy"))          # converted only on call (the twin's colour check)
    assert all(isinstance(f, LazyImage) for _, f, _ in lazy) and [(i, t) for i, _, t in lazy] == [(i, t) for i, _, t in full]
    for k in (0, len(full) - 1):
        np.testing.assert_array_equal(image_of(lazy[k][1]), full[k][1])
        assert image_of(lazy[k][1]) is image_of(lazy[k][1])        # made once
    assert image_of(None) is None and image_of(full[0][1]) is full[0][1]
    from surgipose.videoread import VideoError, probe, stereo_half

    info = probe(paths["video"])             # 320 wide: as a side-by-side video, halves of 160
    assert stereo_half(info, "left") == (0, 0, 160, 240) and stereo_half(info, "right") == (160, 0, 160, 240)
    for rgb in (True, "lazy"):
        half = list(iter_frames(paths["video"], 0, 2, rgb=rgb, region=stereo_half(info, "right")))
        np.testing.assert_array_equal(image_of(half[1][1]), full[1][1][:, 160:])
    with pytest.raises(VideoError, match="odd width"):
        stereo_half(replace(info, width=321), "left")
    cfg = TrackConfig()
    assert not cfg.needs_rgb          # the default fits silhouettes (track's CLI then skips the conversion)
    assert TrackConfig(method="adam").needs_rgb and TrackConfig(coarse=replace(cfg.coarse, mode="paper")).needs_rgb
    assert TrackConfig(exact_lm=replace(cfg.exact_lm, w_rgb=0.1)).needs_rgb
    assert not TrackConfig(method="adam", use_rgb=False).needs_rgb


def test_overlay_contour_follows_the_lens_distortion(tmp_path, builtin_tool, video):
    """With a distorted camera the estimate (undistorted geometry) is drawn where the tool lies in the
    raw frame: the drawn contour hugs the distorted silhouette's outline, not the undistorted one."""
    import cv2

    from surgipose.overlay import write_overlay
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt = read_csv(paths["gt"])
    est = read_csv(paths["gt"])
    est.extras["status"] = np.array(["tracked"] * len(est), dtype=object)
    dcam = Camera(cam.K, cam.width, cam.height, np.array([-1.2, 0.0, 0.0, 0.0, 0.0]))
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    ov = write_overlay(paths["video"], est, builtin_tool, r, dcam, tmp_path / "overlay.mp4")
    f = next(iter_frames(ov))[1].astype(int)
    drawn = (f[..., 1] > 180) & (f[..., 0] < 80) & (f[..., 2] < 80)
    drawn[:40] = False                                   # the status text
    import torch
    a = r.render(torch.tensor(gt.T_camera_shaft[0])[None], torch.tensor(gt.q[0])[None], torch.tensor(cam.K),
                 (cam.height, cam.width)).alpha[0].numpy() > 0.5
    # the silhouette as the distorted camera sees it: each raw pixel looked up at its undistorted place
    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    und = cv2.undistortPoints(np.stack([xs, ys], -1).reshape(-1, 1, 2).astype(np.float64), cam.K, dcam.dist, P=cam.K)
    u, v = np.round(und[:, 0, 0]).astype(int), np.round(und[:, 0, 1]).astype(int)
    ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    ad = np.zeros(cam.height * cam.width, bool)
    ad[ok] = a[v[ok], u[ok]]
    ad = ad.reshape(cam.height, cam.width)
    def dist_to_outline(m):              # mean distance (px) of the drawn pixels to the outline of m
        edge = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        return float(cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)[drawn].mean())

    assert drawn.sum() > 100
    d_raw, d_und = dist_to_outline(ad), dist_to_outline(a)
    assert d_raw < 1.0 and d_und > 2.0 * d_raw, (d_raw, d_und)   # on the distorted outline, not the other


def test_track_cli_occlusion_wrong_mask_and_truncated_video(tmp_path, builtin_tool, video, capsys):
    """The tool out of view (no masks) for one second, a wrong mask, then a truncated video: no crash,
    honest statuses, tracking resumes after the gap, and what was written is kept."""
    import cv2

    from surgipose.cli import main
    from surgipose.table import read_csv

    cam, paths = video
    masks = tmp_path / "masks"
    shutil.copytree(paths["masks"], masks)
    files = {int(p.stem.split("_")[-1]): p for p in masks.iterdir()}
    for i in range(10, 40):                      # 30 frames = 1 s without the tool
        files[i].unlink()
    blob = np.zeros((cam.height, cam.width), np.uint8)
    cv2.circle(blob, (40, 40), 25, 255, -1)      # frame 5: a mask of something else
    cv2.imwrite(str(files[5]), blob)
    rc = main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(masks),
               "--out", str(tmp_path / "o"), "--no-overlay"])
    assert rc == 0
    est = read_csv(tmp_path / "o" / "kinematics.csv")
    st = list(est.extras["status"])
    assert len(st) == 60
    assert all(s == "no_mask" for s in st[10:40]) and np.isnan(est.T_camera_tooltip[10:40]).all()
    assert st[5] == "lost"          # a disc is not the tool (the fit cost says so, though an end-on tool is round)
    assert st[40] in ("reinitialised", "tracked")
    gt = read_csv(paths["gt"])
    tip = np.linalg.norm(est.T_camera_tooltip[41:, :3, 3] - gt.T_camera_tooltip[41:, :3, 3], axis=1) * 1e3
    assert np.median(tip) < 3.0, (tip, list(est.extras["loss"][40:]), st[40:])   # tracking resumed after the gap
    import json

    summ = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summ["status_counts"]["no_mask"] == 30 and set(summ["seconds_per_stage"]) >= {"decode", "optimise"}
    assert summ["seconds_per_stage"]["coarse"] > 0 and summ["fps_excluding_coarse"] > summ["fps"] > 0
    assert isinstance(summ["kernels_compiled"], int) and summ["kernels_compiled"] >= 0
    sm = read_csv(tmp_path / "o" / "kinematics_smoothed.csv")          # --smooth 5 by default
    assert list(sm.frame) == list(est.frame) and list(sm.extras["status"]) == st
    assert np.isnan(sm.T_camera_tooltip[10:40]).all() and summ["smoothed"]["window_frames"] == 5
    assert summ["smoothed"]["method"] == "information"
    tip_s = np.linalg.norm(sm.T_camera_tooltip[41:, :3, 3] - gt.T_camera_tooltip[41:, :3, 3], axis=1) * 1e3
    assert np.median(tip_s) < 3.0

    # a truncated video (index at the front, data cut): the frames read are tracked and kept
    import av

    from surgipose.videoread import iter_frames

    cut = tmp_path / "cut.mp4"
    with av.open(str(cut), "w", options={"movflags": "faststart"}) as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = cam.width, cam.height, "yuv420p"
        for _, f, _ in iter_frames(paths["video"], 0, 20):
            for pk in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(pk)
        for pk in s.encode():
            out.mux(pk)
    data = cut.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    capsys.readouterr()
    rc = main(["track", str(cut), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
               "--out", str(tmp_path / "o2"), "--no-overlay"])
    out_txt = capsys.readouterr().out
    assert rc in (0, 2)
    if rc == 0:
        k = read_csv(tmp_path / "o2" / "kinematics.csv")
        assert 0 < len(k) < 20 and "truncated" in out_txt
        assert all(x in ("tracked", "reinitialised") for x in k.extras["status"])
        assert np.isfinite(k.T_camera_tooltip).all()


def test_track_cli_mask_id_and_index_offset(tmp_path, video, capsys):
    """A SAM 2-style folder: one palette PNG per frame holding two instruments' ids, numbered from 1.
    ``--mask-id 2 --mask-index-offset 1`` tracks the same rows as the plain masks; without either the
    run stops before tracking with one line naming the option."""
    from PIL import Image

    from surgipose.cli import main
    from surgipose.masks import MaskSource
    from surgipose.table import read_csv

    cam, paths = video
    ms = MaskSource(paths["masks"])
    multi = tmp_path / "sam2"
    multi.mkdir()
    for i in ms.frames:
        ids = np.where(ms[i], 2, 0).astype(np.uint8)
        ids[-30:, :40] = 1                        # another instrument in the corner
        im = Image.fromarray(ids, "P")
        im.putpalette([0, 0, 0, 255, 0, 0, 0, 255, 0] + [0] * (3 * 253))
        im.save(multi / f"{i + 1:05d}.png")
    base = ["track", str(paths["video"]), "--camera", str(paths["camera"]), "--out", None, "--no-overlay",
            "--smooth", "0", "--max-frames", "3"]

    def run(out, masks, *extra):
        a = list(base)
        a[a.index(None)] = str(tmp_path / out)
        return main(a + ["--masks", str(masks), *extra])

    assert run("plain", paths["masks"]) == 0
    assert run("ids", multi, "--mask-id", "2", "--mask-index-offset", "1") == 0
    a, b = read_csv(tmp_path / "plain" / "kinematics.csv"), read_csv(tmp_path / "ids" / "kinematics.csv")
    assert len(a) == len(b) == 3
    np.testing.assert_array_equal(a.T_camera_tooltip, b.T_camera_tooltip)
    np.testing.assert_array_equal(a.q, b.q)
    capsys.readouterr()
    assert run("no_offset", multi, "--mask-id", "2") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--mask-index-offset 1" in err[0] and not (tmp_path / "no_offset").exists()
    assert run("no_id", multi, "--mask-index-offset", "1") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "several instance ids (1, 2)" in err[0] and "--mask-id" in err[0]
    assert not (tmp_path / "no_id").exists()


@pytest.mark.parametrize("value,msg", [("abc", "--shaft-length abc: expected metres > 0, auto, spec or mesh"),
                                       ("-0.2", "--shaft-length -0.2: expected metres"),
                                       ("0.4", "the built-in tool's shaft is part of its model")])
def test_track_cli_rejects_a_bad_shaft_length_before_tracking(tmp_path, video, capsys, value, msg):
    from surgipose.cli import main

    cam, paths = video
    rc = main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
               "--out", str(tmp_path / "o"), "--shaft-length", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and msg in err[0] and not (tmp_path / "o").exists()


def test_track_cli_resize_camera(tmp_path, video, capsys):
    """A calibration of the stream at twice the video's size: the mismatch says to pass
    --resize-camera, which tracks the rows of the video's own camera; another aspect ratio is refused."""
    from surgipose.camera_io import write_ros_camera_info
    from surgipose.cli import main
    from surgipose.table import read_csv

    cam, paths = video
    big = Camera(np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]]), 640, 480)    # = cam at 2x
    np.testing.assert_allclose(big.resized(cam.width, cam.height).K, cam.K)
    write_ros_camera_info(big, tmp_path / "big.yaml")
    write_ros_camera_info(Camera(big.K, 640, 400), tmp_path / "crop.yaml")
    args = lambda c, out: ["track", str(paths["video"]), "--camera", str(tmp_path / c), "--masks", str(paths["masks"]),
                           "--out", str(tmp_path / out), "--no-overlay", "--smooth", "0", "--max-frames", "3"]
    assert main(args("big.yaml", "x")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "640x480 but" in err[0] and "pass --resize-camera" in err[0]
    assert main(args("crop.yaml", "y") + ["--resize-camera"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another aspect ratio" in err[0]
    assert main(args("big.yaml", "r") + ["--resize-camera"]) == 0
    assert main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
                 "--out", str(tmp_path / "own"), "--no-overlay", "--smooth", "0", "--max-frames", "3"]) == 0
    a, b = read_csv(tmp_path / "own" / "kinematics.csv"), read_csv(tmp_path / "r" / "kinematics.csv")
    np.testing.assert_allclose(b.T_camera_tooltip, a.T_camera_tooltip, atol=1e-9)


def test_track_cli_one_half_of_a_side_by_side_stereo_video(tmp_path, video, capsys):
    """``--stereo right`` tracks the right half of a side-by-side video with the right camera of a stereo
    calibration file: the rows of the mono video; the overlay is the half's size. Without ``--stereo``
    the size mismatch says what to pass."""
    import av
    import cv2

    from surgipose.cli import main
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames, probe

    cam, paths = video
    sbs = tmp_path / "sbs.mp4"
    with av.open(str(sbs), "w") as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = 2 * cam.width, cam.height, "yuv420p"
        s.options = {"crf": "0"}                  # lossless: the right half carries the mono video's pixels
        for _, f, _ in iter_frames(paths["video"], 0, 4):
            for pk in s.encode(av.VideoFrame.from_ndarray(np.hstack([f[:, ::-1], f]), format="rgb24")):
                out.mux(pk)
        for pk in s.encode():
            out.mux(pk)
    stereo = tmp_path / "stereo.yaml"             # OpenCV stereo calibration: the left camera is another one
    fs = cv2.FileStorage(str(stereo), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cam.width)
    fs.write("image_height", cam.height)
    fs.write("M1", np.array([[700.0, 0, 150], [0, 700, 110], [0, 0, 1]]))
    fs.write("D1", np.zeros((1, 5)))
    fs.write("M2", cam.K)
    fs.write("D2", np.zeros((1, 5)))
    fs.release()
    common = ["--masks", str(paths["masks"]), "--smooth", "0", "--max-frames", "3"]
    assert main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--out", str(tmp_path / "mono"),
                 "--no-overlay"] + common) == 0
    capsys.readouterr()
    assert main(["track", str(sbs), "--camera", str(paths["camera"]), "--out", str(tmp_path / "x")] + common) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "640x240" in err[0] and "--stereo left or --stereo right" in err[0]
    assert main(["track", str(sbs), "--camera", str(stereo), "--stereo", "right", "--out", str(tmp_path / "r")]
                + common) == 0
    a, b = read_csv(tmp_path / "mono" / "kinematics.csv"), read_csv(tmp_path / "r" / "kinematics.csv")
    assert list(a.extras["status"]) == list(b.extras["status"]) and len(b) == 3
    np.testing.assert_allclose(b.T_camera_tooltip[:, :3, 3], a.T_camera_tooltip[:, :3, 3], atol=2e-4)
    np.testing.assert_allclose(b.q, a.q, atol=0.02)
    ov = probe(tmp_path / "r" / "overlay.mp4")
    assert (ov.width, ov.height) == (cam.width, cam.height)
    # an export's images are the tracked half too (summary.json "region")
    from surgipose.export.common import episode_frames, episodes_from_runs

    ep = episodes_from_runs([tmp_path / "r"])[0]
    imgs = list(episode_frames(ep))
    right = [f[:, cam.width:] for _, f, _ in iter_frames(sbs, 0, 3)]
    assert len(imgs) == 3 and all(np.array_equal(a, b) for a, b in zip(imgs, right))


def test_track_cli_resumed_run_smooths_with_every_rows_information(tmp_path, builtin_tool, video):
    """The smoother's information comes from the tracker for the rows it fits and is computed from
    the masks for the rows an earlier, interrupted run wrote: the resumed run's smoothed table is
    the one the whole table's information gives."""
    from surgipose.camera_io import load_camera
    from surgipose.cli import main
    from surgipose.commands.track import _tracker, _undistorted_mask
    from surgipose.masks import MaskSource
    from surgipose.smooth import SmoothConfig, smooth_table
    from surgipose.table import read_csv
    from surgipose.track import tracked_information

    cam, paths = video
    args = ["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
            "--out", str(tmp_path / "o"), "--no-overlay"]
    assert main(args + ["--max-frames", "10"]) == 0
    assert main(args + ["--max-frames", "22", "--resume"]) == 0
    est = read_csv(tmp_path / "o" / "kinematics.csv")
    assert list(est.frame) == list(range(22))
    model, _, fine = _tracker("builtin")
    c = load_camera(paths["camera"])
    ms = MaskSource(paths["masks"], size=(c.width, c.height))
    info = tracked_information(fine, est, c.undistorted(), lambda i: _undistorted_mask(c, ms[i]))
    want = smooth_table(est, model, SmoothConfig(5, method="information"), info)
    got = read_csv(tmp_path / "o" / "kinematics_smoothed.csv")
    np.testing.assert_allclose(got.T_camera_tooltip, want.T_camera_tooltip, atol=1e-9)
    np.testing.assert_allclose(got.q, want.q, atol=1e-9)


@pytest.mark.parametrize("mode", ["hybrid", "exact"])
def test_track_with_the_exact_mesh_both_modes(tmp_path, builtin_tool, video, mode):
    """The exact-mesh renderer ends every frame; both ways of using it track the clip to a fraction
    of a millimetre, and "auto" picks hybrid for the built-in tool (its cones are exact); the information
    the tracker hands on equals the table's."""
    from surgipose.evaluate import evaluate
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.mesh import MeshRenderer, silhouette_agreement
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import KinematicsTable, read_csv
    from surgipose.track import TrackConfig, track_frames
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt = read_csv(paths["gt"])
    ms = MaskSource(paths["masks"])
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    fine = MeshRenderer(builtin_tool)
    assert silhouette_agreement(r, fine, builtin_tool) > TrackConfig().agreement_min
    n = 12
    info = {}
    summ = track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, n), lambda i: ms[i], tmp_path / "k.csv",
                        TrackConfig(fine_mode=mode), initial=(gt.T_camera_shaft[0], gt.q[0]), fine=fine,
                        information=info)
    assert summ["refine_mode"] == mode and summ["status_counts"]["tracked"] >= n - 1
    _assert_information_matches(info, fine, cam, read_csv(tmp_path / "k.csv"), lambda i: ms[i])
    # "exact": the rows' information is their last fit's (refine_lm's normal), the very same; "hybrid" computes it
    assert summ["information_computed"] == (0 if mode == "exact" else len(info))
    sub = KinematicsTable(gt.frame[:n], gt.time_s[:n], gt.T_camera_shaft[:n], gt.q[:n], gt.T_camera_tooltip[:n],
                          {k: v[:n] for k, v in gt.extras.items()})
    res = evaluate(read_csv(tmp_path / "k.csv"), sub, model=builtin_tool)
    assert res["ade_mm"] < 0.6 and res["wrist_pitch_mae_deg"] < 2.0
    with pytest.raises(ValueError, match="fine_mode"):
        track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 1), lambda i: ms[i], tmp_path / "x.csv",
                     TrackConfig(fine_mode="bogus"), fine=fine)


class _Fit:
    """A stand-in for refine_lm's result: cost ``c`` at the state ``T`` (joints zero)."""

    def __init__(self, c, T):
        self.loss, self.ok = [c], [True]
        self.T_camera_shaft, self.q = torch.as_tensor(T)[None], torch.zeros(1, 3)


def _twin_first(builtin_tool, video, monkeypatch):
    """The first frame's coarse answer forced to the truth's 180-degree roll twin -> (track module,
    camera, paths, truth table, search renderer, masks, roll(est, i): the roll error of row i, deg)."""
    import surgipose.track as trk
    from surgipose.coarse import CoarseResult
    from surgipose.geometry import rotation_angle
    from surgipose.joints import roll_twin
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv

    cam, paths = video
    gt = read_csv(paths["gt"])
    Tw, qw = roll_twin(gt.T_camera_shaft[0], gt.q[0])
    monkeypatch.setattr(trk, "coarse_estimate", lambda *a, **k: CoarseResult(Tw, qw, 1e-3, 0.95, 1, 0.0, None))
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    roll = lambda est, i: np.degrees(rotation_angle(est.T_camera_shaft[i][:3, :3], gt.T_camera_shaft[i][:3, :3]))
    return trk, cam, paths, gt, r, MaskSource(paths["masks"]), roll


def test_twin_tracked_beside_a_reinitialisation_replaces_a_wrong_first_answer(tmp_path, builtin_tool, video,
                                                                               monkeypatch):
    """The coarse estimate of the first frame is forced to the truth's 180-degree roll twin (a near
    twin silhouette); following both for twin_frames frames, the truth's track costs less and its
    states replace the held-back rows."""
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    trk, cam, paths, gt, r, ms, roll = _twin_first(builtin_tool, video, monkeypatch)
    cfg = trk.TrackConfig(twin_frames=6)
    info = {}
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 9), lambda i: ms[i], tmp_path / "k.csv", cfg,
                     information=info)
    est = read_csv(tmp_path / "k.csv")
    assert list(est.frame) == list(range(9))
    assert max(roll(est, i) for i in range(9)) < 10.0          # every row, the held-back ones included
    _assert_information_matches(info, r, cam, est, lambda i: ms[i], cfg)      # at the rows' replaced states
    off = trk.TrackConfig(twin_frames=0)                        # without the twin: the wrong answer stays
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 4), lambda i: ms[i], tmp_path / "o.csv", off)
    assert roll(read_csv(tmp_path / "o.csv"), 0) > 150.0


def test_twin_replaces_the_track_only_if_it_still_fits_better_once_both_converge(tmp_path, builtin_tool, video,
                                                                                monkeypatch):
    """The first frame starts at the truth; the summed tracked costs are made to favour the twin
    (twin_gain huge). Refined to convergence on the window's check frames the truth fits better, so
    the track stays; without that check the twin replaces it."""
    import surgipose.track as trk
    from surgipose.coarse import CoarseResult
    from surgipose.geometry import rotation_angle
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt = read_csv(paths["gt"])
    T0, q0 = gt.T_camera_shaft[0], gt.q[0]
    monkeypatch.setattr(trk, "coarse_estimate", lambda *a, **k: CoarseResult(T0, q0, 1e-3, 0.95, 1, 0.0, None))
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    ms = MaskSource(paths["masks"])
    roll = lambda est, i: np.degrees(rotation_angle(est.T_camera_shaft[i][:3, :3], gt.T_camera_shaft[i][:3, :3]))
    for polish, flipped in ((15, False), (0, True)):
        cfg = trk.TrackConfig(twin_frames=6, twin_gain=1e9, twin_usual_factor=1e9, twin_polish_iters=polish)
        out = tmp_path / f"k{polish}.csv"
        trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 8), lambda i: ms[i], out, cfg)
        est = read_csv(out)
        assert (min(roll(est, i) for i in range(8)) > 150.0) if flipped else (max(roll(est, i) for i in range(8)) < 10.0)


def test_a_reinitialisation_beside_the_track_reacquires_it_without_following_its_twin(tmp_path, builtin_tool, video,
                                                                                     monkeypatch):
    """A re-initialisation (forced at frame 4) that lands beside the frame before's state re-acquires
    that track: its roll twin is not followed (that continuity already chose between them); one that
    jumps (here to the roll twin of the frame before) is a fresh start whose twin is followed."""
    import surgipose.track as trk
    from surgipose.joints import roll_twin
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt = read_csv(paths["gt"])
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    ms = MaskSource(paths["masks"])
    one, start_twin = trk._one, trk._start_twin
    for state, followed in (((gt.T_camera_shaft[4], gt.q[4]), False), (roll_twin(gt.T_camera_shaft[4], gt.q[4]), True)):
        calls = []
        monkeypatch.setattr(trk, "_start_twin", lambda *a, **k: calls.append(1) or start_twin(*a, **k))

        cur = [None]

        def forced(*a, **k):                               # frame 4's own fit (not the twin's): re-initialised
            if cur[0] == 4 and not k.get("no_coarse"):
                return ("reinitialised", *state, 1e-4, 0.99, 6, True, None)
            return one(*a, **k)

        monkeypatch.setattr(trk, "_one", forced)
        trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 6),
                         lambda i: (cur.__setitem__(0, i), ms[i])[1], tmp_path / f"k{followed}.csv",
                         trk.TrackConfig(twin_frames=3, read_ahead=0),   # the mask callback marks the frame
                         initial=(gt.T_camera_shaft[0], gt.q[0]))
        assert read_csv(tmp_path / f"k{followed}.csv").extras["status"][4] == "reinitialised"
        assert len(calls) == (1 if followed else 0)


def test_twin_veto_sums_the_converged_costs_over_the_windows_check_frames(monkeypatch):
    """The veto compares the two tracks refined to convergence on the first, middle and last frame of
    the twin's window, in sum: a last frame whose model error favours the twin (as dvrk replay's
    frame 10 does with exact masks) does not outvote the others; rows without kept crops are skipped,
    and with one check frame only the last frame decides, as before."""
    import surgipose.track as trk

    cost = {}                                   # (frame, track) -> converged cost
    monkeypatch.setattr(trk, "refine_lm", lambda ren, model, Ks, obs, T, q, lm: _Fit(cost[(Ks, float(T[0, 0]))], T))
    main, twin = np.eye(4), 2 * np.eye(4)       # told apart by T[0, 0]
    st = lambda T: (T, np.zeros(3))
    pending = [{"_state": st(main), "_views": (f, None)} for f in range(5)]
    pending[3]["_views"] = None                 # no crops kept: not a check frame
    rows = [(k, ("tracked", twin, np.zeros(3))) for k in range(5)]
    for f, (a, b) in {0: (1.0, 2.0), 2: (1.0, 1.5), 4: (1.0, 0.8), 3: (9.0, 0.0)}.items():
        cost[(f, 1.0)], cost[(f, 2.0)] = a, b
    cfg = trk.TrackConfig(twin_check_frames=3, twin_cross=False)     # state to state (the families: below)
    checks = trk._twin_checks(pending, rows, None, (4, None), st(main), st(twin), cfg)
    assert [c[1][0] for c in checks] == [0, 2, 4]
    stage = {"optimise": 0.0}
    replaces = lambda ch, c=cfg, better=True: trk._twin_replaces(None, None, None, None, ch, c, stage, better)
    assert not replaces(checks)                                                  # 3.0 vs 4.3: the track stays
    one = trk.TrackConfig(twin_check_frames=1, twin_cross=False)
    last = trk._twin_checks(pending, rows, None, (4, None), st(main), st(twin), one)
    assert [c[1][0] for c in last] == [4] and replaces(last, one)
    assert not replaces(last, one, False)        # converged better, but the tracked costs were not: it stays
    cost[(0, 2.0)] = 0.5                                                         # now the twin fits better in sum
    assert replaces(checks)
    assert replaces(checks, trk.TrackConfig(twin_polish_iters=0, twin_cross=False))
    assert not replaces(checks, trk.TrackConfig(twin_polish_iters=0, twin_cross=False), False)
    assert [c[1][0] for c in trk._twin_checks(pending, rows, None, (4, None), st(main), st(twin), trk.TrackConfig())] \
        == [0, 1, 2, 4]                         # the default 5 check frames (row 3 has no crops)


def test_twin_decided_by_silhouette_and_colour_together_where_the_frames_colour_is_known(monkeypatch):
    """With every check frame's colour, the sum over the frames of log(twin / track) of the converged
    silhouette costs and of the colour errors decides, either way and whatever the tracked costs said:
    a colour that clearly prefers one outweighs a near tie of the silhouettes, and an exact mask's clear
    silhouette outweighs a weak colour; without colour (or with twin_rgb off) the silhouette rule stands."""
    import surgipose.track as trk

    sil = {1.0: 1.0, 2.0: 1.02}                  # converged costs per track (told apart by T[0, 0]): a near tie
    monkeypatch.setattr(trk, "refine_lm", lambda ren, model, Ks, obs, T, q, lm: _Fit(sil[float(T[0, 0])], T))
    col = {}
    monkeypatch.setattr(trk, "twin_colour_error", lambda ren, model, cam, mask, image, T, q, size: col[float(T[0, 0])])
    main, twin = (np.eye(4), np.zeros(3)), (2 * np.eye(4), np.zeros(3))
    img, m = np.zeros((4, 4, 3)), np.ones((4, 4), bool)
    checks = [(m, (0, None), main, twin, img), (m, (1, None), main, twin, img)]
    stage = {"optimise": 0.0}
    cfg = trk.TrackConfig(twin_cross=False)          # state to state (the families: the next test)
    decide = lambda ch, c=cfg, better=False: trk._twin_replaces(None, None, None, None, ch, c, stage, better)
    col.update({1.0: 1.1, 2.0: 1.0})             # the twin's colour fits 10 % better: it outweighs 2 %
    assert decide(checks) and stage["n_twin_colour"] == 1
    col.update({1.0: 1.0, 2.0: 1.1})             # the track's does
    assert not decide(checks, better=True)
    col.update({1.0: 1.01, 2.0: 1.0})            # a weak colour (1 %) against the silhouette (2 %): the track stays
    assert not decide(checks)
    col.update({1.0: 1.1, 2.0: 1.0})
    no_colour = [c[:4] + (None,) for c in checks]
    assert not decide(no_colour) and not decide(checks, trk.TrackConfig(twin_rgb=False, twin_cross=False))
    sil[2.0] = 0.8                               # without colour: the tracked costs and the converged sums
    assert decide(no_colour, better=True) and not decide(no_colour, better=False)
    sil[2.0] = 1.0                               # one frame's colour far off (its fit went astray) against a
    errs = iter([1.0, 1.06, 2.0, 1.0, 1.0, 1.06])   # 6 % lead on the two others: clipped, it does not outvote them
    monkeypatch.setattr(trk, "twin_colour_error", lambda *a: next(errs))
    assert not decide(checks + checks[:1])
    # both cues clearly for the track on every frame (+0.2 each): after 6 of 10 frames the 4 left
    # (at most -0.8) cannot turn the sum, and the window is decided without polishing them
    calls = []
    monkeypatch.setattr(trk, "refine_lm", lambda ren, model, Ks, obs, T, q, lm: calls.append(Ks) or _Fit(
        {1.0: 1.0, 2.0: 2.0}[float(T[0, 0])], T))
    monkeypatch.setattr(trk, "twin_colour_error", lambda ren, model, cam, mask, image, T, q, size: float(T[0, 0]))
    ten = [(m, (f, None), main, twin, img) for f in range(10)]
    assert not decide(ten, better=True) and calls == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    calls.clear()                                # a near tie: every frame is looked at
    monkeypatch.setattr(trk, "twin_colour_error", lambda ren, model, cam, mask, image, T, q, size: 1.0)
    monkeypatch.setattr(trk, "refine_lm", lambda ren, model, Ks, obs, T, q, lm: calls.append(Ks) or _Fit(
        {1.0: 1.0, 2.0: 1.01}[float(T[0, 0])], T))
    assert not decide(ten) and len(calls) == 20


def test_a_close_twin_comparison_waits_for_more_frames_where_the_window_can_grow(monkeypatch):
    """With colour, evidence within +-twin_margin leaves the window undecided (None) where it may still
    grow (can_wait), and its sign decides where it may not or where the evidence clears the margin."""
    from dataclasses import replace

    import surgipose.track as trk

    sil = {1.0: 1.0, 2.0: 1.0}
    monkeypatch.setattr(trk, "refine_lm", lambda ren, model, Ks, obs, T, q, lm: _Fit(sil[float(T[0, 0])], T))
    col = {1.0: 1.0, 2.0: 1.05}                  # the track's colour 5 % better: +0.049 a frame
    monkeypatch.setattr(trk, "twin_colour_error", lambda ren, model, cam, mask, image, T, q, size: col[float(T[0, 0])])
    main, twin = (np.eye(4), np.zeros(3)), (2 * np.eye(4), np.zeros(3))
    m, img = np.ones((4, 4), bool), np.zeros((4, 4, 3))
    checks = [(m, (f, None), main, twin, img) for f in range(4)]           # +0.195 in all
    cfg = trk.TrackConfig(twin_cross=False, twin_margin=0.3)
    decide = lambda wait, c=cfg: trk._twin_replaces(None, None, None, None, checks, c, {"optimise": 0.0}, True, wait)
    assert decide(True) is None                  # 0.195 < 0.3: wait
    assert decide(False) is False                # no more frames to come: the track stays
    assert decide(True, replace(cfg, twin_margin=0.1)) is False            # clears a smaller margin
    col[2.0] = 1 / 1.05                          # the twin's colour 5 % better
    assert decide(True) is None and decide(False) is True


def test_a_waiting_windows_second_comparison_reuses_the_rows_it_already_converged(monkeypatch):
    """With a window's memo, a check frame compared again (the same crops and states) is not refined
    again, and its terms are the same; a changed state is refined anew."""
    import surgipose.track as trk

    calls = []
    monkeypatch.setattr(trk, "refine_lm", lambda ren, model, Ks, obs, T, q, lm: calls.append(Ks) or _Fit(
        {1.0: 1.0, 2.0: 1.01}[float(T[0, 0])], T))            # a near tie: every frame is compared
    monkeypatch.setattr(trk, "twin_colour_error", lambda ren, model, cam, mask, image, T, q, size: 1.0)
    main, twin = (np.eye(4), np.zeros(3)), (2 * np.eye(4), np.zeros(3))
    m, img = np.ones((4, 4), bool), np.zeros((4, 4, 3))
    checks = [(m, (f, None), main, twin, img) for f in range(3)]
    cfg = trk.TrackConfig(twin_cross=False)
    memo = {}
    run = lambda ch: trk._twin_evidence(None, None, None, None, ch, cfg, {"optimise": 0.0}, True, 0.0, memo)
    first = run(checks)
    assert len(calls) == 6
    again = run(checks)
    assert len(calls) == 6 and again[0] == first[0] and (again[1] == first[1]).all()
    moved = (np.eye(4), np.array([0.1, 0.0, 0.0]))             # the frame's track state is another one
    run(checks[:2] + [(m, checks[2][1], moved, twin, img)])
    assert len(calls) == 8


def test_an_undecided_twin_window_is_lengthened_and_its_held_rows_replaced_when_decided(tmp_path, builtin_tool,
                                                                                         video, monkeypatch):
    """The first frame is forced to the truth's roll twin. The twin comparison after twin_frames rows is
    made too close to call: both are followed for twin_frames more (summary twin_waits 1); the next,
    at twin_max_frames, may not wait and replaces every held row.  Evidence past the margin the first
    time decides at once (here for the track, which then stays the twin)."""
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    trk, cam, paths, gt, r, ms, roll = _twin_first(builtin_tool, video, monkeypatch)
    for answers, waits in (([0.1, -1.0], 1), ([0.5], 0)):
        seen, it = [], iter(answers)
        monkeypatch.setattr(trk, "_twin_evidence", lambda ren, fine, model, camera, checks, cfg, stage, colour, margin, memo:
                            seen.append((len(checks), margin, colour)) or (next(it), np.ones((len(checks), 2))))
        cfg = trk.TrackConfig(twin_frames=4, twin_max_frames=8, twin_margin=0.3, twin_check_frames=20,
                              twin_usual_factor=1e9)
        out = tmp_path / f"k{waits}.csv"
        s = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 10), lambda i: ms[i], out, cfg)
        est = read_csv(out)
        assert list(est.frame) == list(range(10)) and s["twin_waits"] == waits
        if waits:                                # compared at 4 rows (may wait), then at 8 (may not)
            assert seen == [(4, 0.3, True), (8, 0.0, True)]
            assert max(roll(est, i) for i in range(10)) < 10.0      # every held row replaced
        else:
            assert seen == [(4, 0.3, True)] and roll(est, 0) > 150.0


def test_twin_decision_compares_roll_families_each_at_its_best_state(monkeypatch):
    """Each side of the twin decision is its converged state or the roll twin of the other side's
    converged state refined, whichever fits the better: a track that settled in a worse local minimum
    of its own roll (here cost 1.3, where its roll's better basin, reached from the twin, costs 0.9)
    is not replaced by a twin costing 1.0; compared state to state it is."""
    import surgipose.track as trk
    from surgipose.joints import roll_twin

    # the LM's result per start (told apart by its x and roll): the roll twin of the converged twin
    # lands in a better basin of the track's roll than the track's own start reached
    main, twin = np.eye(4), np.eye(4)
    main[0, 3], twin[0, 3] = 0.01, 0.02
    flip = lambda T: roll_twin(T, np.zeros(3))[0]
    key = lambda T: (round(float(T[0, 3]), 6), round(float(T[0, 0])))     # where, and which roll
    assert len({key(main), key(twin), key(flip(main)), key(flip(twin))}) == 4
    basin = {key(main): (1.3, main), key(twin): (1.0, twin), key(flip(twin)): (0.9, flip(twin)),
             key(flip(main)): (1.1, flip(main))}
    starts = []
    monkeypatch.setattr(trk, "refine_lm", lambda ren, model, Ks, obs, T, q, lm: starts.append(key(T)) or _Fit(
        basin[key(T)][0], basin[key(T)][1]))
    col = lambda ren, model, cam, mask, image, T, q, size: 1.0         # the colour ties
    monkeypatch.setattr(trk, "twin_colour_error", col)
    m, img = np.ones((4, 4), bool), np.zeros((4, 4, 3))
    checks = [(m, (f, None), (main, np.zeros(3)), (twin, np.zeros(3)), img) for f in range(3)]
    decide = lambda c: trk._twin_replaces(None, None, None, None, checks, c, {"optimise": 0.0}, True)
    assert decide(trk.TrackConfig(twin_cross=False))   # 1.0 < 1.3: the twin replaces the track
    starts.clear()
    assert not decide(trk.TrackConfig())        # families: 0.9 (track's roll) < 1.0: it stays
    assert starts[:4] == [key(main), key(twin), key(flip(twin)), key(flip(main))]
    basin[key(flip(twin))] = (1.2, flip(twin))                 # no better basin of the track's roll: replaced
    assert decide(trk.TrackConfig())


def test_twin_colour_error_fits_gain_and_offset_per_part_and_prefers_the_true_state(builtin_tool, video):
    """The colour error of a state in the distal crop: the frame's brightness and contrast do not
    matter (a gain and offset per part and channel are fitted: the error scales with the gain squared),
    nor the parts' own colours, and the true state explains the frame better than one moved 1.5 mm
    across the shaft."""
    from surgipose.masks import MaskSource
    from surgipose.render.mesh import MeshRenderer
    from surgipose.table import read_csv
    from surgipose.track import twin_colour_error
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    fine = MeshRenderer(builtin_tool)
    for i, rgb, _ in iter_frames(paths["video"], 0, 30):
        if i not in (5, 25):
            continue
        img = rgb.astype(np.float32) / 255.0
        T, q = gt.T_camera_shaft[i], gt.q[i]
        e = twin_colour_error(fine, builtin_tool, cam, ms[i], img, T, q, 96)
        assert 0.0 < e < np.inf
        np.testing.assert_allclose(twin_colour_error(fine, builtin_tool, cam, ms[i], 0.5 * img + 0.2, T, q, 96), 0.25 * e,
                                   rtol=1e-4)
        Tr = T.copy()
        Tr[:3, 3] += T[:3, :3] @ np.array([1.5e-3, 0.0, 0.0])        # 1.5 mm across the shaft: the render's
        assert twin_colour_error(fine, builtin_tool, cam, ms[i], img, Tr, q, 96) > 1.1 * e   # shading misplaced (1.2-1.3 x)
    # the parts' own colours do not count, only their shading and where they meet: a frame that is the
    # render itself, each part recoloured (a black shaft, a brighter wrist, darker jaws), is explained as
    # well as the render as it is, far better than by the state moved 1.5 mm (one gain and offset for all
    # the parts cannot undo that recolouring: 6 x the error of the render as it is)
    from surgipose.render.base import RenderSettings

    i = 10
    T, q = gt.T_camera_shaft[i], gt.q[i]
    o = fine.render(torch.as_tensor(T)[None], torch.as_tensor(q)[None], torch.as_tensor(cam.K)[None],
                    (cam.height, cam.width), RenderSettings(want_rgb=True, want_parts=True, want_depth=False))
    rgb, pa, al = o.rgb[0].numpy(), o.part_alpha[0].numpy(), o.alpha[0].numpy()
    mask = al > 0.5
    frame = lambda gains: (0.3 * (1 - al)[..., None] + sum(pa[k][..., None] * (g * rgb + c) for k, (g, c) in enumerate(gains)))
    e0 = twin_colour_error(fine, builtin_tool, cam, mask, frame([(1, 0)] * 4), T, q, 96)
    other = frame([(0.1, 0.02), (1.2, 0.0), (0.7, 0.1), (0.7, 0.1)])
    e1 = twin_colour_error(fine, builtin_tool, cam, mask, other, T, q, 96)
    Tr = T.copy()
    Tr[:3, 3] += T[:3, :3] @ np.array([1.5e-3, 0.0, 0.0])
    moved = twin_colour_error(fine, builtin_tool, cam, mask, other, Tr, q, 96)
    assert e1 < 2 * e0 + 1e-6 and e1 < 0.2 * moved


def test_read_ahead_keeps_order_raises_in_place_and_stops_its_thread():
    import threading

    from surgipose.track import read_ahead

    seen = []

    def prepare(i):
        seen.append(i)
        if i == 5:
            raise ValueError("bad mask 5")
        return i * 10

    for depth in (0, 3):
        got = []
        with pytest.raises(ValueError, match="bad mask 5"):
            for item, p, dt in read_ahead(range(10), prepare, depth):
                got.append((item, p))
                assert dt >= 0.0
        assert got == [(i, 10 * i) for i in range(5)]        # the rows before the bad one, in order
    # a generator closed early (the caller stopped) stops its thread; nothing is read far past it
    seen.clear()
    g = read_ahead(iter(range(1000)), lambda i: i, 2)
    assert [next(g)[0] for _ in range(3)] == [0, 1, 2]
    g.close()
    assert not any(t.name == "surgipose-read-ahead" and t.is_alive() for t in threading.enumerate())


def test_reading_ahead_gives_the_same_rows(tmp_path, builtin_tool, video):
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    ms = MaskSource(paths["masks"])
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    tabs, summs = [], []
    for depth in (0, 4):
        out = tmp_path / f"k{depth}.csv"
        summs.append(trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 12),
                                      lambda i: None if i == 3 else ms[i], out, trk.TrackConfig(read_ahead=depth)))
        tabs.append(read_csv(out))
    a, b = tabs
    assert list(a.extras["status"]) == list(b.extras["status"]) and a.extras["status"][3] == "no_mask"
    np.testing.assert_array_equal(a.T_camera_shaft, b.T_camera_shaft)
    np.testing.assert_array_equal(a.q, b.q)
    assert summs[0]["seconds_per_stage"]["read_wait"] == 0.0 and summs[1]["seconds_per_stage"]["mask"] > 0.0


@pytest.mark.slow
def test_track_cli_renders_of_the_urdf_as_shipped_are_fitted_with_its_shaft(tmp_path):
    """A render of dvrk_model's URDF as shipped (its 40 mm shaft piece, a wide view: the shaft's end is in
    the image) is tracked with that shaft (``--shaft-length auto``); the 0.30 m shaft of the preset lost
    it entirely (ADE 70 mm over 60 frames against 1.8 mm)."""
    import json

    from conftest import LND_2026, need_shared
    from surgipose.cli import main
    from surgipose.synth.video import render_video
    from surgipose.table import read_csv
    from surgipose.tool import load_tool

    path = need_shared(LND_2026)
    cam = Camera(np.array([[350.0, 0, 319.5], [0, 350.0, 239.5], [0, 0, 1]]), 640, 480)
    paths = render_video(tmp_path / "v", load_tool(str(path), shaft_length=None), cam, "tissue_lift", n_frames=12,
                         seed=3)
    assert main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks"]),
                 "--tool", str(path), "--out", str(tmp_path / "o"), "--no-overlay", "--smooth", "0"]) == 0
    summ = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summ["shaft_length_m"] is None and "reach no image border" in summ["shaft_length_note"]
    est, gt = read_csv(tmp_path / "o" / "kinematics.csv"), read_csv(paths["gt"])
    tip = np.linalg.norm(est.T_camera_tooltip[:, :3, 3] - gt.T_camera_tooltip[:12, :3, 3], axis=1) * 1e3
    assert np.median(tip) < 4.0, tip


@pytest.mark.slow
def test_track_cli_a_shaft_seen_toward_its_vanishing_point_keeps_its_length(tmp_path):
    """Masks that reach no image border because the shaft points away from the camera (it tapers off
    inside the image): the first mask's search prefers the preset's 0.30 m shaft to the 40 mm piece."""
    import json

    import av
    from PIL import Image

    from conftest import LND_2026, need_shared
    from surgipose.camera_io import write_ros_camera_info
    from surgipose.cli import main
    from surgipose.geometry import np_transform
    from surgipose.render.fit import mesh_mask
    from surgipose.tool import load_tool

    path = need_shared(LND_2026)
    cam = Camera.default()
    a = np.radians(20.0)                         # the shaft's +z (toward the tip) 20 deg off the line of sight
    z = np.array([np.sin(a), 0.3 * np.sin(a), -np.cos(a)])
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np_transform(np.stack([x, np.cross(z, x), z], 1), [0.0, 0.0, 0.09])
    m = mesh_mask(load_tool(str(path)), T, np.array([0.3, 0.4, 0.1]), cam.K, cam.height, cam.width, None)
    (tmp_path / "masks").mkdir()
    with av.open(str(tmp_path / "v.mp4"), "w") as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = cam.width, cam.height, "yuv420p"
        for i in range(3):
            Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / "masks" / f"{i:05d}.png")
            for pk in s.encode(av.VideoFrame.from_ndarray(np.zeros((cam.height, cam.width, 3), np.uint8))):
                out.mux(pk)
        for pk in s.encode():
            out.mux(pk)
    write_ros_camera_info(cam, tmp_path / "cam.yaml")
    assert main(["track", str(tmp_path / "v.mp4"), "--camera", str(tmp_path / "cam.yaml"), "--masks",
                 str(tmp_path / "masks"), "--tool", str(path), "--out", str(tmp_path / "o"), "--no-overlay",
                 "--smooth", "0"]) == 0
    summ = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summ["shaft_length_m"] == pytest.approx(0.30) and "0.3 m long" in summ["shaft_length_note"]


def _exact_frame(builtin_tool, video, k=20):
    """The cones, the mesh, frame k's mask and crops, and the true states of frames k - 1 and k."""
    from surgipose.crop import make_views
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.mesh import MeshRenderer
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.track import TrackConfig

    cam, paths = video
    gt = read_csv(paths["gt"])
    m = MaskSource(paths["masks"])[k]
    cfg = TrackConfig()
    views = make_views(cam, m, None, cfg.crop_size, cfg.full_size)
    return (PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool)), MeshRenderer(builtin_tool), cam, m, views,
            (gt.T_camera_shaft[k - 1], gt.q[k - 1]), (gt.T_camera_shaft[k], gt.q[k]))


@pytest.mark.parametrize("crops,n_views", [("full", 1), ("both", 2)])
def test_exact_mode_search_fits_its_crops_and_orders_the_starts(builtin_tool, video, monkeypatch, crops, n_views):
    """The "exact" mode's search LM fits the whole-mask crop alone ("full") or both crops; "suspect" gives the
    search's start first and the prediction second, "always" the one the mesh scores lower; bad names raise."""
    import surgipose.track as tr
    from surgipose.track import TrackConfig, _exact_start

    cones, mesh, cam, m, (Ks, obs, _), prev, _ = _exact_frame(builtin_tool, video)
    seen = []
    real = tr.refine_lm
    monkeypatch.setattr(tr, "refine_lm", lambda r, model, K, o, *a, **k: seen.append((r, len(K))) or
                        seen_first.append(K[0] is Ks[0] and o[0] is obs[0]) or real(r, model, K, o, *a, **k))
    seen_first = []
    T_pred = prev[0].copy()
    search = (prev[0].copy(), prev[1])
    search[0][:3, 3] += np.array([0.001, 0.0, 0.0])          # the search model's own fit, 1 mm from the exact one
    starts, so = _exact_start(cones, mesh, builtin_tool, Ks, obs, prev, T_pred, np.zeros(3), search,
                              TrackConfig(exact_search_crops=crops))
    assert seen == [(cones, n_views)] and seen_first == [True] and so is not None and len(starts) == 2
    np.testing.assert_allclose(starts[1][0], T_pred)                    # the prediction second
    np.testing.assert_allclose(starts[0][0], prev[0] @ np.linalg.inv(search[0]) @ so[0])
    seen.clear()
    one, _ = _exact_start(cones, mesh, builtin_tool, Ks, obs, prev, T_pred, np.zeros(3), search,
                          TrackConfig(exact_search_crops=crops, exact_prediction="always"))
    assert len(one) == 1 and [r for r, _ in seen] == [cones, mesh, mesh]          # the search, then two costs
    assert any(np.allclose(one[0][0], s[0]) for s in starts)
    for bad in (dict(exact_search_crops="distal"), dict(exact_prediction="never")):
        with pytest.raises(ValueError, match=next(iter(bad))):
            _exact_start(cones, mesh, builtin_tool, Ks, obs, prev, T_pred, np.zeros(3), search, TrackConfig(**bad))


@pytest.mark.parametrize("fallback", [True, False])
def test_exact_mode_fits_the_prediction_where_the_search_start_ends_suspect(builtin_tool, video, monkeypatch,
                                                                            fallback):
    """A search state 12 mm off (its motion then moves the start 12 mm the wrong way) ends suspect; the plain
    prediction is then fitted too and the lower cost wins, so the frame tracks near the truth (1.6 mm of
    motion from the previous frame, within the mesh's 3 iterations). Without that second fit (the suspect
    threshold never reached) the frame is lost."""
    import surgipose.track as tr
    from surgipose.track import TrackConfig, _one

    cones, mesh, cam, m, views, prev, truth = _exact_frame(builtin_tool, video)
    if not fallback:
        monkeypatch.setattr(tr, "_suspect", lambda cfg, usual: np.inf)
    off = prev[0].copy()
    off[:3, 3] += np.array([0.012, 0.0, 0.0])
    stage = {}
    res = _one(cones, builtin_tool, cam, m, None, prev, None, TrackConfig(), False, stage, fine=mesh, mode="exact",
               search=(off, prev[1]), usual_cost=1e-4, no_coarse=True, views=views)
    if fallback:
        assert res[0] == "tracked" and np.linalg.norm(res[1][:3, 3] - truth[0][:3, 3]) < 2e-3
        assert stage["n_prediction_fits"] == stage["n_prediction_kept"] == 1
    else:
        assert res[0] == "lost" and "n_prediction_fits" not in stage


def test_a_twin_is_compared_where_it_costs_no_more_than_the_track_over_a_costly_stretch():
    """The twin's window is decided (not skipped) where the twin costs at most twin_usual_factor x the usual cost,
    or x the track's own over the window when the whole stretch costs more than usual; a twin far worse than both
    is not."""
    from surgipose.track import TrackConfig, _twin_tracks_well

    cfg = TrackConfig()
    f = cfg.twin_usual_factor
    usual, n = 1e-3, 10
    assert _twin_tracks_well(f * usual * n * 0.99, 0.5 * usual * n, usual, n, cfg)         # under the usual cap
    assert not _twin_tracks_well(f * usual * n * 1.01, usual * n, usual, n, cfg)           # over it, track usual
    assert _twin_tracks_well(0.0149, 0.0145, 0.00096, n, cfg)     # both costly (dvrk needle pickup seed 4)
    assert not _twin_tracks_well(f * 0.0145 * 1.01, 0.0145, 0.00096, n, cfg)               # far worse than both
    assert _twin_tracks_well(1.0, 0.001, None, n, cfg)                                      # nothing usual yet


def test_unknown_exact_mode_options_raise_before_any_row(tmp_path, builtin_tool, video):
    """A bad exact-mode option stops track_frames before the first frame's search writes a row."""
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.mesh import MeshRenderer
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.track import TrackConfig, track_frames
    from surgipose.videoread import iter_frames

    cam, paths = video
    ms = MaskSource(paths["masks"])
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    for bad in (dict(exact_search_crops="distal"), dict(exact_prediction="never")):
        out = tmp_path / f"{next(iter(bad))}.csv"
        with pytest.raises(ValueError, match=next(iter(bad))):
            track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 3), lambda i: ms[i], out,
                         TrackConfig(fine_mode="exact", **bad), fine=MeshRenderer(builtin_tool))
        assert not out.exists() or len(out.read_text().splitlines()) <= 1


@pytest.mark.parametrize("bridge", [3, 0])
def test_a_frame_after_a_mask_gap_starts_from_the_velocity_over_the_gap(tmp_path, builtin_tool, video, monkeypatch,
                                                                       bridge):
    """Frames 6 and 7 have no mask: frame 8 starts from frame 5's state moved by 3 x its last step, with the
    search state of frame 5 ("exact" mode), and frame 9 from the mean step over the gap (gap_bridge 0: unmoved)."""
    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.mesh import MeshRenderer
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, seen = [], {}

    def mask(i):
        now.append(i)
        return None if i in (6, 7) else ms[i]

    one = trk._one

    def spy(renderer, model, camera, m, rgb, prev, vel, cfg, *a, **k):
        res = one(renderer, model, camera, m, rgb, prev, vel, cfg, *a, **k)
        if not k.get("no_coarse"):
            seen[now[-1]] = (prev, vel, a[5] if len(a) > 5 else k.get("search"), res)
        return res

    monkeypatch.setattr(trk, "_one", spy)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, backfill=0, joint_recheck_every=0, gap_bridge=bridge, read_ahead=0,
                          fine_mode="exact", report_sd=False)
    trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 10), mask, tmp_path / "k.csv", cfg,
                     initial=(gt.T_camera_shaft[0], gt.q[0]), fine=MeshRenderer(builtin_tool))
    st = list(read_csv(tmp_path / "k.csv").extras["status"])
    assert st[6:8] == ["no_mask"] * 2 and st[4] == st[5] == "tracked", st
    T5 = seen[5][3][1]
    prev8, vel8, search8, res8 = seen[8]
    np.testing.assert_array_equal(prev8[0], T5)                  # frame 5's state is frame 8's start
    step = T5[:3, 3] - seen[4][3][1][:3, 3]                      # frame 5's own step
    if bridge:
        np.testing.assert_allclose(trk._motion(vel8, 0.0)[0], 3 * step, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(search8[0], seen[5][3][7][0])      # frame 5's search state
        assert res8[0] == "tracked"
        np.testing.assert_allclose(trk._motion(seen[9][1], 0.0)[0], (res8[1][:3, 3] - T5[:3, 3]) / 3,
                                   rtol=1e-9, atol=1e-12)
    else:
        assert vel8 is None and search8 is None


def test_scaled_vel_scales_the_steps_and_keeps_the_rotation():
    import surgipose.track as trk
    from surgipose.geometry import rotvec_to_matrix

    Tn, Tb = np.eye(4), np.eye(4)
    Tn[:3, 3], Tb[:3, 3] = [0.01, 0.02, 0.1], [0.0, 0.02, 0.098]
    Tb[:3, :3] = rotvec_to_matrix([0.0, 0.1, 0.0])
    qn, qb = np.array([0.1, 0.2, -0.1]), np.array([0.0, 0.1, -0.1])
    Tn2, Tk, qn2, qk = trk._scaled_vel((Tn, Tb, qn, qb), 2.5)
    assert Tn2 is Tn and qn2 is qn
    np.testing.assert_allclose(Tn[:3, 3] - Tk[:3, 3], 2.5 * (Tn[:3, 3] - Tb[:3, 3]))
    np.testing.assert_allclose(qn - qk, 2.5 * (qn - qb))
    np.testing.assert_array_equal(Tk[:3, :3], Tb[:3, :3])
    step, qstep = trk._motion(trk._scaled_vel((Tn, Tb, qn, qb), 0.5), 1.0)
    np.testing.assert_allclose(step, 0.5 * (Tn[:3, 3] - Tb[:3, 3]))
    np.testing.assert_allclose(qstep, 0.5 * (qn - qb))


@pytest.mark.parametrize("deep,reachable,exact", [(30, True, True), (30, False, True), (0, True, True),
                                                  (30, True, False)])
def test_a_suspect_fit_is_refined_further_before_a_coarse_search(tmp_path, builtin_tool, video, monkeypatch, deep,
                                                                 reachable, exact):
    """The per-frame LM of frames 6 and 7 ends 0.5 mm off (no iterations; frame 6's start moved): frame 6 is
    kept as it is (one suspect frame after a good one), frame 7's deep fit (TrackConfig.deep_iters)
    fits as well as the frames before and is kept as tracked, without the coarse search.  Where the deep fit
    cannot get under the suspect threshold, with deep_iters 0, or outside the "exact" mode (``exact``
    False: the search renderer alone), the coarse search runs."""
    from dataclasses import replace

    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, coarse = [], []
    mask = _recording(ms, now)
    refine_lm, coarse_estimate, suspect = trk.refine_lm, trk.coarse_estimate, trk._suspect
    per_frame = trk.TrackConfig().lm.max_iters

    def lm(renderer, model, Ks, obs, T, q, cfg, **k):
        if now[-1] in (6, 7) and cfg.max_iters == per_frame:        # the per-frame fit stops short
            T = torch.as_tensor(T).clone()
            T[0, 3] += 0.5e-3 if now[-1] == 6 else 0.0       # (frame 7's start: frame 6's velocity moves it on)
            cfg = replace(cfg, max_iters=0)
        return refine_lm(renderer, model, Ks, obs, T, q, cfg, **k)

    def search(*a, **k):
        coarse.append(now[-1])
        return coarse_estimate(*a, **k)

    monkeypatch.setattr(trk, "refine_lm", lm)
    monkeypatch.setattr(trk, "coarse_estimate", search)
    if not reachable:     # frame 7's threshold under what any fit there costs
        monkeypatch.setattr(trk, "_suspect", lambda cfg, usual: 1e-12 if now[-1] == 7 else suspect(cfg, usual))
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, backfill=0, joint_recheck_every=0, read_ahead=0, report_sd=False,
                          lost_factor=1e12, recheck_every=1, deep_iters=deep, fine_mode="exact")
    fine = None
    if exact:
        from surgipose.render.mesh import MeshRenderer
        fine = MeshRenderer(builtin_tool)
    summary = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 9), mask, tmp_path / "k.csv", cfg,
                               initial=(gt.T_camera_shaft[0], gt.q[0]), fine=fine)
    assert summary["refine_mode"] == ("exact" if exact else "search renderer only")
    est = read_csv(tmp_path / "k.csv")
    st = list(est.extras["status"])
    assert st[6] == "tracked" and est.extras["loss"][6] > est.extras["loss"][5]       # frame 6 as it was
    if deep and reachable and exact:
        assert summary["deep_fits"] == {"run": 1, "kept": 1} and coarse == [] and st[7] == "tracked"
        loss = est.extras["loss"]
        assert loss[7] < 0.2 * loss[6] and loss[7] < 1.5 * np.max(loss[:6])     # as well as any tracked frame
    else:
        assert summary["deep_fits"] == {"run": 1 if deep and exact else 0, "kept": 0} and coarse == [7]


@pytest.mark.parametrize("noisy,ref_deep,cand_deep,kept", [(False, 1.0, 0.85, True), (False, 0.9, 0.85, False),
                                                           (True, 0.9, 0.5, True)])
def test_exact_mode_joint_check_compares_answers_and_track_refined_alike(builtin_tool, video, monkeypatch, noisy,
                                                                         ref_deep, cand_deep, kept):
    """On a clean video the wrist / jaw search's answers are refined ``joint_iters`` mesh iterations and
    compared with the track refined as long (an answer 0.85x the frame's 3-iteration fit is not kept
    where the track itself, refined further, costs 0.9x: it must beat joint_gain x that); the jaw scan
    includes the yaw line.  On a noisy video both stay as the frame refines them, and the scan's jaw
    lines alone decide."""
    import surgipose.track as tr
    from surgipose.track import TrackConfig, _one

    cones, mesh, cam, m, views, prev, truth = _exact_frame(builtin_tool, video)
    cfg = TrackConfig()
    cand = prev[1] + np.radians([0.0, 8.0, 8.0])
    calls, yaws = [], []

    def finish(fine, model, v, T, q, it0, c, mode, **kw):
        deep = c.exact_lm.max_iters == cfg.joint_iters
        is_cand = np.allclose(q, cand)
        calls.append((deep, is_cand))
        cost = {(False, False): 1.0, (True, False): ref_deep, (False, True): 0.85, (True, True): cand_deep}
        return T, np.array(q, float), cost[(deep, is_cand)], 1.0, it0 + 1

    def scan(renderer, model, camera, mask, win, T, q, ccfg, yaw=True):
        yaws.append(yaw)
        return cand[None]

    monkeypatch.setattr(tr, "_finish", finish)
    monkeypatch.setattr(tr, "jaw_scan", scan)
    monkeypatch.setattr(tr, "joint_recheck", lambda *a, **k: None)
    res = _one(cones, builtin_tool, cam, m, None, prev, None, cfg, False, {}, True, fine=mesh, mode="exact",
               usual_cost=1.0, no_coarse=True, views=views, jaws=True, noisy=noisy)
    assert res[0] == "tracked"
    assert yaws == [not noisy]
    assert ((True, True) in calls and (True, False) in calls) == (not noisy)
    assert all(not d for d, _ in calls) == noisy
    assert np.allclose(res[2], cand) == kept


@pytest.mark.slow
def test_track_cli_a_300_frame_noisy_video_keeps_its_jaws(tmp_path, builtin_tool):
    """The built-in tool's 300-frame tissue lift, seed 3, noisy masks (``bench_track.py --frames 300
    --trajectories tissue_lift --seed 3``): a jaw_2 63 deg off fits frames 190 and 191's masks better than
    the truth and, taken as the track, sticks to the end (61.7 % within 5 mm / 5 deg before
    ``TrackConfig.joint_rise_confirm``; 97.3 % with it)."""
    from surgipose.cli import main
    from surgipose.evaluate import evaluate
    from surgipose.synth.video import render_video
    from surgipose.table import read_csv

    paths = render_video(tmp_path / "v", builtin_tool, Camera.pinhole(640, 480, 900.0, name="bench"), "tissue_lift",
                         n_frames=300, seed=3)
    assert main(["track", str(paths["video"]), "--camera", str(paths["camera"]), "--masks", str(paths["masks_noisy"]),
                 "--out", str(tmp_path / "o"), "--no-overlay", "--smooth", "0"]) == 0
    r = evaluate(read_csv(tmp_path / "o" / "kinematics.csv"), read_csv(paths["gt"]), builtin_tool)
    assert r["within_5mm_5deg_fraction"] >= 0.95, r["within_5mm_5deg_fraction"]


@pytest.mark.parametrize("regain,window,win_at,expected", [
    (3, 30, None, [11, 12, 13]), (3, 30, 12, [11, 12]), (0, 30, None, []), (2, 2, None, []), (2, 3, None, [11, 12])])
def test_a_jaw_that_shows_again_is_searched_for(tmp_path, builtin_tool, video, monkeypatch, regain, window, win_at,
                                                 expected):
    """A tracked row whose jaw the view hides (its information's jaw_sd over TrackConfig.blind_deg: frames 5-7
    here) and a later one where it shows (under seen_deg: frame 10 on; 8-9 neither) within regain_window frames:
    the next regain_checks frames run the wrist / jaw search and the jaw scan, until one's answer is kept; a
    blind stretch longer ago than regain_window, or regain_checks 0, runs none."""
    import math

    import surgipose.track as trk
    from surgipose.masks import MaskSource
    from surgipose.render.fit import get_primitives
    from surgipose.render.primitives import PrimitiveRenderer
    from surgipose.table import read_csv
    from surgipose.videoread import iter_frames

    cam, paths = video
    gt, ms = read_csv(paths["gt"]), MaskSource(paths["masks"])
    now, searched, scanned = [], [], []
    sd = trk.information_sd

    def jaw_sd(model, T, q, H, c):        # the jaw's sd by frame (the others as computed)
        out = sd(model, T, q, H, c)
        out[2] = math.radians(60.0 if 5 <= now[-1] <= 7 else 30.0 if now[-1] in (8, 9) else 5.0)
        return out

    def recheck(renderer, model, camera, m, win, Ks, obs, T, q, ccfg):
        searched.append(now[-1])
        return (T, q, 0.0, 1.0) if now[-1] == win_at else None

    def scan(renderer, model, camera, m, win, T, q, ccfg, yaw=True):
        scanned.append(now[-1])
        return None

    monkeypatch.setattr(trk, "information_sd", jaw_sd)
    monkeypatch.setattr(trk, "joint_recheck", recheck)
    monkeypatch.setattr(trk, "jaw_scan", scan)
    r = PrimitiveRenderer(builtin_tool, get_primitives(builtin_tool))
    cfg = trk.TrackConfig(twin_frames=0, joint_recheck_every=0, joint_rise=0.0, joint_rise_noisy=0.0, read_ahead=0,
                          regain_checks=regain, regain_window=window)
    summ = trk.track_frames(r, builtin_tool, cam, iter_frames(paths["video"], 0, 18), _recording(ms, now),
                            tmp_path / "k.csv", cfg, initial=(gt.T_camera_shaft[0], gt.q[0]))
    assert summ["status_counts"]["tracked"] == 18
    assert searched == expected and scanned == expected
    assert summ["regain_checks"] == {"run": len(expected), "kept": int(win_at is not None)}
    est = read_csv(tmp_path / "k.csv")
    assert np.degrees(est.extras["jaw_sd"][6]) == pytest.approx(60.0) and np.degrees(est.extras["jaw_sd"][12]) == pytest.approx(5.0)
