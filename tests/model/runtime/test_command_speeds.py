"""Per-style command speeds (model.runtime.commands): the SpeedTable, its calibration from labelled
clips, segments that change the style, and the manifest's ``commands`` and ``license`` fields."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.data.dataset import PreparedData, save_prepared
from model.runtime.bundle import BundleError, Manifest, read_manifest
from model.runtime.commands import (
    DEFAULT_SPEEDS, DEFAULT_TABLE, TURNING, Command, CommandSpeeds, SpeedTable, calibrate_by_style,
    check_commands, check_styles, command_controls, main, segment_styles, targets,
)
from model.runtime.style import StyleError
from model.skeleton import HUMANOID3D
from tests.fixtures.bundles import make_analytic_bundle

FPS = 20.0
LEFT = "left"
ELDERLY = CommandSpeeds(walk=0.7, run=1.5, strafe=0.35, turn_rate=0.6, accel=1.0, yaw_accel=0.5)
ACTIVE = CommandSpeeds(walk=1.4, run=3.4, strafe=0.7, turn_rate=0.9, accel=4.0, yaw_accel=2.0)
TABLE = SpeedTable(DEFAULT_SPEEDS, {"elderly": ELDERLY, "active": ACTIVE})


# ------------------------------------------------------------------ calibration from labelled clips

def _clip(rng, fwd, yaw=0.0, turn_frames=0, frames=40):
    """Controls (frames, 3) of a clip: ``fwd`` m/s, the middle ``turn_frames`` frames turning ``yaw`` rad/s."""
    c = np.zeros((frames, 3))
    c[:, 1] = fwd * (1 + rng.normal(0, 0.01, frames))
    a = (frames - turn_frames) // 2
    c[a:a + turn_frames, 2] = yaw * (1 + rng.normal(0, 0.01, turn_frames))
    return c / FPS


def _labelled(seed=0):
    """Two styles with known speeds, a third ("youthful") with walks only; turning walks turn for half
    their frames (left and right), as a Bandai take walks straight before and after its turn."""
    rng = np.random.default_rng(seed)
    clips, style, content = [], [], []
    for name, s in (("elderly", ELDERLY), ("active", ACTIVE)):
        for _ in range(6):
            clips += [_clip(rng, s.walk), _clip(rng, s.run), _clip(rng, 0.9 * s.walk, s.turn_rate, 20),
                      _clip(rng, 0.9 * s.walk, -s.turn_rate, 20)]
            style += [name] * 4
            content += ["walk", "run", "walk-turn-left", "walk-turn-right"]
    for _ in range(3):
        clips.append(_clip(rng, 1.3))
        style.append("youthful")
        content.append("walk")
    return np.stack(clips), np.array(style), np.array(content)


def test_per_style_speeds_are_recovered_from_labelled_clips():
    controls, style, content = _labelled()
    table = calibrate_by_style(controls, style, content, FPS)
    assert sorted(table.styles) == ["active", "elderly", "youthful"]
    for name, want in (("elderly", ELDERLY), ("active", ACTIVE)):
        got = table.for_style(name)
        for key in ("walk", "run", "turn_rate"):
            assert getattr(got, key) == pytest.approx(getattr(want, key), rel=0.02), (name, key)
        assert got.strafe == pytest.approx(got.walk / 2)
        d = np.abs(np.diff(controls[style == name], axis=1)).reshape(-1, 3) * FPS**2  # as calibrate does
        assert got.accel == pytest.approx(np.percentile(d[:, 1], 90))
        assert got.yaw_accel == pytest.approx(np.percentile(d[:, 2], 90))
    # a style without runs or turns takes the all-styles values of those, its own walk
    y = table.for_style("youthful")
    assert y.walk == pytest.approx(1.3, rel=0.02)
    assert (y.run, y.turn_rate) == (table.default.run, table.default.turn_rate)
    # the default row is the same over every clip
    every_run = controls[content == "run"][..., 1].ravel() * FPS
    assert table.default.run == pytest.approx(np.median(every_run))
    assert np.radians(15) < table.default.turn_rate and TURNING == pytest.approx(np.radians(15))
    assert table.for_style(None) == table.default and table.for_style("feminine") == table.default


def test_calibration_takes_prepared_clips_and_refuses_missing_contents():
    controls, style, content = _labelled()
    poses = np.zeros(controls.shape[:2] + (HUMANOID3D.pose_dim,))
    full = np.concatenate([poses, controls], axis=-1)  # (N, F, P + 3): the last three columns are read
    assert calibrate_by_style(full, style, content, FPS) == calibrate_by_style(controls, style, content, FPS)
    with pytest.raises(ValueError, match="run"):
        keep = content != "run"
        calibrate_by_style(controls[keep], style[keep], content[keep], FPS)
    with pytest.raises(ValueError, match="labels"):
        calibrate_by_style(controls, style[:-1], content, FPS)


def test_the_cli_prints_per_style_rows_for_a_labelled_file(tmp_path, capsys):
    controls, style, content = _labelled()
    n = len(controls)
    clips = np.concatenate([np.zeros(controls.shape[:2] + (HUMANOID3D.pose_dim,)), controls], -1).astype(np.float32)
    path = tmp_path / "labelled.npz"
    save_prepared(path, PreparedData(clips, HUMANOID3D, FPS, np.array([f"t{i}" for i in range(n)]), np.arange(n),
                                     np.zeros(n, np.int64), style=style, content=content))
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    table = calibrate_by_style(clips, style, content, FPS)
    for name in ("all", "active", "elderly", "youthful"):
        row = table.default if name == "all" else table.styles[name]
        assert any(line.split()[:3] == [name, "walk", f"{row.walk:.2f}"] for line in out.splitlines()), name
    unlabelled = tmp_path / "plain.npz"
    save_prepared(unlabelled, PreparedData(clips, HUMANOID3D, FPS, np.array([f"t{i}" for i in range(n)]),
                                           np.arange(n), np.zeros(n, np.int64)))
    assert main([str(unlabelled)]) == 0
    assert "by content label" not in capsys.readouterr().out


# ------------------------------------------------------------------ the table and segments with styles

def test_a_speed_table_round_trips_and_names_bad_fields():
    d = TABLE.to_dict()
    assert d == {"speeds": DEFAULT_SPEEDS.to_dict(), "styles": {"elderly": ELDERLY.to_dict(), "active": ACTIVE.to_dict()}}
    assert SpeedTable.from_dict(json.loads(json.dumps(d))) == TABLE
    assert SpeedTable.from_dict({"speeds": DEFAULT_SPEEDS.to_dict()}) == DEFAULT_TABLE
    bad_walk = {**ELDERLY.to_dict(), "walk": -1}
    for section, message in [
        ({"speeds": {**DEFAULT_SPEEDS.to_dict(), "run": "fast"}}, r"speeds\.run: expected a finite number > 0"),
        ({"styles": {}}, r"speeds: missing"),
        ({"speeds": DEFAULT_SPEEDS.to_dict(), "styles": {"elderly": bad_walk}}, r"styles\.elderly\.walk: expected"),
        ({"speeds": {k: v for k, v in DEFAULT_SPEEDS.to_dict().items() if k != "accel"}}, r"speeds\.accel: missing"),
        ({"speeds": {**DEFAULT_SPEEDS.to_dict(), "jog": 2.0}}, r"speeds: unknown field\(s\) \['jog'\]"),
        ({"speeds": DEFAULT_SPEEDS.to_dict(), "styles": []}, r"styles: expected an object"),
        ({"speeds": DEFAULT_SPEEDS.to_dict(), "extra": 1}, r"unknown field\(s\) \['extra'\]"),
    ]:
        with pytest.raises(ValueError, match=message):
            SpeedTable.from_dict(section)


def test_rows_without_styles_are_those_of_the_plain_speeds():
    commands = [Command("walk", 12), Command("turn-left", 9, turn_rate=1.2), Command("run", 40), Command("stop", 7)]
    plain = command_controls(commands, FPS, LEFT, start=[0.01, 0.02, -0.03])
    for speeds, style in ((DEFAULT_TABLE, None), (DEFAULT_TABLE, "elderly"), (TABLE, None), (TABLE, "normal")):
        got = command_controls(commands, FPS, LEFT, start=[0.01, 0.02, -0.03], speeds=speeds, style=style)
        assert got.tobytes() == plain.tobytes()
    # the calibrated humanoid3d numbers, as before: a run reaches 2.91 m/s
    assert plain[-8, 1] * FPS == pytest.approx(DEFAULT_SPEEDS.run, rel=1e-5)


def test_a_segment_that_names_a_style_switches_speeds_and_ramp_at_its_first_frame():
    commands = [Command("walk", 30), Command("walk", 40, style="elderly"), Command("turn-left", 30)]
    goal = targets(commands, FPS, LEFT, TABLE, style="active")
    assert goal[29, 1] * FPS == pytest.approx(ACTIVE.walk) and goal[30, 1] * FPS == pytest.approx(ELDERLY.walk)
    assert goal[70, 2] * FPS == pytest.approx(ELDERLY.turn_rate)  # the next segment keeps the style
    rows = command_controls(commands, FPS, LEFT, speeds=TABLE, style="active").astype(np.float64)
    dz = np.diff(np.concatenate([[0.0], rows[:, 1]]))
    assert dz[0] == pytest.approx(ACTIVE.accel / FPS**2, rel=1e-5)  # active's ramp before the change
    assert rows[29, 1] * FPS == pytest.approx(ACTIVE.walk, rel=1e-5)
    assert dz[30] == pytest.approx(-ELDERLY.accel / FPS**2, rel=1e-5)  # elderly's ramp from frame 30 on
    assert np.abs(dz[30:]).max() <= ELDERLY.accel / FPS**2 * (1 + 1e-5)
    assert rows[69, 1] * FPS == pytest.approx(ELDERLY.walk, rel=1e-5)
    assert np.abs(np.diff(rows[70:, 2])).max() <= ELDERLY.yaw_accel / FPS**2 * (1 + 1e-5)
    # plain speeds ignore the segment's style (the style still changes, see segment_styles)
    same = command_controls(commands, FPS, LEFT, speeds=ACTIVE)
    assert same[60, 1] * FPS == pytest.approx(ACTIVE.walk, rel=1e-5)


def test_segment_styles_lists_each_change_at_its_frame_offset():
    commands = [Command("walk", 5), Command("run", 7, style="active"), Command("stop", 3),
                Command("walk", 4, style="active"), Command("walk", 2, style="elderly")]
    assert segment_styles(commands) == [(5, "active"), (19, "elderly")]
    assert segment_styles(commands, style="active") == [(19, "elderly")]
    assert segment_styles([Command("walk", 3, style="normal")], style="elderly") == [(0, "normal")]
    assert segment_styles([Command("walk", 3)]) == []


def test_segment_styles_are_checked_as_names_here_and_against_the_model_by_the_caller():
    with pytest.raises(ValueError, match=r"controls\[1\]\.style: expected a non-empty style name"):
        check_commands([Command("walk", 3), Command("walk", 3, style="")], "controls")
    check_commands([Command("walk", 3, style="sleepy")])  # a name: the model's own list is the caller's
    names = ("active", "elderly", "normal")
    check_styles([Command("walk", 3, style="elderly"), Command("walk", 3)], names, "controls")
    with pytest.raises(StyleError, match=r"controls\[1\]\.style: unknown style 'sleepy' "
                                         r"\(this model's styles: active, elderly, normal\)"):
        check_styles([Command("walk", 3), Command("walk", 3, style="sleepy")], names, "controls")
    with pytest.raises(ValueError, match=r"commands\[0\]\.style: 'elderly': this model has no styles"):
        check_styles([Command("walk", 3, style="elderly")], ())


# ------------------------------------------------------------------ the manifest's commands and license

@pytest.fixture(scope="module")
def styled_dir(tmp_path_factory):
    return make_analytic_bundle(tmp_path_factory.mktemp("styled"), styles=["active", "elderly", "normal"])


def _manifest(bundle_dir) -> dict:
    return json.loads((bundle_dir / "manifest.json").read_text())


def test_a_manifest_without_commands_has_the_default_table(analytic_bundle_dir):
    raw = _manifest(analytic_bundle_dir)
    m = Manifest.from_dict(raw)
    assert m.commands is None and m.command_speeds == DEFAULT_TABLE and m.command_speeds.default == DEFAULT_SPEEDS
    assert m.license is None and "commands" not in m.to_dict() and "license" not in m.to_dict()
    assert m.to_dict() == raw


def test_a_manifest_with_commands_and_license_round_trips(styled_dir):
    d = _manifest(styled_dir)
    table = SpeedTable(DEFAULT_SPEEDS, {"elderly": ELDERLY, "active": ACTIVE})
    d["commands"], d["license"] = table.to_dict(), "CC-BY-NC-4.0"
    m = Manifest.from_dict(d)
    assert m.command_speeds == table and m.command_speeds.for_style("elderly") == ELDERLY
    assert m.command_speeds.for_style("normal") == DEFAULT_SPEEDS and m.license == "CC-BY-NC-4.0"
    assert m.to_dict()["commands"] == table.to_dict() and m.to_dict()["license"] == "CC-BY-NC-4.0"
    assert Manifest.from_dict(json.loads(json.dumps(m.to_dict()))).to_dict() == m.to_dict()
    assert not {"commands", "license"} & set(m.extra)


@pytest.mark.parametrize("value", ["MIT", "CC-BY-NC-4.0", "Apache-2.0", "GPL-2.0+", "MIT AND Zlib", "MIT OR Apache-2.0"])
def test_spdx_licenses_are_taken(analytic_bundle_dir, value):
    assert Manifest.from_dict({**_manifest(analytic_bundle_dir), "license": value}).license == value


@pytest.mark.parametrize("value", ["", "MIT License", "CC BY-NC 4.0", "MIT/Zlib", 3, ["MIT"], "MIT AND", "MIT and Zlib"])
def test_a_bad_license_names_the_field(analytic_bundle_dir, value):
    with pytest.raises(ValueError, match=r"^license: expected an SPDX identifier"):
        Manifest.from_dict({**_manifest(analytic_bundle_dir), "license": value})


def test_command_rows_must_be_styles_of_the_model(styled_dir, analytic_bundle_dir, tmp_path):
    d = _manifest(styled_dir)
    d["commands"] = SpeedTable(DEFAULT_SPEEDS, {"sleepy": ELDERLY}).to_dict()
    with pytest.raises(ValueError, match=r"commands\.styles: \['sleepy'\] are not styles of this model "
                                         r"\(the model's styles are \['active', 'elderly', 'normal'\]\)"):
        Manifest.from_dict(d)
    d = _manifest(analytic_bundle_dir)
    d["commands"] = SpeedTable(DEFAULT_SPEEDS, {"elderly": ELDERLY}).to_dict()
    with pytest.raises(ValueError, match=r"commands\.styles: \['elderly'\].*the model has no styles"):
        Manifest.from_dict(d)
    d["commands"] = {"speeds": {**DEFAULT_SPEEDS.to_dict(), "walk": 0}}
    with pytest.raises(ValueError, match=r"^commands: speeds\.walk: expected a finite number > 0"):
        Manifest.from_dict(d)
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match=r"manifest\.json: commands: speeds\.walk"):
        read_manifest(tmp_path)


def test_an_unstyled_manifest_may_give_its_own_default_row(analytic_bundle_dir):
    d = _manifest(analytic_bundle_dir)
    d["commands"] = {"speeds": ELDERLY.to_dict()}
    m = Manifest.from_dict(d)
    assert m.command_speeds == SpeedTable(ELDERLY, {}) and m.to_dict()["commands"] == {"speeds": ELDERLY.to_dict(),
                                                                                       "styles": {}}


def test_the_int8_variant_keeps_the_license_and_the_command_speeds(tmp_path):
    from model.runtime.bundle import write_manifest
    from model.runtime.quantize import quantize_bundle

    src = make_analytic_bundle(tmp_path / "src", styles=["active", "elderly", "normal"], license="CC-BY-NC-4.0")
    d = _manifest(src)
    d["commands"] = SpeedTable(DEFAULT_SPEEDS, {"elderly": ELDERLY}).to_dict()
    write_manifest(src, d)
    q = read_manifest(quantize_bundle(src, tmp_path / "int8"))
    assert q.model["precision"] == "int8" and q.license == "CC-BY-NC-4.0"
    assert q.command_speeds == SpeedTable(DEFAULT_SPEEDS, {"elderly": ELDERLY}) and q.style == read_manifest(src).style


def test_the_cli_named_controls_take_the_speeds_of_the_style_in_effect(styled_dir):
    from model.runtime.cli import _with_style_changes, named_controls

    d = _manifest(styled_dir)
    d["commands"] = SpeedTable(DEFAULT_SPEEDS, {"elderly": ELDERLY, "active": ACTIVE}).to_dict()
    m = Manifest.from_dict(d)
    assert m.style.default == "normal"
    plain = named_controls("walk", 60, m)  # the default style has no row of its own: the default speeds
    assert plain[-1, 1] * m.fps == pytest.approx(DEFAULT_SPEEDS.walk, rel=1e-5)
    slow = named_controls("walk", 60, m, style="elderly")
    assert slow[-1, 1] * m.fps == pytest.approx(ELDERLY.walk, rel=1e-5)
    changed = named_controls("walk", 80, m, style="elderly", style_changes=[(40, "active")])
    np.testing.assert_array_equal(changed[:40], named_controls("walk", 40, m, style="elderly"))
    assert np.diff(changed[39:41, 1])[0] == pytest.approx(ACTIVE.accel / m.fps**2, rel=1e-4)
    assert changed[-1, 1] * m.fps == pytest.approx(ACTIVE.walk, rel=1e-5)
    # the cut: pieces from each change on name its style; several changes at one frame, the last
    cut = _with_style_changes([Command("walk", 10), Command("run", 10)], [(5, "active"), (10, "elderly"),
                                                                          (10, "normal"), (15, "active")])
    assert [(c.name, c.frames, c.style) for c in cut] == [("walk", 5, None), ("walk", 5, "active"),
                                                          ("run", 5, "normal"), ("run", 5, "active")]
