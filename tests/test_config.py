"""Options files: TrackConfig read from YAML / JSON over its defaults, every key and value checked."""
import json

import pytest

from surgipose.config import apply_mapping, differences, dump_yaml, load_config
from surgipose.errors import SurgiposeError
from surgipose.track import TrackConfig


def _write(tmp_path, text, name="opts.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_the_printed_defaults_read_back_as_the_defaults(tmp_path):
    p = _write(tmp_path, dump_yaml(TrackConfig()))
    cfg = load_config(p, TrackConfig())
    assert cfg == TrackConfig() and differences(cfg, TrackConfig()) == {}
    assert "twin_margin: 0.3" in p.read_text() and "\nlm:\n" in p.read_text()


def test_a_nested_option_keeps_the_trackers_other_nested_defaults(tmp_path):
    # TrackConfig's per-frame LM is not LMConfig(): its joint prior and offset prior must survive
    p = _write(tmp_path, "noisy_jaw_lines: 2\nlm:\n  max_iters: 4\nconfirm_after: [2, 5]\ninformation_offset: null\n")
    cfg = load_config(p, TrackConfig())
    d = TrackConfig()
    assert cfg.noisy_jaw_lines == 2 and cfg.lm.max_iters == 4 and cfg.confirm_after == (2, 5)
    assert cfg.information_offset is None
    assert cfg.lm.w_prior_q == d.lm.w_prior_q == 0.01 and cfg.lm.offset_prior == d.lm.offset_prior == 0.1
    assert cfg.exact_lm == d.exact_lm and cfg.coarse == d.coarse
    assert isinstance(cfg.confirm_after[0], int)
    assert differences(cfg, d) == {"information_offset": None, "confirm_after": [2, 5], "noisy_jaw_lines": 2,
                                   "lm": {"max_iters": 4}}


def test_json_and_an_empty_file(tmp_path):
    p = _write(tmp_path, json.dumps({"twin_margin": 0.2, "refine": {"plateau": [0.01, 3]}}), "o.json")
    cfg = load_config(p, TrackConfig())
    assert cfg.twin_margin == 0.2 and cfg.refine.plateau == (0.01, 3) and isinstance(cfg.refine.plateau[1], int)
    assert load_config(_write(tmp_path, ""), TrackConfig()) == TrackConfig()
    # an int where a float is asked is the float; PyYAML reads 1e-4 (no dot) as a string: still the number
    assert load_config(_write(tmp_path, "twin_margin: 1"), TrackConfig()).twin_margin == 1.0
    cfg = load_config(_write(tmp_path, "recent_floor: 1e-4\nlm: {steps: [1e-4, 2e-5, 4e-5, 1e-3]}"), TrackConfig())
    assert cfg.recent_floor == 1e-4 and cfg.lm.steps == (1e-4, 2e-5, 4e-5, 1e-3)


@pytest.mark.parametrize("text, msg", [
    ("noisy_jaw_line: 2", "unknown key 'noisy_jaw_line' (TrackConfig has no such field; did you mean 'noisy_jaw_lines'?)"),
    ("lm:\n  max_iter: 2", "lm: unknown key 'max_iter'"),
    ("lm:\n  max_iters: 2.5", "lm: max_iters: expected int, got 2.5"),
    ("twin_margin: fast", "twin_margin: expected float, got 'fast'"),
    ("crop_size: true", "crop_size: expected int, got True"),
    ("report_sd: 1", "report_sd: expected bool, got 1"),
    ("twin_margin: null", "twin_margin: expected float, got None"),
    ("lm: 3", "lm: expected a mapping of LMConfig fields, got 3"),
    ("confirm_after: 3", "confirm_after: expected a list of numbers, got 3"),
    ("refine:\n  plateau: [0.01]", "refine: plateau: expected a list of 2 numbers or null, got [0.01]"),
    ("- 1", "expected a mapping of TrackConfig fields, got [1]"),
    ("lm: [1", "not a valid YAML file"),
])
def test_a_bad_option_names_the_file_and_the_key(tmp_path, text, msg):
    p = _write(tmp_path, text)
    with pytest.raises(SurgiposeError) as e:
        load_config(p, TrackConfig())
    assert str(e.value).startswith(str(p) + ": ") and msg in str(e.value)


def test_a_missing_file_and_a_dataclass_check(tmp_path):
    with pytest.raises(SurgiposeError, match="cannot read the config file"):
        load_config(tmp_path / "nope.yaml", TrackConfig())
    from surgipose.smooth import SmoothConfig

    # a dataclass's own __post_init__ check comes back as a one-line error with the path
    with pytest.raises(SurgiposeError, match=r"^here: smoothing window must be an odd number"):
        apply_mapping(SmoothConfig(), {"window": 4}, "here")


def test_an_options_files_smooth_section_sets_the_smoother_and_the_command_line_wins(tmp_path):
    """``smooth:`` in an options file is the smoother's SmoothConfig over surgipose track's default (5 frames,
    "information"); --smooth / --smooth-method given on the command line win over its window and method;
    --smooth 0 is off; a bad value names the file and the section, a bad --smooth names the flag."""
    from surgipose.commands.track import default_smoother, smoother, track_options
    from surgipose.config import load_options
    from surgipose.smooth import SmoothConfig

    assert track_options(None) == (TrackConfig(), SmoothConfig(5, method="information"))
    p = _write(tmp_path, "twin_margin: 0.2\nsmooth:\n  window: 7\n  information_scale: 0.5\n")
    cfg, sm = track_options(p)
    assert cfg == TrackConfig(twin_margin=0.2)
    assert sm == SmoothConfig(7, method="information", information_scale=0.5)
    assert differences(sm, default_smoother()) == {"window": 7, "information_scale": 0.5}
    assert smoother(sm, None, None) == sm
    assert smoother(sm, 9, "median") == SmoothConfig(9, method="median", information_scale=0.5)
    assert smoother(sm, 0, "median") is None
    with pytest.raises(SurgiposeError, match=r"^--smooth 4: smoothing window must be an odd number"):
        smoother(sm, 4, None)
    # the section is not a tracker field: load_config alone refuses it, and a file without it is as before
    with pytest.raises(SurgiposeError, match="unknown key 'smooth'"):
        load_config(p, TrackConfig())
    assert load_options(_write(tmp_path, "twin_margin: 0.2\n", "n.yaml"), TrackConfig(), {"smooth": sm})[1] == {"smooth": sm}
    for text, msg in [("smooth:\n  window: 4\n", "smooth: smoothing window must be an odd number of frames"),
                      ("smooth:\n  windw: 3\n", "smooth: unknown key 'windw' (SmoothConfig has no such field; "
                                                  "did you mean 'window'?)"),
                      ("smooth: 3\n", "smooth: expected a mapping of SmoothConfig fields, got 3"),
                      ("smooth:\n  method: mean\n", "smooth: unknown smoothing method 'mean'"),
                      ("smoth:\n  window: 3\n", "unknown key 'smoth' (neither a TrackConfig field nor a section; "
                                                 "did you mean 'smooth'?)")]:
        b = _write(tmp_path, text, "b.yaml")
        with pytest.raises(SurgiposeError) as e:
            track_options(b)
        assert str(e.value).startswith(f"{b}: ") and msg in str(e.value)


def test_track_config_check_rejects_what_the_tracker_cannot_use():
    TrackConfig().check()
    for bad, msg in [({"fine_mode": "fast"}, "fine_mode"), ({"method": "sgd"}, "method"),
                     ({"twin_margin": -0.1}, "twin_margin"), ({"exact_prediction": "never"}, "exact_prediction"),
                     ({"crop_size": 4}, "crop_size")]:
        with pytest.raises(ValueError, match=msg):
            TrackConfig(**bad).check()


def test_surgipose_config_prints_the_defaults_and_the_changes(tmp_path, capsys):
    from surgipose.cli import main

    from surgipose.commands.track import default_smoother, track_options

    assert main(["config"]) == 0
    out = capsys.readouterr().out
    assert track_options(_write(tmp_path, out)) == (TrackConfig(), default_smoother())
    assert "\nsmooth:                             # (SmoothConfig)\n  window: 5 " in out
    lines = out.splitlines()
    # each field with the source's comments: beside it, and a block above it (LMConfig.jaw_min's)
    assert any(l.startswith("crop_size: 128 ") and l.endswith("# distal crop (wrist, jaws)") for l in lines)
    k = lines.index("  jaw_min: 0.0")
    assert lines[k - 1].startswith("  # ") and "jaw_min" in lines[k - 2] + lines[k - 1]
    assert lines[lines.index(next(l for l in lines if l.startswith("lm:")))].endswith("# (LMConfig)")
    p = _write(tmp_path, "twin_margin: 0.2\nlm: {max_iters: 4}\nsmooth: {velocity_yaw: null}\n", "c.yaml")
    assert main(["config", "--config", str(p), "--changed"]) == 0
    assert capsys.readouterr().out == "twin_margin: 0.2\nlm: {max_iters: 4}\nsmooth: {velocity_yaw: null}\n"
    assert main(["config", "--config", str(_write(tmp_path, "fine_mode: fast", "b.yaml"))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "b.yaml: unknown fine_mode 'fast'" in err[0]


from dataclasses import dataclass, field  # noqa: E402


@dataclass
class _Inner:
    a: int = 1                # beside a
    b: float = 2.0


@dataclass
class _Outer:
    x: float = 0.5            # x's first line
                              # x's second line
    # above y
    y: tuple = (1, 2)
    inner: _Inner = field(default_factory=_Inner)

    def method(self):         # not a field
        return 0


def test_field_comments_beside_and_above_and_a_commented_dump_reads_back(tmp_path):
    from surgipose.config import field_comments

    assert field_comments(_Outer) == {"x": {"above": [], "beside": ["x's first line", "x's second line"]},
                                      "y": {"above": ["above y"], "beside": []}}
    assert field_comments(_Inner) == {"a": {"above": [], "beside": ["beside a"]}}
    text = dump_yaml(_Outer(x=0.25), comments=True)
    assert text.splitlines()[:3] == ["x: 0.25                             # x's first line",
                                     "                                    # x's second line", "# above y"]
    assert "  a: 1" in text and "not a field" not in text
    got = load_config(_write(tmp_path, text), _Outer())
    assert got == _Outer(x=0.25) and isinstance(got.y[0], int)
