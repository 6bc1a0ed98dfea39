"""Imitation learning end to end: collect a dataset, train each method on the learner,
evaluation actors play the published weights and their returns come over the bus into the log."""

from __future__ import annotations

import copy
import json
import os
import signal

import msgpack
import numpy as np
import pytest
import torch

from zforce.common.config import ElboConfig
from zforce.common.envs import EnvConfig, env_spec
from zforce.common.imitation import Dataset, Episode, NormalisedModel
from zforce.common.model import ModelConfig
from zforce.common.policy import GaussianPolicy
from zforce.common.recording import read_log
from zforce.common.weights import bytes_to_state, last_published, load_checkpoint, save_checkpoint
from zforce.learner.elbo import train_on_sequences
from zforce.learner.imitation import resume_training, save_training, split_digest
from tests.helpers import kill_group, pid_of, run_zforce, start_zforce, wait_for

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("imitation")
    spec = env_spec(EnvConfig(id="Reacher-v5"))
    torch.manual_seed(0)
    policy = GaussianPolicy(spec.obs_shape[0], spec.act_shape[0], [16])
    save_checkpoint(root / "expert", "policy", 3, {"policy": policy.state_dict()}, {"model_config": policy.model_config})
    out = root / "reacher.mcap"
    result = run_zforce("collect", str(root / "expert"), "--env", "Reacher-v5", "--episodes", "16",
                        "--out", str(out), "--actors", "2", "--envs-per-actor", "4")
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def test_dataset_rejoins_episodes_from_chunks(dataset):
    data = Dataset.from_log(dataset)
    assert len(data.episodes) >= 16 and data.env_id == "Reacher-v5"
    for episode in data.episodes:
        assert episode.obs.shape == (51, 10) and episode.actions.shape == (50, 2)
    train, test = data.split(0.25, seed=0)
    assert len(test.episodes) == round(len(data.episodes) * 0.25)
    obs, actions, mask = train.batch(4, np.random.default_rng(0))
    assert obs.shape == (4, 51, 10) and mask.sum() == 200


@pytest.mark.parametrize("method", ["latent", "recurrent-policy", "recurrent-decoder"])
def test_imitation_run_trains_and_evaluates_over_the_bus(dataset, tmp_path, method):
    run_dir = tmp_path / "run"
    result = run_zforce(
        "launch", "reacher-imitate", "--run-dir", str(run_dir), "--set", f"learner.method={method}",
        "--set", f"imitate.dataset={dataset}", "--set", "imitate.iterations=60", "--set", "imitate.publish_every=10",
        "--set", "imitate.test_every=30", "--set", "imitate.batch_size=4", "--set", "model.hidden=32",
        "--set", "model.embed=32", "--set", "model.mlp=32", "--set", "model.latent=8",
        "--set", "env.num_envs=2", "--set", "imitate.final_episodes=25", "--set", "launch.max_wall_s=240")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "the learner finished its training budget" in result.stdout
    weights = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/weights/model"])]
    assert [w["version"] for w in weights] == list(range(len(weights))) and weights[-1]["version"] == 6
    assert weights[-1]["config"]["iteration"] == 60 and weights[-1]["config"]["kind"] == "imitation"
    episodes = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/episodes/*"])]
    assert episodes and {e["behaviour"] for e in episodes} == {"imitate"}
    assert max(e["policy_version"] for e in episodes) >= 1  # evaluation followed the learner
    # Earlier versions: paced, at most steps_per_version = 500 steps (10 episodes) each, fewer when
    # the next version came mid-round; the final weights are played on until final_episodes of
    # them came back.
    per_version = np.bincount([e["policy_version"] for e in episodes], minlength=7)
    assert weights[-1]["config"]["final"] and not weights[-2]["config"]["final"]
    assert max(per_version[:6]) <= 10 and per_version[6] >= 25, per_version  # > one paced round
    stats = [msgpack.unpackb(m.payload)["metrics"] for m in read_log(run_dir, topics=["zforce/*/stats/learner/*"])]
    final = stats[-1]
    assert final["learner/done"] is True and np.isfinite(final["test/neg_elbo_per_step"])
    if method != "recurrent-policy":  # the open-loop prediction test ran on the held-out episodes
        assert np.isfinite(final["test/pred_mse_h1"]) and np.isfinite(final["test/pred_mse_h10"])
        assert "test/pred_mse_h50" not in final  # 50-step Reacher episodes: no 50-step horizon after the prefix
    if method == "latent":
        assert final["loss/kl"] > 0 and final["schedule/kl_weight"] == pytest.approx(0.2 + 0.0005 * 59)
    # The checkpoint names its model config and loads with no extra flags.
    from zforce.common.weights import load_checkpoint

    meta, states = load_checkpoint(run_dir / "checkpoints", "model")
    model = NormalisedModel.from_config(meta["model_config"])
    model.load_state_dict(states["model"])
    assert model.model.config.kind == method and meta["iteration"] == 60

    plotted = run_zforce("plot", str(run_dir), "--out", str(tmp_path / "curves.png"))
    assert plotted.returncode == 0, plotted.stderr
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    traced = run_zforce("trace", str(run_dir / "checkpoints"), str(dataset), "--episode", "1",
                        "--out", str(tmp_path / "trace.png"))
    if method == "latent":
        assert traced.returncode == 0, traced.stderr
        assert "50 steps" in traced.stdout and (tmp_path / "trace.png").stat().st_size > 1000
    else:  # only the latent model has an auxiliary cost: refused with a reason
        assert traced.returncode != 0 and "only the latent model" in traced.stderr


# ------------------------------------------------------------------------------ pixels
PIXEL_SETTINGS = ["--set", "env.obs=pixels", "--set", "env.image_size=16", "--set", "model.conv_channels=[4, 8]",
                  "--set", "imitate.iterations=20", "--set", "imitate.publish_every=10", "--set", "imitate.test_every=20",
                  "--set", "imitate.batch_size=2", "--set", "model.hidden=16", "--set", "model.embed=16",
                  "--set", "model.mlp=16", "--set", "model.latent=4", "--set", "env.num_envs=2",
                  "--set", "imitate.final_episodes=2", "--set", "launch.max_wall_s=240"]


@pytest.fixture(scope="module")
def pixel_dataset(tmp_path_factory):
    """Expert episodes recorded as 16x16 frames while the expert acts on the state."""
    root = tmp_path_factory.mktemp("pixels")
    out = root / "reacher-pixels.mcap"
    result = run_zforce("collect", "experts/reacher-v5", "--env", "Reacher-v5", "--episodes", "6", "--out", str(out),
                        "--actors", "1", "--envs-per-actor", "3", "--obs", "pixels", "--image-size", "16")
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def test_pixel_dataset_holds_frames_of_expert_episodes(pixel_dataset):
    data = Dataset.from_log(pixel_dataset)
    assert len(data.episodes) >= 6 and data.pixels
    for episode in data.episodes:
        assert episode.obs.shape == (51, 16, 16, 3) and episode.obs.dtype == np.uint8
        assert episode.actions.shape == (50, 2)
        assert episode.obs.std(0).max() > 10  # the arm moves: frames differ over the episode
    # The expert acted on the state, so its return is its usual one (about -4.5), not a random policy's (-43).
    returns = [msgpack.unpackb(m.payload)["episode_return"] for m in read_log(pixel_dataset, topics=["zforce/*/episodes/*"])]
    assert np.mean(returns) > -10
    assert data.model_obs() == {"obs": "pixels", "image_size": 16, "obs_dim": 768}
    obs, _, _ = data.batch(2, np.random.default_rng(0))
    assert obs.dtype == torch.uint8 and obs.shape == (2, 51, 16, 16, 3)


def test_pixel_imitation_run_trains_and_evaluates_on_frames(pixel_dataset, tmp_path):
    run_dir = tmp_path / "run"
    result = run_zforce("launch", "reacher-imitate", "--run-dir", str(run_dir), "--set", "learner.method=latent",
                        "--set", f"imitate.dataset={pixel_dataset}", *PIXEL_SETTINGS)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "the learner finished its training budget" in result.stdout
    weights = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/weights/model"])]
    assert weights[-1]["version"] == 2 and weights[-1]["config"]["model"]["obs"] == "pixels"
    episodes = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/episodes/*"])]
    assert episodes and max(e["policy_version"] for e in episodes) == 2  # the evaluation actor played on frames
    final = [msgpack.unpackb(m.payload)["metrics"] for m in read_log(run_dir, topics=["zforce/*/stats/learner/*"])][-1]
    assert final["learner/done"] is True
    for key in ("test/neg_elbo_per_step", "test/obs_nll", "test/pred_mse_h1", "test/pred_mse_h10"):
        assert np.isfinite(final[key]), key


def test_pixel_dataset_with_a_state_run_config_is_refused(pixel_dataset, tmp_path):
    result = run_zforce("learner", "reacher-imitate", "--run-dir", str(tmp_path / "run"),
                        "--set", f"imitate.dataset={pixel_dataset}")
    assert result.returncode != 0
    assert "holds 16x16 frames, but the run's env.obs / env.image_size give state vectors" in result.stderr
    result = run_zforce("learner", "reacher-imitate", "--run-dir", str(tmp_path / "run"), *PIXEL_SETTINGS,
                        "--set", f"imitate.dataset={pixel_dataset}", "--set", "model.conv_channels=[4, 8, 16]")
    assert result.returncode != 0 and "do not fit a 16x16 frame" in result.stderr


# ------------------------------------------------------------------------------------- resume
def _learner_parts(method: str, seed: int, hidden: int = 16):
    """Model, Adam and both random streams, made as run_imitation_learner makes them."""
    torch.manual_seed(seed)
    model = NormalisedModel(ModelConfig(obs_dim=3, act_dim=2, embed=8, hidden=hidden, latent=4, mlp=8, kind=method))
    return (model, torch.optim.Adam(model.parameters(), lr=1e-3, fused=True), np.random.default_rng(0),
            torch.Generator().manual_seed(0))


def _train(parts, data: Dataset, iteration: int, until: int, elbo: ElboConfig) -> int:
    model, optimizer, rng, generator = parts
    while iteration < until:
        obs, actions, mask = data.batch(3, rng)
        iteration, _ = train_on_sequences(model, optimizer, obs, actions, elbo, iteration, mask, generator)
    return iteration


def _snapshot(parts) -> dict:
    model, optimizer, rng, generator = parts
    return {"model": copy.deepcopy(model.state_dict()), "optimizer": copy.deepcopy(optimizer.state_dict()),
            "numpy": copy.deepcopy(rng.bit_generator.state), "torch": generator.get_state()}


def _assert_same(a: dict, b: dict) -> None:
    assert a["model"].keys() == b["model"].keys()
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()
    for index, entries in a["optimizer"]["state"].items():
        assert entries.keys() == b["optimizer"]["state"][index].keys()
        assert all(torch.equal(value, b["optimizer"]["state"][index][name]) for name, value in entries.items())
    as_json = lambda groups: json.loads(json.dumps(groups))  # noqa: E731 (betas: a tuple, a list once loaded)
    assert as_json(a["optimizer"]["param_groups"]) == as_json(b["optimizer"]["param_groups"])
    assert a["numpy"] == b["numpy"] and torch.equal(a["torch"], b["torch"])


@pytest.mark.parametrize("method", ["latent", "recurrent-policy", "recurrent-decoder"])
def test_resume_restores_model_optimizer_random_streams_iteration_and_version(tmp_path, method):
    data_rng = np.random.default_rng(1)
    episodes = [Episode(obs=data_rng.normal(size=(steps + 1, 3)).astype(np.float32),
                        actions=data_rng.normal(size=(steps, 2)).astype(np.float32), rewards=np.zeros(steps, np.float32))
                for steps in (12, 12, 10, 12, 12, 9, 12, 12)]
    train, test = Dataset(episodes, "Toy-v0").split(0.25, seed=0)
    split = split_digest(train, test)
    elbo = ElboConfig(chunk_length=5)  # 12-step episodes: 3 chunks, the forward state carried
    first = _learner_parts(method, seed=0)
    first[0].set_statistics(train.statistics())
    iteration = _train(first, train, 0, 6, elbo)
    save_training(tmp_path, 4, iteration, *first, {"split": split})
    at_checkpoint = _snapshot(first)
    _train(first, train, iteration, 12, elbo)  # the uninterrupted run goes on

    second = _learner_parts(method, seed=1)  # other initial weights, fresh Adam, fresh streams
    second[0].set_statistics(train.statistics())
    meta = resume_training(tmp_path, *second, split=split)
    assert (meta["iteration"], meta["version"]) == (iteration, 4)
    _assert_same(_snapshot(second), at_checkpoint)
    # From there it draws the same batches and samples: it ends where the uninterrupted run did.
    _train(second, train, iteration, 12, elbo)
    _assert_same(_snapshot(second), _snapshot(first))

    other_size = _learner_parts(method, seed=0, hidden=32)
    with pytest.raises(SystemExit, match="hidden=16.*hidden=32"):
        resume_training(tmp_path, *other_size, split=split)
    other_method = _learner_parts("latent" if method != "latent" else "recurrent-policy", seed=0)
    with pytest.raises(SystemExit, match="kind="):
        resume_training(tmp_path, *other_method, split=split)
    with pytest.raises(SystemExit, match="another train/test split"):
        resume_training(tmp_path, *_learner_parts(method, seed=0), split=split_digest(*train.split(0.25, seed=1)))
    with pytest.raises(SystemExit, match="--resume: no checkpoint"):
        resume_training(tmp_path / "elsewhere", *_learner_parts(method, seed=0), split=split)


def test_imitation_resume_without_a_checkpoint_is_refused(dataset, tmp_path):
    result = run_zforce("learner", "reacher-imitate", "--run-dir", str(tmp_path / "run"), "--resume",
                        "--set", f"imitate.dataset={dataset}")
    assert result.returncode == 1
    assert "--resume: no checkpoint in" in result.stderr


def test_a_refused_launch_resume_shows_the_learners_reason_on_the_terminal(dataset, tmp_path):
    result = run_zforce("launch", "reacher-imitate", "--run-dir", str(tmp_path / "run"), "--resume",
                        "--set", f"imitate.dataset={dataset}", timeout=120)
    assert result.returncode == 1
    assert "learner exited with 1 during start-up" in result.stderr
    assert "| --resume: no checkpoint in" in result.stderr  # the tail of logs/learner.log


def _latest_checkpoint(checkpoints) -> dict | None:
    pointer = checkpoints / "latest-model.json"
    if not pointer.exists():
        return None
    return json.loads((checkpoints / json.loads(pointer.read_text())["checkpoint"]).read_text())


def _weights(path) -> list[dict]:
    return [msgpack.unpackb(m.payload) for m in read_log(path, topics=["zforce/*/weights/model"])]


def test_imitation_learner_killed_and_resumed_finishes_with_versions_rising(dataset, tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    checkpoints = run_dir / "checkpoints"
    settings = ["--run-dir", str(run_dir), "--set", f"imitate.dataset={dataset}", "--set", "imitate.publish_every=2",
                "--set", "imitate.test_every=10", "--set", "imitate.batch_size=4", "--set", "model.hidden=32",
                "--set", "model.embed=32", "--set", "model.mlp=32", "--set", "model.latent=8",
                "--set", "env.num_envs=2", "--set", "launch.max_wall_s=200"]
    # A budget it will not reach: the learner is killed once it published past a checkpoint.
    launcher = start_zforce("launch", "reacher-imitate", *settings, "--set", "imitate.iterations=1000000",
                            "--set", "launch.max_restarts=0", log_path=log_path)
    try:
        pid = wait_for(lambda: pid_of(log_path.read_text(), "learner"), 60, "the learner to start")
        wait_for(lambda: (saved := _latest_checkpoint(checkpoints)) is not None
                 and last_published(checkpoints, "model") > saved["version"], 120,
                 "weights published after a checkpoint")
        os.kill(pid, signal.SIGKILL)
        assert launcher.wait(120) == 1  # no restart allowed: the run stops when its learner dies
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert "the learner died (exit -9) and its restarts are exhausted" in log_path.read_text()
    saved = _latest_checkpoint(checkpoints)
    _, saved_states = load_checkpoint(checkpoints, "model")
    published_before = last_published(checkpoints, "model")
    assert max(w["version"] for w in _weights(run_dir / "log-000.mcap")) <= published_before

    budget = saved["iteration"] + 10
    result = run_zforce("launch", "reacher-imitate", *settings, "--resume", "--set", f"imitate.iterations={budget}",
                        timeout=240)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "the learner finished its training budget" in result.stdout
    resumed = _weights(run_dir / "log-001.mcap")
    # It published the checkpoint's weights first, as a version above any the killed learner used.
    assert resumed[0]["version"] == published_before + 1 and resumed[0]["config"]["iteration"] == saved["iteration"]
    first_weights = bytes_to_state(resumed[0]["data"])
    # (the stream carries the acting state: the checkpoint's model less its training-only tensors)
    assert set(first_weights) < set(saved_states["model"])
    assert all(torch.equal(first_weights[k], saved_states["model"][k]) for k in first_weights)
    assert resumed[-1]["config"]["iteration"] == budget
    # Restored random streams: an iteration published before the kill and again after it has the same weights.
    before = {w["config"]["iteration"]: w["sha256"] for w in _weights(run_dir / "log-000.mcap")}
    assert before.get(saved["iteration"]) == resumed[0]["sha256"]
    assert all(before.get(w["config"]["iteration"], w["sha256"]) == w["sha256"] for w in resumed)
    stats = [msgpack.unpackb(m.payload)["metrics"] for m in read_log(run_dir / "log-001.mcap",
                                                                     topics=["zforce/*/stats/learner/*"])]
    assert stats[-1]["learner/done"] is True and stats[-1]["learner/iteration"] == budget
    assert stats[-1]["learner/resumed_from"] == saved["version"]
    assert _latest_checkpoint(checkpoints)["iteration"] == budget

    # Already at its budget: it publishes once more (a new version) and finishes as usual.
    again = run_zforce("launch", "reacher-imitate", *settings, "--resume", "--set", f"imitate.iterations={budget}",
                       timeout=240)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "the learner finished its training budget" in again.stdout
    last = _weights(run_dir / "log-002.mcap")
    assert [w["config"]["iteration"] for w in last] == [budget] and last[0]["version"] == resumed[-1]["version"] + 1
    # Over the three launches no version was published twice: they rise strictly.
    versions = [w["version"] for w in _weights(run_dir)]
    assert versions == sorted(set(versions)) and len(versions) > 1

    refused = run_zforce("learner", str(run_dir / "config.toml"), "--run-dir", str(run_dir), "--resume",
                         "--set", "learner.method=recurrent-policy")
    assert refused.returncode == 1
    assert "kind='latent'" in refused.stderr and "kind='recurrent-policy'" in refused.stderr


def test_a_checkpoint_from_before_the_reward_head_passes_the_config_check():
    """Checkpoints written before ``model.reward_head`` existed lack the key: it takes its
    default (False) instead of refusing the resume as another model."""
    import numpy as np
    import torch

    from zforce.common.imitation import NormalisedModel
    from zforce.common.model import ModelConfig
    from zforce.learner.imitation import restore_training

    model = NormalisedModel(ModelConfig(obs_dim=3, act_dim=2, embed=8, hidden=8, latent=4, mlp=8))
    old = {k: v for k, v in model.model_config["model"].items() if k != "reward_head"}
    meta = {"file": "model-v000001.safetensors", "model_config": {"kind": "imitation", "model": old}}
    optimizer = torch.optim.Adam(model.parameters())
    with pytest.raises(SystemExit, match="holds no optimizer"):  # past the model check
        restore_training(meta, {}, model, optimizer, np.random.default_rng(0), torch.Generator(), "x")
    meta["model_config"]["model"] = dict(old, hidden=16)
    with pytest.raises(SystemExit, match="hidden=16"):
        restore_training(meta, {}, model, optimizer, np.random.default_rng(0), torch.Generator(), "x")
