"""surgipose batch: a CSV manifest of videos tracked one by one, resumable, failures isolated."""
import csv

import numpy as np
import pytest

from surgipose.camera import Camera


@pytest.fixture(scope="module")
def clip(tmp_path_factory, builtin_tool):
    from surgipose.synth.video import render_video

    cam = Camera(np.array([[450.0, 0, 159.5], [0, 450.0, 119.5], [0, 0, 1]]), 320, 240)
    root = tmp_path_factory.mktemp("batch")
    render_video(root / "v", builtin_tool, cam, "tissue_lift", n_frames=30, seed=2)
    return root


def _status(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _manifest(root, text, name="m.csv"):
    (root / name).write_text(text)
    return root / name


def test_batch_tracks_rows_isolates_a_failure_and_resumes(clip, tmp_path, capsys):
    from surgipose.cli import main
    from surgipose.table import read_csv

    root = tmp_path
    (root / "v").symlink_to(clip / "v")
    # relative paths are the manifest's folder's; a row's max_frames wins over the common -- --max-frames
    m = _manifest(root, "video,camera,masks,out,max_frames\n"
                        "v/video.mp4,v/camera.yaml,v/masks,o1,4\n"
                        "\n"
                        "v/nope.mp4,v/camera.yaml,v/masks,o2,\n"
                        "v/video.mp4,v/camera.yaml,v/masks_noisy,o3,\n")
    common = ["--", "--max-frames", "3", "--smooth", "0", "--no-overlay"]
    assert main(["batch", str(m)] + common) == 1          # one row failed
    st = _status(root / "m_status.csv")
    assert [r["status"] for r in st] == ["done", "failed", "done"] and [r["line"] for r in st] == ["2", "4", "5"]
    assert "nope.mp4: video not found" in st[1]["message"]
    assert st[0]["frames"] == "4" and st[2]["frames"] == "3"
    assert len(read_csv(root / "o1" / "kinematics.csv")) == 4 and len(read_csv(root / "o3" / "kinematics.csv")) == 3
    assert "1 failed" in capsys.readouterr().out
    # o3 interrupted after 2 rows (no summary.json): resumed up to the new limit; o1 done: skipped
    k = (root / "o3" / "kinematics.csv").read_text().splitlines()
    (root / "o3" / "kinematics.csv").write_text("\n".join(k[:3]) + "\n")
    (root / "o3" / "summary.json").unlink()
    before = (root / "o1" / "kinematics.csv").read_bytes()
    assert main(["batch", str(m), "--", "--max-frames", "5", "--smooth", "0", "--no-overlay"]) == 1
    st = _status(root / "m_status.csv")
    assert [r["status"] for r in st] == ["skipped", "failed", "done"]
    o3 = read_csv(root / "o3" / "kinematics.csv")
    assert list(o3.frame) == list(range(5))
    assert st[2]["rows"] == "5" and st[2]["frames"] == "3"      # 2 rows before, 3 frames this run
    assert (root / "o1" / "kinematics.csv").read_bytes() == before
    # --force tracks a done row again from scratch, with the new options
    m2 = _manifest(root, "video,camera,masks,out,no_overlay\nv/video.mp4,v/camera.yaml,v/masks,o1,true\n", "m2.csv")
    assert main(["batch", str(m2), "--force", "--status", str(root / "s2.csv"), "--", "--max-frames", "2",
                 "--smooth", "0"]) == 0
    assert [r["status"] for r in _status(root / "s2.csv")] == ["done"]
    assert len(read_csv(root / "o1" / "kinematics.csv")) == 2 and not (root / "o1" / "overlay.mp4").exists()


def test_a_row_done_before_with_other_options_is_skipped_with_a_warning(clip, tmp_path, capsys):
    """A row whose summary.json records other options-file changes than its options file gives now is still
    skipped (its rows stand), but its status message and a warning say so, with both sets of changes."""
    from surgipose.cli import main

    (tmp_path / "v").symlink_to(clip / "v")
    (tmp_path / "o.yaml").write_text("twin_margin: 0.2\n")
    m = _manifest(tmp_path, "video,camera,masks,out,config\nv/video.mp4,v/camera.yaml,v/masks,o1,o.yaml\n")
    common = ["--", "--max-frames", "2", "--smooth", "0", "--no-overlay"]
    assert main(["batch", str(m)] + common) == 0
    capsys.readouterr()
    assert main(["batch", str(m)] + common) == 0              # the same options: skipped, nothing said
    st = _status(tmp_path / "m_status.csv")
    assert st[0]["status"] == "skipped" and "other options" not in st[0]["message"]
    assert "warning" not in capsys.readouterr().err
    (tmp_path / "o.yaml").write_text("twin_margin: 0.2\nsmooth: {information_scale: 0.5}\n")
    before = (tmp_path / "o1" / "kinematics.csv").read_bytes()
    assert main(["batch", str(m)] + common) == 0
    st = _status(tmp_path / "m_status.csv")
    msg = st[0]["message"]
    assert st[0]["status"] == "skipped" and "--force tracks it again" in msg
    assert ('done with other options ({"twin_margin": 0.2} over the defaults, now {"twin_margin": 0.2, '
            '"smooth": {"information_scale": 0.5}})') in msg
    assert f"line 2: {msg}" in capsys.readouterr().err
    assert (tmp_path / "o1" / "kinematics.csv").read_bytes() == before


def test_a_two_pass_row_done_before_is_skipped_without_an_options_warning(clip, tmp_path, capsys):
    """A row's two_pass cell is one of its options (summary.json's config_changes: backward_pass): the row
    done with it is skipped next time without a warning that its options changed."""
    import json

    from surgipose.cli import main

    (tmp_path / "v").symlink_to(clip / "v")
    m = _manifest(tmp_path, "video,camera,masks,out,two_pass\nv/video.mp4,v/camera.yaml,v/masks,o1,true\n")
    common = ["--", "--max-frames", "3", "--smooth", "0", "--no-overlay"]
    assert main(["batch", str(m)] + common) == 0
    assert json.loads((tmp_path / "o1" / "summary.json").read_text())["config_changes"] == {"backward_pass": True}
    assert (tmp_path / "o1" / "kinematics_backward.csv").is_file()
    capsys.readouterr()
    assert main(["batch", str(m)] + common) == 0
    st = _status(tmp_path / "m_status.csv")
    assert st[0]["status"] == "skipped" and "other options" not in st[0]["message"]
    assert "warning" not in capsys.readouterr().err


@pytest.mark.parametrize("text, msg", [
    ("video,camera,out\na,b,c\n", "has no column masks"),
    ("video,camera,masks,out,bogus\n", "unknown column 'bogus' (not a surgipose track option"),
    ("video,camera,masks,out\na,b,c,o\nd,e,f,o\n", "lines 2 and 3 write to the same out folder"),
    ("video,camera,masks,out,no_overlay\na,b,c,o,maybe\n", "line 2: no_overlay is 'maybe' (true or false)"),
    ("video,camera,masks,out\na,b,,o\n", "line 2 has no masks"),
    ("video,camera,masks,out\na,b,c,o,extra\n", "line 2 has more cells than the header has columns"),
])
def test_a_manifest_that_cannot_be_used_stops_before_any_row(tmp_path, capsys, text, msg):
    from surgipose.cli import main

    m = _manifest(tmp_path, text)
    assert main(["batch", str(m)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(m) in err[0] and msg in err[0]
    assert not (tmp_path / "m_status.csv").exists()


def test_a_bad_row_option_fails_that_row_only(clip, tmp_path):
    from surgipose.cli import main

    (tmp_path / "v").symlink_to(clip / "v")
    m = _manifest(tmp_path, "video,camera,masks,out,smooth\n"
                            "v/video.mp4,v/camera.yaml,v/masks,o1,x\n"
                            "v/video.mp4,v/camera.yaml,v/masks,o2,0\n")
    assert main(["batch", str(m), "--", "--max-frames", "2", "--no-overlay"]) == 1
    st = _status(tmp_path / "m_status.csv")
    assert [r["status"] for r in st] == ["failed", "done"]
    assert "argument --smooth: invalid int value: 'x'" in st[0]["message"]


def test_track_removes_a_stale_summary_when_it_starts(clip, tmp_path, monkeypatch):
    """A run that starts over an earlier one's folder removes its summary.json first: an interrupted
    run is then not taken for a finished one."""
    import surgipose.track as track
    from surgipose.cli import main

    v = clip / "v"
    args = ["track", str(v / "video.mp4"), "--camera", str(v / "camera.yaml"), "--masks", str(v / "masks"),
            "--out", str(tmp_path / "o"), "--no-overlay", "--smooth", "0", "--max-frames", "2"]
    assert main(args) == 0 and (tmp_path / "o" / "summary.json").is_file()

    def boom(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(track, "track_frames", boom)
    assert main(args) == 130
    assert not (tmp_path / "o" / "summary.json").exists()


def test_rows_of_one_tool_share_its_load_and_get_the_same_results(clip, tmp_path, monkeypatch):
    """The second row of a tool reuses the first's model and renderers (one load per tool in a batch), and
    its table is the first's, tracked with them fresh.  (The manifest starts with a spreadsheet's
    byte-order mark.)"""
    import surgipose.commands.track as ct
    from surgipose.cli import main

    monkeypatch.setattr(ct, "_TRACKERS", {})
    from surgipose.table import read_csv
    import surgipose.tool as tool_mod

    loads = []

    orig = tool_mod.load_tool

    def counting(*a, **k):
        loads.append(a)
        return orig(*a, **k)
    monkeypatch.setattr(tool_mod, "load_tool", counting)
    (tmp_path / "v").symlink_to(clip / "v")
    m = _manifest(tmp_path, "\ufeffvideo,camera,masks,out\n" + "".join(
        f"v/video.mp4,v/camera.yaml,v/masks_noisy,o{k}\n" for k in (1, 2)))
    assert main(["batch", str(m), "--", "--max-frames", "12", "--no-overlay"]) == 0
    assert len(loads) == 1
    for name in ("kinematics.csv", "kinematics_smoothed.csv"):
        a, b = (read_csv(tmp_path / o / name) for o in ("o1", "o2"))
        assert np.array_equal(a.T_camera_tooltip, b.T_camera_tooltip) and np.array_equal(a.q, b.q)
        for col in ("status", "loss", "iou", "jaw_sd"):        # (not "ms": the seconds each row took)
            assert list(a.extras[col]) == list(b.extras[col])


def test_jobs_track_rows_side_by_side_with_the_same_results(clip, tmp_path):
    """--jobs 2: the rows run in two worker processes; each table is the one the serial batch makes."""
    from surgipose.cli import main
    from surgipose.table import read_csv

    (tmp_path / "v").symlink_to(clip / "v")
    body = "".join(f"v/video.mp4,v/camera.yaml,v/{m},{{d}}/o{k}\n" for k, m in enumerate(["masks", "masks_noisy", "nope"]))
    head = "video,camera,masks,out\n"
    for d, jobs in (("serial", "1"), ("jobs", "2")):
        m = _manifest(tmp_path, head + body.format(d=d), f"{d}.csv")
        assert main(["batch", str(m), "--jobs", jobs, "--", "--max-frames", "8", "--no-overlay", "--smooth", "0"]) == 1
        assert [r["status"] for r in _status(tmp_path / f"{d}_status.csv")] == ["done", "done", "failed"]
    assert "nope" in _status(tmp_path / "jobs_status.csv")[2]["message"]
    for k in range(2):
        a, b = (read_csv(tmp_path / d / f"o{k}" / "kinematics.csv") for d in ("serial", "jobs"))
        np.testing.assert_allclose(a.T_camera_tooltip, b.T_camera_tooltip, atol=1e-9)
        np.testing.assert_allclose(a.q, b.q, atol=1e-9)
        assert list(a.extras["status"]) == list(b.extras["status"])


def test_an_interrupted_batch_says_which_rows_to_resume(clip, tmp_path, monkeypatch):
    import surgipose.commands.batch as batch
    from surgipose.cli import main

    (tmp_path / "v").symlink_to(clip / "v")
    m = _manifest(tmp_path, "video,camera,masks,out\n" + "".join(
        f"v/video.mp4,v/camera.yaml,v/masks,o{k}\n" for k in range(3)))
    real, calls = batch.run_row, []

    def stop_on_second(argv, out, progress=True, parser=None):
        calls.append(out)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(argv, out, progress, parser)
    monkeypatch.setattr(batch, "run_row", stop_on_second)
    assert main(["batch", str(m), "--", "--max-frames", "2", "--no-overlay", "--smooth", "0"]) == 130
    assert [r["status"] for r in _status(tmp_path / "m_status.csv")] == ["done", "interrupted", "pending"]
    monkeypatch.setattr(batch, "run_row", real)
    assert main(["batch", str(m), "--", "--max-frames", "2", "--no-overlay", "--smooth", "0"]) == 0
    assert [r["status"] for r in _status(tmp_path / "m_status.csv")] == ["skipped", "done", "done"]
