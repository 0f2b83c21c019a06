import json
import re
import tomllib
import typing
from pathlib import Path

import pytest

from ppt.config import (
    MOVED,
    REMOVED,
    _convert,
    config_keys,
    configure,
    from_dict,
    override,
    preset,
    read_config,
    split_overrides,
    to_dict,
    upgrade_config,
)
from ppt.host import checkpoint_due
from ppt.learn.config import ConfigError, TrainConfig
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
                                 "flight.max_time=4", "task.bounds.speed=(2.0, 10.0)", "sac.initial_temperature=0.2"])  # fmt: skip
    assert c.envs == 32 and c.sac.learning_rate == 1e-3 and c.sac.hidden == (64, 64) and c.setting == "onestep"
    assert c.flight.max_time == 4.0 and c.task.bounds.speed == (2.0, 10.0) and c.sac.initial_temperature == 0.2


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("envz=3", "unknown config key 'envz'; did you mean envs?"),
        ("sac.lr=3", "unknown config key 'sac.lr'"),
        ("learning_rate=3", "did you mean sac.learning_rate or vae.learning_rate?"),
        ("flight.engine=mjx", "config key 'flight.engine' was removed: MJX's step is a check of ppt's"),
        ("envs=abc", "envs must be an integer"),
        ("envs=0", "envs must be >= 1"),
        ("sac.tau=2", "tau must be in (0, 1]"),
        ("task.radius=(9, 4)", "radius must be finite with low <= high"),
        ("vae_update_every=7", "vae_update_every (7) must divide envs"),
        ("sac=3", "sac is a group of settings"),
        ("envs", "must look like key=value"),
        ("learning_starts=10000000", "nothing is learned"),
        (
            "identity=latent",
            "identity must be one of ('vae+estimate', 'vae', 'summary', 'privileged', 'estimate', 'none')",
        ),
        ("vae.parts=wings", "parts must be one of ('all', 'position', 'velocity', 'orientation')"),
        ("relabel=1.5", "relabel must be a fraction in [0, 1], got 1.5"),
        ("relabel=-0.1", "relabel must be a fraction in [0, 1]"),
        ("relabel=nan", "relabel must be a number"),
        ("action_frame=plane", "action_frame must be one of ('world', 'target')"),
        ("critic=q", "critic must be one of ('reward', 'miss')"),
        ("planner.refine_steps=3", "planner.refine_steps > 0 only with critic=miss, got 3"),
        ("planner.residual_width=-1", "planner.residual_width must be >= 0 (action units)"),
        (
            "planner.residual_width=0.2",
            "planner.residual_width corrects the refined launches by previous throws: it needs planner.refine_steps",
        ),
        ("planner.fit_steps=2", "planner.fit_steps > 0 only with critic=miss and identity one of"),
        ("planner=3", "planner is a group of settings"),
        ("bank_share=1", "bank_share must be a fraction in [0, 1), got 1"),
        ("bank_share=-0.5", "bank_share must be a fraction in [0, 1)"),
        (
            "bank_share=0.25",
            "bank_share mixes the estimator's bank into SAC batches: it needs identity one of",
        ),
        ("planner.fit_prior=-1", "planner.fit_prior must be > 0"),
        ("estimator.throws=0", "throws >= 1"),
    ],
)
def test_bad_overrides_give_one_clear_error(assignment, message):
    with pytest.raises(ConfigError) as err:
        override(TrainConfig(), [assignment])
    assert message in str(err.value) and "\n" not in str(err.value)


def test_an_estimate_reads_the_throws_held_and_with_none_is_the_prior():
    for identity in ("estimate", "vae+estimate"):
        assert override(TrainConfig(), [f"identity={identity}", "history=1"]).identity == identity
        assert (
            override(TrainConfig(), [f"identity={identity}", "history=0"]).history == 0
        )  # n = 0: the prior's estimate
    banked = ["identity=estimate", "history=5"]
    assert override(TrainConfig(), [*banked, "estimator.throws=5"]).estimator.throws == 5
    with pytest.raises(ConfigError, match=r"estimator.throws \(4\) must be at least history \(5\)"):
        override(TrainConfig(), [*banked, "estimator.throws=4"])
    assert override(TrainConfig(), ["identity=vae", "history=5", "estimator.throws=4"]).history == 5  # no bank
    for bad in ("estimator.histories=0", "estimator.throws=0", "estimator.designs=-1"):
        with pytest.raises(ConfigError):
            override(TrainConfig(), ["identity=estimate", bad])


def test_banked_sac_rows_need_a_one_step_bank_estimator_with_throws_beyond_the_history():
    banked = ["setting=onestep", "identity=estimate", "history=5", "bank_share=0.25"]
    assert override(TrainConfig(), [*banked, "estimator.throws=6"]).bank_share == 0.25
    with pytest.raises(ConfigError, match=r"bank_share needs estimator.throws \(5\) > history \(5\)"):
        override(TrainConfig(), [*banked, "estimator.throws=5"])
    with pytest.raises(ConfigError, match="bank_share mixes the estimator's bank"):
        override(TrainConfig(), [*banked, "estimator.throws=6", "identity=privileged"])
    # multistep: each banked throw is scored by its own miss, so only beside a miss critic
    with pytest.raises(ConfigError, match="bank_share with a multistep critic of Q"):
        override(TrainConfig(), [*banked, "estimator.throws=6", "setting=multistep"])
    multistep = override(TrainConfig(), [*banked, "estimator.throws=6", "setting=multistep", "critic=miss"])
    assert multistep.bank_share == 0.25


def test_the_planes_fit_needs_a_miss_critic_a_history_and_a_state_holding_the_plane():
    fitted = ["setting=onestep", "critic=miss", "planner.fit_steps=3"]
    for identity in ("estimate", "privileged"):
        assert override(TrainConfig(), [*fitted, f"identity={identity}"]).planner.fit_steps == 3
    assert (
        override(TrainConfig(), [*fitted, "identity=privileged", "history=0"]).planner.fit_steps == 3
    )  # nothing to fit: a no-op
    for bad in (["identity=vae"], ["identity=summary"]):
        with pytest.raises(ConfigError, match="planner.fit_steps > 0 only with critic=miss"):
            override(TrainConfig(), [*fitted, *bad])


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


@pytest.mark.parametrize("key", [*REMOVED, "physics.integrator", "physics.paper.thickness"])
def test_a_removed_key_says_where_it_went_in_one_line(key):
    with pytest.raises(ConfigError) as err:
        override(TrainConfig(), [f"{key}=1"])
    message = str(err.value)
    assert message.startswith(f"config key {key!r} was removed: ") and "\n" not in message
    assert not any(k == key or k.startswith(f"{key}.") for k in config_keys())  # gone, not only refused


@pytest.mark.parametrize("key", sorted(REMOVED))
def test_a_run_folders_config_with_a_removed_key_is_refused_by_name(tmp_path, key):
    """A config.json written before the removal names the key beside today's: one line, where it went."""
    values = to_dict(TrainConfig())
    *groups, name = key.split(".")
    node = values
    for group in groups:
        node = node[group]
    node[name] = {"integrator": "rk4"} if key == "physics" else 1
    path = tmp_path / "config.json"
    path.write_text(json.dumps(values))
    with pytest.raises(ConfigError) as err:
        read_config(path)
    assert str(err.value) == f"{path}: config key {key!r} was removed: {REMOVED[key]}"


@pytest.mark.parametrize("key", sorted(MOVED))
def test_a_moved_key_given_by_its_old_name_says_its_new_name_in_one_line(key):
    with pytest.raises(ConfigError) as err:
        override(TrainConfig(), [f"{key}=1"])
    assert str(err.value) == f"config key {key!r} moved: it is now {MOVED[key]}"
    assert MOVED[key] in config_keys() and key not in config_keys()  # moved, not removed or kept


# A config of the shape run folders and results JSONs recorded before the keys moved into groups,
# each moved key a value of its own, and the same config written with the new keys.
FLAT = {
    "eval_every": 2, "eval_designs": 5, "eval_seed": 7, "eval_episodes": 15, "refine_steps": 4,
    "residual_width": 0.5, "fit_steps": 2, "fit_prior": 3.0, "checkpoint_every": 6, "checkpoint_seconds": 30.0,
}  # fmt: skip
GROUPED = [
    "evaluation.every=2", "evaluation.designs=5", "evaluation.seed=7", "evaluation.episodes=15",
    "planner.refine_steps=4", "planner.residual_width=0.5", "planner.fit_steps=2", "planner.fit_prior=3.0",
    "checkpoints.every=6", "checkpoints.seconds=30.0", "critic=miss", "identity=estimate",
]  # fmt: skip


def test_a_config_recorded_before_the_groups_reads_as_the_one_built_from_the_new_keys(tmp_path):
    new = override(TrainConfig(), GROUPED)
    rest = {k: v for k, v in to_dict(new).items() if k not in ("evaluation", "planner", "checkpoints")}
    old = {**rest, **FLAT}
    assert from_dict(upgrade_config(old)) == new and upgrade_config(to_dict(new)) == to_dict(new)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(old))
    assert read_config(path) == new  # a run folder's, as --resume and ppt.render read it


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("evaluation.episodes=30", "evaluation.episodes (30) must be a multiple of evaluation.designs (20)"),
        ("evaluation.every=0", "evaluation.every must be >= 1, got 0"),
        ("evaluation.designs=0", "evaluation.designs must be >= 1, got 0"),
        ("checkpoints.every=0", "checkpoints.every must be >= 1, got 0"),
        ("checkpoints.seconds=-1", "checkpoints.seconds must be >= 0, got -1.0"),
        ("planner.refine_steps=-1", "planner.refine_steps must be >= 0, got -1"),
        ("planner.fit_steps=-1", "planner.fit_steps must be >= 0, got -1"),
        ("planner.residual_width=-0.5", "planner.residual_width must be >= 0 (action units), got -0.5"),
        ("planner.fit_prior=0", "planner.fit_prior must be > 0, got 0.0"),
    ],
)
def test_each_group_refuses_its_own_out_of_range_settings_in_one_line(assignment, message):
    """The group itself refuses them, built alone or as part of a config, with the same line."""
    key, value = assignment.split("=")
    group, name = key.split(".")
    cls = typing.get_type_hints(TrainConfig)[group]
    for build in (
        lambda: cls(**{name: type(getattr(cls(), name))(value)}),
        lambda: override(TrainConfig(), [assignment]),
    ):
        with pytest.raises(ConfigError) as err:
            build()
        assert str(err.value) == message


def test_a_union_tries_each_member():
    assert _convert(int | str, "abc", "k") == "abc" and _convert(int | str, 3, "k") == 3
    assert _convert(tuple[int, int] | float, 2.5, "k") == 2.5 and _convert(float | None, None, "k") is None
    with pytest.raises(ConfigError, match="k must be an integer, got 'x' or k must be a number"):
        _convert(int | float, "x", "k")


def test_the_final_setting_picks_the_preset_sizes():
    assert configure("cpu", "multistep", ["setting=onestep"]) == preset("cpu", "onestep")
    assert configure("cpu", "onestep", ["setting=multistep", "history=2"]) == override(preset("cpu"), ["history=2"])


def test_overrides_may_come_anywhere():
    argv = ["--seeds", "11", "12", "history=5", "--out", "runs/a=b", "sac.tau=0.1"]
    assert split_overrides(argv) == (["--seeds", "11", "12", "--out", "runs/a=b"], ["history=5", "sac.tau=0.1"])


def test_checkpoints_come_before_checkpoints_seconds_pass():
    c = override(TrainConfig(), ["checkpoints.every=4", "checkpoints.seconds=60", "episodes=1536"])  # 12 chunks
    assert [checkpoint_due(c, i, 0.0, 1.0) for i in range(c.chunks)] == [i % 4 == 3 or i == 11 for i in range(12)]
    assert checkpoint_due(c, 0, 30.0, 31.0) and not checkpoint_due(c, 0, 30.0, 29.0)
    assert not checkpoint_due(override(c, ["checkpoints.seconds=0"]), 0, 1e9, 1e9)


def test_help_lists_the_config_keys_with_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "sac.learning_rate = 0.0003" in out and "flight.max_time = 6.0" in out and "history = 5" in out
    assert "physics" not in out


def test_the_cuda_extra_installs_the_pinned_jax():
    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    pins = dict(re.match(r"([\w\[\]-]+)==(\S+)", d).groups() for d in project["dependencies"] if "==" in d)
    (cuda,) = project["optional-dependencies"]["cuda"]
    assert re.match(r"jax\[cuda\d+\]==(\S+)", cuda).group(1) == pins["jax"] == pins["jaxlib"]


def test_a_string_setting_takes_its_text_as_written():
    # identity=none would parse as None; a string field keeps the text (and quotes still work).
    config = override(TrainConfig(), ["identity=none", "vae.parts='velocity'", "setting=onestep"])
    assert (config.identity, config.vae.parts, config.setting) == ("none", "velocity", "onestep")
    assert override(config, ["identity=vae"]).identity == "vae"
