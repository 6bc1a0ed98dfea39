"""Imitation learning end to end: collect a dataset, train each method on the learner,
evaluation actors play the published weights and their returns come over the bus into the log."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import torch

from common.envs import EnvConfig, env_spec
from common.imitation import Dataset, ImitationModel
from common.model import ModelConfig
from common.policy import GaussianPolicy
from common.recording import read_log
from common.weights import save_checkpoint
from tests.helpers import run_zforce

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
        "--set", "imitate.test_every=30", "--set", "imitate.batch_size=4", "--set", "imitate.hidden=32",
        "--set", "imitate.embed=32", "--set", "imitate.mlp=32", "--set", "imitate.latent=8",
        "--set", "env.num_envs=2", "--set", "launch.max_wall_s=240")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "the learner finished its training budget" in result.stdout
    weights = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/weights/model"])]
    assert [w["version"] for w in weights] == list(range(len(weights))) and weights[-1]["version"] == 6
    assert weights[-1]["config"]["iteration"] == 60 and weights[-1]["config"]["kind"] == "imitation"
    episodes = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/episodes/*"])]
    assert episodes and {e["behaviour"] for e in episodes} == {"imitate"}
    assert max(e["policy_version"] for e in episodes) >= 1  # evaluation followed the learner
    stats = [msgpack.unpackb(m.payload)["metrics"] for m in read_log(run_dir, topics=["zforce/*/stats/learner/*"])]
    final = stats[-1]
    assert final["learner/done"] is True and np.isfinite(final["test/neg_elbo_per_step"])
    if method != "recurrent-policy":  # the open-loop prediction test ran on the held-out episodes
        assert np.isfinite(final["test/pred_mse_h1"]) and np.isfinite(final["test/pred_mse_h10"])
        assert "test/pred_mse_h50" not in final  # 50-step Reacher episodes: no 50-step horizon after the prefix
    if method == "latent":
        assert final["loss/kl"] > 0 and final["schedule/kl_weight"] == pytest.approx(0.2 + 0.0005 * 59)
    # The checkpoint names its model config and loads with no extra flags.
    from common.weights import load_checkpoint

    meta, states = load_checkpoint(run_dir / "checkpoints", "model")
    model = ImitationModel.from_config(meta["model_config"])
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


def test_evaluation_policy_switches_weights_only_at_episode_starts():
    from actors.imitation import ImitationBehaviour
    from common.weights import to_message

    config = ModelConfig(obs_dim=3, act_dim=2, embed=8, hidden=8, latent=2, mlp=8, kind="latent")
    torch.manual_seed(0)
    first, second = ImitationModel(config), ImitationModel(config)
    behaviour = ImitationBehaviour(to_message("model", 0, first, first.model_config), "cpu", seed=0)
    obs = np.zeros((2, 3), np.float32)
    actions, _ = behaviour.act(obs)
    assert actions.shape == (2, 2)
    behaviour.observe(obs, np.array([False, False]))  # mid-episode in both envs
    assert behaviour.adopt(to_message("model", 1, second, second.model_config)) is False
    assert behaviour.version == 0 and behaviour.pending is not None
    behaviour.act(obs)
    behaviour.observe(obs, np.array([True, False]))  # only one env restarted: still held
    assert behaviour.apply_pending() is False and behaviour.version == 0
    behaviour.act(obs)
    behaviour.observe(obs, np.array([True, True]))  # both at an episode start: loaded
    assert behaviour.apply_pending() is True and behaviour.version == 1 and behaviour.pending is None


# ------------------------------------------------------------------------------ pixels
PIXEL_SETTINGS = ["--set", "env.obs=pixels", "--set", "env.image_size=16", "--set", "imitate.conv_channels=[4, 8]",
                  "--set", "imitate.iterations=20", "--set", "imitate.publish_every=10", "--set", "imitate.test_every=20",
                  "--set", "imitate.batch_size=2", "--set", "imitate.hidden=16", "--set", "imitate.embed=16",
                  "--set", "imitate.mlp=16", "--set", "imitate.latent=4", "--set", "env.num_envs=2",
                  "--set", "launch.max_wall_s=240"]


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
                        "--set", f"imitate.dataset={pixel_dataset}", "--set", "imitate.conv_channels=[4, 8, 16]")
    assert result.returncode != 0 and "do not fit a 16x16 frame" in result.stderr
