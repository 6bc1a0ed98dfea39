"""Config: presets, round trips, every way a user can write a config wrong, and the CLI's refusals.

The only processes started here are short ``python -m zforce.deploy.cli`` calls that must refuse their
config (or print help) and exit before anything else starts.
"""

from __future__ import annotations

import dataclasses

import pytest

from zforce.common.config import ConfigError, RunConfig, apply_override, dumps_toml, loads_toml, to_dict
from zforce.deploy.configs import load, preset_names
from tests.helpers import run_zforce

pytestmark = pytest.mark.timeout(120)

TOP_LEVEL = [f.name for f in dataclasses.fields(RunConfig)]


# ------------------------------------------------------------------------------ presets
def test_there_are_presets():
    assert {"debug", "reacher-ppo", "halfcheetah-ppo"} <= set(preset_names())


@pytest.mark.parametrize("name", preset_names())
def test_preset_loads_and_round_trips_through_toml(name, tmp_path):
    config = load(name)
    assert isinstance(config, RunConfig)
    text = dumps_toml(config)
    again = loads_toml(text)
    assert again == config
    assert to_dict(again) == to_dict(config)
    # The stored file works as a config argument too (that is how the launcher starts roles).
    path = tmp_path / "config.toml"
    path.write_text(text)
    assert load(str(path)) == config


def test_round_trip_keeps_awkward_values():
    config = load("debug", ['run_dir="runs/ä b \\"q\\" \\\\ x"', "ppo.lr=1e-05", "ppo.hidden=[3, 5, 7]",
                            'bus.connect=["tcp/1.2.3.4:7447", "tcp/[::1]:7448"]', "seed=1_000_000",
                            "launch.max_wall_s=0.1", "bus.shared_memory=false"])
    assert config.run_dir == 'runs/ä b "q" \\ x'
    again = loads_toml(dumps_toml(config))
    assert again == config
    assert again.ppo.lr == 1e-5 and again.ppo.hidden == [3, 5, 7] and again.seed == 1_000_000


def test_default_config_round_trips():
    config = RunConfig()
    assert loads_toml(dumps_toml(config)) == config
    assert load() == config


# ------------------------------------------------------------------------------ refusals
def refused(*overrides: str, preset: str | None = "debug") -> str:
    with pytest.raises(ConfigError) as info:
        load(preset, list(overrides))
    return str(info.value)


def test_unknown_top_level_key_from_set_names_key_and_allowed_keys():
    message = refused("nope=1")
    assert "nope" in message
    for key in TOP_LEVEL:
        assert key in message


def test_unknown_nested_key_from_set_names_key_and_allowed_keys():
    message = refused("env.nope=1")
    assert "env.nope" in message
    for key in ("id", "num_envs", "max_episode_steps"):
        assert key in message


def test_unknown_keys_from_a_toml_file(tmp_path):
    top = tmp_path / "top.toml"
    top.write_text('name = "x"\nbogus_key = 3\n')
    message = refused(preset=str(top))
    assert "bogus_key" in message and "launch" in message and "seed" in message

    nested = tmp_path / "nested.toml"
    nested.write_text('[ppo]\nlr = 0.001\nlearning_rate = 0.1\n')
    message = refused(preset=str(nested))
    assert "ppo.learning_rate" in message and "minibatch_size" in message and "gae_lambda" in message

    # and an unknown table
    table = tmp_path / "table.toml"
    table.write_text('[plannr]\nm = 2048\n')
    message = refused(preset=str(table))
    assert "plannr" in message and "recorder" in message


def test_a_table_given_a_scalar_and_a_scalar_given_a_table():
    message = refused("env=3")
    assert message.startswith("env:") and "table" in message
    message = refused("name.x=1")
    assert "name" in message and "table" in message


@pytest.mark.parametrize("override, key, what", [
    ('env.num_envs="two"', "env.num_envs", "integer"),      # string for int
    ("env.num_envs=two", "env.num_envs", "integer"),        # a bare word is a string
    ("env.num_envs=true", "env.num_envs", "integer"),       # bool for int
    ("launch.actors=1.5", "launch.actors", "integer"),      # float for int
    ("bus.shared_memory=1", "bus.shared_memory", "true or false"),  # int for bool
    ('bus.shared_memory="yes"', "bus.shared_memory", "true or false"),
    ("ppo.lr=true", "ppo.lr", "number"),                    # bool for float
    ("ppo.lr=fast", "ppo.lr", "number"),
    ("bus.connect=tcp/1.2.3.4:7447", "bus.connect", "list"),  # a list field needs a list
    ("bus.connect=[1, 2]", "bus.connect", "string"),        # of strings
    ('ppo.hidden=["a"]', "ppo.hidden", "integer"),
])
def test_wrong_types_are_refused(override, key, what):
    message = refused(override)
    assert key in message and what in message, message


def test_wrong_type_in_a_toml_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[env]\nnum_envs = "8"\n')
    message = refused(preset=str(path))
    assert "env.num_envs" in message and "integer" in message


def test_value_outside_choices_names_the_allowed_values():
    message = refused("actor.behaviour=fly")
    assert "actor.behaviour" in message and "fly" in message
    assert "ppo" in message and "random" in message
    message = refused("bus.mode=mesh")
    assert "bus.mode" in message and all(m in message for m in ("peer", "client", "router"))


@pytest.mark.parametrize("overrides, key", [
    (["ppo.minibatch_size=5000"], "ppo.minibatch_size"),     # > ppo.batch_steps (400 in debug)
    (["ppo.minibatch_size=0"], "ppo.minibatch_size"),
    (["env.num_envs=0"], "env.num_envs"),
    (["actor.chunk_length=0"], "actor.chunk_length"),
    (["ppo.gamma=1.5"], "ppo.gamma"),
    (["ppo.lr=0"], "ppo.lr"),
    (["ppo.hidden=[]"], "ppo.hidden"),
    (["launch.port=70000"], "launch.port"),
    (["launch.actors=0"], "launch.actors"),
    (["name=has/slash"], "name"),
    (["actor.device=gpu"], "actor.device"),
    (["learner.device=cuda0"], "learner.device"),
    (["env.obs=pixels"], "env.obs"),                         # the debug preset is PPO: it trains on states
    (["env.image_size=4"], "env.image_size"),
    (["mbrl.max_updates_owed=0"], "mbrl.max_updates_owed"),
    (["mbrl.mpc_hold_factor=0.5"], "mbrl.mpc_hold_factor"),
    (["mbrl.mpc_hold_factor=nan"], "mbrl.mpc_hold_factor"),
    (["planner.method=cem", "planner.candidates=2048", "planner.iterations=3"], "planner.iterations"),  # 2048 % 3
    (["planner.method=mppi", "planner.candidates=100", "planner.iterations=8"], "planner.iterations"),
    (["mbrl.reward_scale=nan"], "mbrl.reward_scale"),
    (["mbrl.reward_scale=0"], "mbrl.reward_scale"),
    (["mbrl.replay_weighting=episodes"], "mbrl.replay_weighting"),
    (["mbrl.finish_updates_s=50"], "mbrl.finish_updates_s"),
    (["mbrl.finish_updates_s=nan"], "mbrl.finish_updates_s"),
    (["model.conv_channels=[]"], "model.conv_channels"),
    (["learner.method=latent", "imitate.dataset=x.mcap", "env.obs=pixels", "env.image_size=256",
      "actor.chunk_length=64"], "actor.chunk_length"),                # 12 MiB of frames in one chunk
])
def test_cross_field_checks(overrides, key):
    message = refused(*overrides)
    assert message.startswith(key), message


def test_refinement_rounds_that_divide_the_candidates_are_accepted():
    planner = load("debug", ["planner.method=cem", "planner.candidates=2048", "planner.iterations=4"]).planner
    assert (planner.candidates, planner.iterations) == (2048, 4)
    assert load("debug", ["planner.candidates=2048", "planner.iterations=3"]).planner.iterations == 3  # shooting: 1 round


def test_good_devices_are_accepted():
    for device in ("cpu", "cuda", "cuda:1", "mps"):
        assert load("debug", [f"learner.device={device}"]).learner.device == device


def test_malformed_set_is_refused():
    message = refused("ppo.lr")
    assert "ppo.lr" in message and "key=value" in message


def test_unknown_preset_lists_the_presets():
    with pytest.raises(ConfigError) as info:
        load("no-such-preset")
    message = str(info.value)
    assert "no-such-preset" in message
    for name in preset_names():
        assert name in message


def test_missing_toml_file_is_refused(tmp_path):
    with pytest.raises(ConfigError) as info:
        load(str(tmp_path / "absent.toml"))
    assert "absent.toml" in str(info.value)


def test_invalid_toml_file_is_refused(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("name = \"x\"\n[env\nid = 3\n")
    with pytest.raises(ConfigError) as info:
        load(str(path))
    assert "broken.toml" in str(info.value) and "not valid TOML" in str(info.value)


# ------------------------------------------------------------------------------ --set parsing
def parsed(assignment: str):
    data: dict = {}
    apply_override(data, assignment)
    node = data
    key = assignment.split("=", 1)[0].strip().split(".")
    for part in key[:-1]:
        node = node[part]
    return node[key[-1]]


@pytest.mark.parametrize("assignment, value", [
    ("seed=7", 7),
    ("ppo.lr=1e-4", 1e-4),
    ("ppo.clip=0.1", 0.1),
    ("learner.env_steps=1_000", 1000),
    ("ppo.anneal_lr=false", False),
    ("bus.shared_memory=true", True),
    ('bus.connect=["tcp/1.2.3.4:7447"]', ["tcp/1.2.3.4:7447"]),
    ("ppo.hidden=[32, 32]", [32, 32]),
    ("env.id=HalfCheetah-v5", "HalfCheetah-v5"),      # bare words become strings
    ("run_dir=runs/x y", "runs/x y"),
    ('env.id="Reacher-v5"', "Reacher-v5"),
    ("actor.behaviour = random", "random"),            # spaces around '=' and the value
    ("run_dir=a=b", "a=b"),                            # only the first '=' splits
    ("name=2024", "2024"),                             # a string field keeps the text
    ("run_dir=2024-01-01", "2024-01-01"),
])
def test_set_value_parsing(assignment, value):
    result = parsed(assignment)
    assert result == value and type(result) is type(value)


def test_set_overrides_land_in_the_config():
    config = load("debug", ['bus.connect=["tcp/1.2.3.4:7447"]', "ppo.lr=1e-4", "ppo.norm_obs=false",
                            "env.id=HalfCheetah-v5", "actor.behaviour=random", "launch.actors=3",
                            "launch.max_wall_s=5"])
    assert config.bus.connect == ["tcp/1.2.3.4:7447"]
    assert config.ppo.lr == 1e-4 and config.ppo.norm_obs is False
    assert config.env.id == "HalfCheetah-v5" and config.actor.behaviour == "random"
    assert config.launch.actors == 3
    assert config.launch.max_wall_s == 5.0 and isinstance(config.launch.max_wall_s, float)
    # The preset's other values are untouched.
    assert config.ppo.batch_steps == 400 and config.name == "debug"


def test_later_set_wins():
    assert load("debug", ["seed=1", "seed=2"]).seed == 2


# ------------------------------------------------------------------------------ the CLI
@pytest.mark.parametrize("override, needle", [
    ("env.nope=1", "env.nope"),
    ("actor.behaviour=fly", "fly"),
    ("env.id=NoSuchEnv-v0", "NoSuchEnv-v0"),
])
def test_launch_refuses_a_bad_config_before_anything_starts(override, needle, tmp_path):
    run_dir = tmp_path / "run"
    result = run_zforce("launch", "debug", "--set", override, "--run-dir", str(run_dir), timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert needle in result.stderr and "zforce: bad config:" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    assert not run_dir.exists()  # no folder, so no process was started either
    assert "started" not in result.stdout + result.stderr


def test_launch_refuses_a_run_folder_that_holds_a_run(tmp_path):
    """Without --resume a second run would append its log to the first one's."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "log-000.mcap").write_bytes(b"")
    result = run_zforce("launch", "debug", "--run-dir", str(run_dir), timeout=120)
    assert result.returncode == 1 and "already holds a run (log-000.mcap): pass --resume" in result.stderr
    assert sorted(p.name for p in run_dir.iterdir()) == [".lock", "log-000.mcap"]  # nothing started, nothing written but the lock


def test_behaviour_refusal_lists_allowed_values_on_the_command_line(tmp_path):
    result = run_zforce("launch", "debug", "--set", "actor.behaviour=fly", "--run-dir", str(tmp_path / "r"))
    assert result.returncode == 2
    assert "ppo" in result.stderr and "random" in result.stderr


@pytest.mark.parametrize("role", ["learner", "actor", "record"])
def test_single_roles_refuse_a_bad_config(role, tmp_path):
    result = run_zforce(role, "debug", "--set", "env.nope=1", "--run-dir", str(tmp_path / "r"), timeout=120)
    assert result.returncode == 2 and "env.nope" in result.stderr, result.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("role", ["learner", "actor"])
def test_single_roles_refuse_an_unknown_env(role, tmp_path):
    result = run_zforce(role, "debug", "--set", "env.id=NoSuchEnv-v0", "--run-dir", str(tmp_path / "r"),
                        timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "NoSuchEnv-v0" in result.stderr and "Traceback" not in result.stderr


def test_launch_refuses_an_unknown_preset(tmp_path):
    result = run_zforce("launch", "no-such-preset", "--run-dir", str(tmp_path / "r"))
    assert result.returncode == 2
    assert "no-such-preset" in result.stderr and "debug" in result.stderr
    assert not (tmp_path / "r").exists()


SUBCOMMANDS = ["launch", "learner", "actor", "record", "router", "inspect", "replay"]


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_every_subcommand_has_help(command):
    result = run_zforce(command, "--help", timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"usage: zforce {command}")
    assert "--help" in result.stdout


def test_top_level_help_lists_every_subcommand():
    result = run_zforce("--help", timeout=60)
    assert result.returncode == 0
    for command in SUBCOMMANDS:
        assert command in result.stdout
