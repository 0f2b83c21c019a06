import json

import pytest

from ppt.config import ConfigError, TrainConfig, from_dict, override, preset, to_dict
from ppt.train import main


def test_presets_round_trip_through_json():
    for name in ("paper", "fast", "cpu", "tiny"):
        for setting in ("onestep", "multistep"):
            config = preset(name, setting)
            assert from_dict(json.loads(json.dumps(to_dict(config)))) == config


def test_paper_preset_has_the_stable_baselines3_defaults():
    c = preset("paper")
    assert (c.sac.learning_rate, c.sac.batch_size, c.sac.tau, c.sac.gamma) == (3e-4, 256, 0.005, 0.99)
    assert (c.buffer_size, c.learning_starts, c.envs, c.gradient_steps, c.episodes) == (1_000_000, 100, 1, 1, 15000)
    assert c.episode_throws == 6 and preset("paper", "onestep").episode_throws == 1


def test_overrides_are_typed_and_nested():
    c = override(TrainConfig(), ["envs=32", "sac.learning_rate=1e-3", "sac.hidden=(64, 64)", "setting=onestep",
                                 "flight.max_time=4", "task.bounds.speed=(2.0, 10.0)", "sac.target_entropy=-2"])  # fmt: skip
    assert c.envs == 32 and c.sac.learning_rate == 1e-3 and c.sac.hidden == (64, 64) and c.setting == "onestep"
    assert c.flight.max_time == 4.0 and c.task.bounds.speed == (2.0, 10.0) and c.sac.target_entropy == -2.0


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("envz=3", "unknown config key 'envz'"),
        ("sac.lr=3", "unknown config key 'sac.lr'"),
        ("envs=abc", "envs must be an integer"),
        ("envs=0", "envs must be >= 1"),
        ("sac.tau=2", "tau must be in (0, 1]"),
        ("task.radius=(9, 4)", "radius must be finite with low <= high"),
        ("vae_update_every=7", "vae_update_every (7) must divide envs"),
        ("sac=3", "sac is a group of settings"),
        ("envs", "must look like key=value"),
        ("learning_starts=10000000", "nothing is learned"),
    ],
)
def test_bad_overrides_give_one_clear_error(assignment, message):
    with pytest.raises(ConfigError) as err:
        override(TrainConfig(), [assignment])
    assert message in str(err.value) and "\n" not in str(err.value)


def test_cli_reports_bad_config_in_one_line_without_compiling(capsys, tmp_path):
    assert main(["--preset", "tiny", "--run-dir", str(tmp_path / "r"), "sac.gamma=1.5"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "gamma" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_cli_rejects_unknown_preset_and_missing_vae(capsys, tmp_path):
    with pytest.raises(SystemExit):
        main(["--preset", "nope"])
    assert main(["--preset", "tiny", "--run-dir", str(tmp_path / "r"), f"vae_checkpoint={tmp_path / 'none'}"]) == 2
    assert "no checkpoint at" in capsys.readouterr().err
