"""A bad config gets one line naming the key or the path and exit status 2."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from utm_predict import config
from utm_predict.cli import main
from utm_predict.predict import registry


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "utm_predict.cli", *args], capture_output=True, text=True, timeout=60)


def test_defaults_load_and_are_the_documented_ones() -> None:
    cfg = config.load()
    assert cfg.separation.horizontal_m == pytest.approx(609.6)
    assert cfg.separation.vertical_m == pytest.approx(76.2)
    assert cfg.lookahead_s == 120
    assert cfg.connect == ("udpin:127.0.0.1:14550",)


def test_file_and_set_overrides_layer_in_order(tmp_path: Path) -> None:
    user = tmp_path / "site.yaml"
    user.write_text("separation:\n  horizontal_m: 300\nlookahead_s: 60\n")
    cfg = config.load(user, ["lookahead_s=90", "reference.lat=51.5"])
    assert cfg.separation.horizontal_m == 300
    assert cfg.separation.vertical_m == pytest.approx(76.2)
    assert cfg.lookahead_s == 90
    assert cfg.reference.lat == 51.5


@pytest.mark.parametrize("override, named", [
    ("separation.horizontl_m=300", "separation.horizontl_m"),
    ("separation.horizontal_m=-5", "separation.horizontal_m"),
    ("separation.vertical_m=abc", "separation.vertical_m"),
    ("reference.lat=95", "reference.lat"),
    ("lookahead_s=600", "lookahead_s"),
    ("predictor=magic", "predictor"),
    ("samples=0", "samples"),
    ("separation=3", "separation"),
])
def test_bad_set_exits_2_with_one_line_naming_the_key(tmp_path: Path, override: str, named: str) -> None:
    result = _run("replay", str(tmp_path / "none.tlog"), "--set", override)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert named in lines[0]


def test_bad_config_file_exits_2_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("separation: [1, 2\n")
    result = _run("replay", str(tmp_path / "none.tlog"), "--config", str(bad))
    assert result.returncode == 2
    assert str(bad) in result.stderr and len(result.stderr.strip().splitlines()) == 1
    result = _run("replay", str(tmp_path / "none.tlog"), "--config", str(tmp_path / "missing.yaml"))
    assert result.returncode == 2 and "missing.yaml" in result.stderr


def test_missing_tlog_exits_2_naming_the_path(tmp_path: Path) -> None:
    result = _run("replay", str(tmp_path / "none.tlog"), "--alerts", str(tmp_path / "a.jsonl"))
    assert result.returncode == 2
    assert "none.tlog" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_the_levels_are_one_set_of_names_with_shorter_horizons_for_uas_pairs() -> None:
    cfg = config.load()
    names = [lv.name for lv in cfg.alert_levels]
    assert names == [lv.name for lv in cfg.alert_levels_uas] == ["advisory", "caution", "warning"]
    for manned, uas in zip(cfg.alert_levels, cfg.alert_levels_uas):
        assert uas.max_time_to_los_s < manned.max_time_to_los_s
    assert all(lv.false_alerts_per_h > 0 for lv in cfg.alert_levels)


LEVEL = "{name: %s, min_probability: 0.5, max_time_to_los_s: 20}"


@pytest.mark.parametrize("override, named", [
    ("alert_levels_uas=[%s, %s, %s]" % (LEVEL % "advisory", LEVEL % "warning", LEVEL % "caution"),
     "alert_levels_uas"),  # the same names, another order
    ("alert_levels_uas=[%s]" % (LEVEL % "warning"), "alert_levels_uas"),
    ("alert_levels_uas=[]", "alert_levels_uas"),
    ("alert_levels=[%s]" % (LEVEL % "warning"), "alert_levels_uas"),  # the UAS set no longer matches
    ("alert_levels_uas=[{name: advisory, min_probability: 0.5, max_time_to_los_s: 20, false_alerts_per_h: -1}, "
     "%s, %s]" % (LEVEL % "caution", LEVEL % "warning"), "alert_levels_uas[0].false_alerts_per_h"),
    ("alert_levels=[{name: advisory, min_probability: 0.5}]", "alert_levels[0]"),
])
def test_mismatched_or_bad_level_sets_are_refused_naming_the_key(override: str, named: str) -> None:
    with pytest.raises(config.ConfigError) as refused:
        config.load(overrides=[override])
    assert named in str(refused.value)


def test_level_sets_naming_different_levels_exit_2_with_one_line(tmp_path: Path) -> None:
    result = _run("replay", str(tmp_path / "none.tlog"), "--set", "alert_levels_uas=[%s]" % (LEVEL % "warning"))
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "'alert_levels_uas' must name the same levels in the same order" in result.stderr
    assert "(advisory, caution, warning), got warning" in result.stderr


def test_a_user_file_may_give_both_level_sets_with_their_budgets(tmp_path: Path) -> None:
    user = tmp_path / "levels.yaml"
    user.write_text("alert_levels:\n"
                    "  - {name: caution, min_probability: 0.3, max_time_to_los_s: 40, false_alerts_per_h: 0.5}\n"
                    "  - {name: warning, min_probability: 0.9, max_time_to_los_s: 15}\n"
                    "alert_levels_uas:\n"
                    "  - {name: caution, min_probability: 0.3, max_time_to_los_s: 20}\n"
                    "  - {name: warning, min_probability: 0.9, max_time_to_los_s: 6}\n")
    cfg = config.load(user)
    assert [(lv.name, lv.max_time_to_los_s, lv.false_alerts_per_h) for lv in cfg.alert_levels] == [
        ("caution", 40.0, 0.5), ("warning", 15.0, None)]
    assert [lv.max_time_to_los_s for lv in cfg.alert_levels_uas] == [20.0, 6.0]


def test_train_help_lists_each_trainable_predictors_option_keys(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit:
        main(["train", "--help"])
    assert exit.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())  # as one line, whatever the wrapping
    for name in registry.trainable_names():
        settings = registry.settings_of(name)()
        keys = ", ".join(f"{f.name}={getattr(settings, f.name)}" for f in dataclasses.fields(settings))
        assert f"{name}: {keys}" in help_text


@pytest.mark.parametrize("source", [["--data"], ["--tlogs"]])
@pytest.mark.parametrize(("predictor", "valid"), [("gmr", "components, reg_covar"),
                                                  ("gmrnet", "epochs, trajair1_epochs")])
def test_an_unknown_option_is_refused_before_any_data_is_read(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                              source: list[str], predictor: str, valid: str) -> None:
    args = ["train", "--predictor", predictor, *source, str(tmp_path / "missing"), "--out", str(tmp_path / "m.pt")]
    assert main(args + ["--option", "colours=3"]) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "colours" in error and valid in error
    assert main(args) == 2  # without it, the missing data is what is refused
    assert "missing" in capsys.readouterr().err


def _schema_keys(model: type[config.Settings], prefix: str = "") -> set[str]:
    """Every dotted setting of a schema section; a field holding a section is walked into."""
    keys = set()
    for name, field in model.model_fields.items():
        if isinstance(field.annotation, type) and issubclass(field.annotation, config.Settings):
            keys |= _schema_keys(field.annotation, f"{prefix}{name}.")
        else:
            keys.add(prefix + name)
    return keys


def _mapping_keys(mapping: dict, schema: type[config.Settings], prefix: str = "") -> set[str]:
    keys = set()
    for name, value in mapping.items():
        field = schema.model_fields.get(name)
        section = field is not None and isinstance(field.annotation, type) and issubclass(field.annotation,
                                                                                           config.Settings)
        keys |= _mapping_keys(value, field.annotation, f"{prefix}{name}.") if section else {prefix + name}
    return keys


def test_default_yaml_gives_every_setting_of_the_schema_and_nothing_else() -> None:
    defaults = config.default_mapping()
    assert _mapping_keys(defaults, config.Config) == _schema_keys(config.Config)
    assert config.Config.model_validate(defaults) == config.load()


def _sections(model: type[config.Settings]) -> set[type[config.Settings]]:
    """A section and every section its fields hold, also inside tuples and mappings (levels, links)."""
    found = {model}
    for field in model.model_fields.values():
        for inner in [field.annotation, *getattr(field.annotation, "__args__", ())]:
            if isinstance(inner, type) and issubclass(inner, config.Settings) and inner not in found:
                found |= _sections(inner)
    return found


def test_every_setting_has_a_description() -> None:
    sections = _sections(config.Config)
    assert {config.AlertLevel, config.Link, config.Tracking} <= sections
    undocumented = [f"{s.__name__}.{n}" for s in sections for n, f in s.model_fields.items() if not f.description]
    assert undocumented == []


def test_settings_are_built_by_keyword_and_refuse_unknown_keys() -> None:
    tracking = config.load().tracking
    with pytest.raises(TypeError):
        config.Separation(600.0, 75.0)  # type: ignore[misc]
    assert tracking.replaced(max_aircraft=3).max_aircraft == 3
    with pytest.raises(ValueError, match="max_aircraft"):
        tracking.replaced(max_aircraft=1)
    with pytest.raises(ValueError, match="colour"):
        config.Separation(horizontal_m=600.0, vertical_m=75.0, colour=3)


def test_a_link_reads_its_key_file_and_a_required_signature_needs_one(tmp_path: Path) -> None:
    key = tmp_path / "gcs.key"
    key.write_text("00" * 32)
    key.chmod(0o600)
    user = tmp_path / "links.yaml"
    user.write_text(f'links:\n  "udpin:127.0.0.1:14551": {{sources: [own_uav], signing_key: {key}, '
                    f'require_signed: true}}\n')
    link = config.load(user).links["udpin:127.0.0.1:14551"]
    assert link.sources == frozenset({"own_uav"}) and link.signing_key == bytes(32) and link.require_signed
    user.write_text('links:\n  "udpin:127.0.0.1:14551": {require_signed: true}\n')
    with pytest.raises(config.ConfigError) as refused:
        config.load(user)
    assert str(refused.value) == "config key \"links['udpin:127.0.0.1:14551'].require_signed\" needs signing_key " \
                                 "on the same link"


@pytest.mark.parametrize("override, message", [
    ("tracking.drop_after_s=-1", "config key 'tracking.drop_after_s' must be > 0, got -1"),
    ("tracking.max_aircraft=2.5", "config key 'tracking.max_aircraft' must be a valid integer, got 2.5"),
    ("samples=true", "config key 'samples' must be a valid integer, got True"),
    ("tracking.max_report_age_s=20",
     "config key 'tracking.max_report_age_s' must be below 'tracking.drop_after_s' (10), got 20"),
    ("identity.same_aircraft=[[sys1, sys1]]",
     "config key 'identity.same_aircraft[0]' must be two different aircraft ids, got [sys1, sys1]"),
    ("identity.default_accuracy_m.adsb=0", "config key 'identity.default_accuracy_m.adsb' must be > 0, got 0"),
])
def test_a_bad_value_is_named_by_its_dotted_key_in_one_line(override: str, message: str) -> None:
    with pytest.raises(config.ConfigError) as refused:
        config.load(overrides=[override])
    assert str(refused.value) == message
