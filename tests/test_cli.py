"""The command line itself: listing the subcommands loads none of the heavy libraries."""
import subprocess
import sys

from surgipose import cli

HEAVY = ("torch", "mujoco", "cv2", "matplotlib", "trimesh", "av", "numba", "scipy")


def test_building_the_parser_imports_no_heavy_library():
    # a fresh interpreter: this test process has imported everything already
    code = ("import sys, surgipose.cli as c; c.build_parser(); "
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"surgipose --help imports {out} (each subcommand imports its library when it runs)"


def test_every_subcommand_is_listed(capsys):
    p = cli.build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    assert {"track", "demo", "config", "evaluate", "synth", "segment", "tool-info"} <= set(sub.choices)
    assert {"video", "dataset"} <= set(sub.choices["synth"]._subparsers._group_actions[0].choices)


def test_synth_names_load_on_use():
    import surgipose.synth as synth

    assert synth.TRAJECTORIES == ("tissue_lift", "needle_pickup", "random", "replay")
    assert callable(synth.render_video) and "render_video" in dir(synth)
    try:
        synth.no_such_name
    except AttributeError as e:
        assert "no_such_name" in str(e)
    else:
        raise AssertionError("an unknown name must raise AttributeError")
