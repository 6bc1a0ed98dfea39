"""CarRacing (paper, section 4.4): the zforce/CarRacing-v0 wrapper, the pursuit expert, the
``debug-carracing`` preset end to end with real processes, and ``zforce rollout``'s strip."""

from __future__ import annotations

import matplotlib.image
import msgpack
import numpy as np
import pytest

from zforce.actors.behaviours.pursuit import pursuit_actions
from zforce.common.carracing import ENV_ID, STATE_DIM, downsample
from zforce.common.config import EnvConfig
from zforce.common.envs import EnvError, EnvPool, env_spec, make_env
from zforce.common.imitation import Dataset, NormalisedModel
from zforce.common.model import ModelConfig
from zforce.common.recording import read_log, summarize
from tests.helpers import run_zforce

pytestmark = pytest.mark.timeout(120)


def pixel_pool(seed: int, steps: int = 0) -> EnvPool:
    return EnvPool(EnvConfig(id=ENV_ID, num_envs=1, obs="pixels", image_size=64, max_episode_steps=steps), seed=seed)


def test_frames_are_64x64_uint8_downsampled_and_deterministic_per_seed():
    spec = env_spec(EnvConfig(id=ENV_ID, obs="pixels", image_size=64))
    assert spec.obs_shape == (64, 64, 3) and spec.state_shape == (STATE_DIM,) and spec.max_episode_steps == 1000
    runs = []
    for seed in (3, 3, 4):
        pool = pixel_pool(seed)
        frames = [pool.obs.copy()]
        for _ in range(60):
            obs, *_ = pool.step(pursuit_actions(pool.state_obs))
            frames.append(obs.copy())
        # The recorded frame is CarRacing's own 96x96 state image, area-averaged.
        race = pool.envs[0].unwrapped.race
        np.testing.assert_array_equal(pool.obs[0], downsample(race.state, 64, 64))
        runs.append(np.stack(frames))
        pool.close()
    assert runs[0].dtype == np.uint8 and runs[0].shape == (61, 1, 64, 64, 3)
    np.testing.assert_array_equal(runs[0], runs[1])          # same seed, same frames
    assert not np.array_equal(runs[0][-1], runs[2][-1])      # another seed, another track
    # Area averaging keeps a flat image flat and a frame's mean brightness.
    flat = np.full((96, 96, 3), 77, np.uint8)
    np.testing.assert_array_equal(downsample(flat, 64, 64), np.full((64, 64, 3), 77, np.uint8))
    noise = np.random.default_rng(0).integers(0, 256, (96, 96, 3)).astype(np.uint8)
    assert abs(downsample(noise, 64, 64).mean() - noise.mean()) < 0.5
    np.testing.assert_allclose(downsample(noise, 32, 32)[0, 0], noise[:3, :3].reshape(-1, 3).mean(0), atol=0.5)
    with pytest.raises(EnvError, match="at most 96x96"):  # larger would take a second render
        make_env(EnvConfig(id=ENV_ID, obs="pixels", image_size=128))


def test_pursuit_expert_drives_far_better_than_random():
    returns = {}
    for name in ("pursuit", "random"):
        pool = EnvPool(EnvConfig(id=ENV_ID, num_envs=1, max_episode_steps=300), seed=7)
        rng = np.random.default_rng(0)
        total = 0.0
        for _ in range(300):
            actions = pursuit_actions(pool.state_obs) if name == "pursuit" else \
                rng.uniform(pool.spec.act_low, pool.spec.act_high, (1, 3)).astype(np.float32)
            _, rewards, terminated, truncated, _ = pool.step(actions)
            total += float(rewards[0])
            if terminated[0] or truncated[0]:
                break
        returns[name] = total
        pool.close()
    # 300 steps: pursuit covers about a third of the track (+1000/N per tile, -0.1 per step).
    assert returns["pursuit"] > 200 and returns["random"] < 50, returns


def test_collect_and_pursuit_refuse_what_they_cannot_do(tmp_path):
    from zforce.actors.behaviours.pursuit import pursuit_behaviour

    with pytest.raises(SystemExit, match="drives zforce/CarRacing-v0"):
        pursuit_behaviour(None, env_spec(EnvConfig(id="Reacher-v5")), 0, None)
    out = str(tmp_path / "x.mcap")
    for args, message in ((["--controller", "nope"], "--controller 'nope'"), ([], "not both or neither"),
                          (["--controller", "pursuit", str(tmp_path)], "not both or neither"),
                          (["--controller", "pursuit", "--env", "Reacher-v5"], "not Reacher-v5")):
        env = [] if "--env" in args else ["--env", ENV_ID]
        result = run_zforce("collect", *args, *env, "--episodes", "1", "--out", out)
        assert result.returncode != 0 and message in result.stderr, result.stderr


@pytest.fixture(scope="module")
def debug_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("carracing") / "debug.mcap"
    result = run_zforce("collect", "--controller", "pursuit", "--env", ENV_ID, "--episodes", "4", "--obs", "pixels",
                        "--actors", "2", "--envs-per-actor", "1", "--max-episode-steps", "200", "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def test_debug_carracing_end_to_end(debug_dataset, tmp_path):
    summary = summarize(debug_dataset)
    assert not summary["truncated"] and all(not a["missing_seq"] for a in summary["actors"].values())
    data = Dataset.from_log([debug_dataset])
    assert len(data.episodes) == 4 and data.env_id == ENV_ID
    assert data.episodes[0].obs.shape == (201, 64, 64, 3) and data.episodes[0].obs.dtype == np.uint8
    episodes = [msgpack.unpackb(m.payload) for m in read_log(debug_dataset, topics=["zforce/*/episodes/*"])]
    assert {e["behaviour"] for e in episodes} == {"pursuit"} and min(e["episode_return"] for e in episodes) > 100

    run_dir = tmp_path / "run"
    result = run_zforce("launch", "debug-carracing", "--run-dir", str(run_dir), "--set",
                        f"imitate.dataset={debug_dataset}", timeout=150)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "the learner finished its training budget (8 iterations)" in result.stdout
    run = summarize(run_dir)
    assert not run["truncated"] and run["actors"]
    assert all(a["missing_seq"] == [] and a["duplicate_seq"] == [] for a in run["actors"].values())
    weights = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/weights/model"])]
    assert weights[-1]["config"]["iteration"] == 8 and weights[-1]["config"]["model"]["image_size"] == 64
    played = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/episodes/*"])]
    assert played and {e["behaviour"] for e in played} == {"imitate"}

    # zforce rollout on the run's latent model, and on a recurrent decoder of the same sizes.
    from zforce.learner.imitation import save_training

    import torch

    config = ModelConfig(obs_dim=3 * 64 * 64, act_dim=3, kind="recurrent-decoder", obs="pixels", image_size=64,
                         embed=16, hidden=16, latent=4, mlp=16, conv_channels=[4, 8, 8, 8])
    decoder = NormalisedModel(config)
    decoder.set_statistics(data.statistics())
    save_training(tmp_path / "decoder", 1, 0, decoder, torch.optim.Adam(decoder.parameters()),
                  np.random.default_rng(0), torch.Generator(), {})
    for checkpoint, kind in ((run_dir / "checkpoints", "latent"), (tmp_path / "decoder", "recurrent-decoder")):
        out = tmp_path / f"strip-{kind}.png"
        result = run_zforce("rollout", str(checkpoint), "--data", str(debug_dataset), "--steps", "15",
                            "--start", "60", "--out", str(out))
        assert result.returncode == 0, result.stdout + result.stderr
        assert f"{kind} model, 15 open-loop steps" in result.stdout
        image = matplotlib.image.imread(out)
        assert image.shape[:2] == (2 * 66 - 2, 15 * 66 - 2)   # 2 rows x 15 frames of 64 + 2-pixel gaps
        # The top row is the recorded frames o_61..o_75.
        real = np.concatenate([np.pad(f, ((0, 0), (0, 2), (0, 0)), constant_values=255)
                               for f in data.episodes[0].obs[61:76]], 1)[:, :-2]
        np.testing.assert_array_equal(np.rint(image[:64, :, :3] * 255).astype(np.uint8), real)
    refused = run_zforce("rollout", str(run_dir / "checkpoints"), "--data", str(debug_dataset), "--start", "195",
                         "--out", str(tmp_path / "x.png"))
    assert refused.returncode != 0 and "--start 195" in refused.stderr + refused.stdout


def test_trajectory_nll_sums_whole_trajectories_whichever_the_chunking():
    """The benchmark's NLL: per trajectory, summed over steps and pixels; for the recurrent
    decoder the chunked read with the state carried is the unchunked one, and the Gaussian's
    constant is in it (a frame of 16 x 16 x 3 values costs at least 768 x ½ log 2π)."""
    from zforce.common.imitation import Episode
    from zforce.learner.evaluation import trajectory_nll

    rng = np.random.default_rng(0)
    episodes = [Episode(obs=rng.integers(0, 256, (41, 16, 16, 3)).astype(np.uint8),
                        actions=rng.uniform(-1, 1, (40, 3)).astype(np.float32), rewards=np.zeros(40, np.float32))
                for _ in range(3)]
    data = Dataset(episodes, ENV_ID)
    for kind in ("recurrent-decoder", "latent"):
        config = ModelConfig(obs_dim=768, act_dim=3, kind=kind, obs="pixels", image_size=16,
                             embed=8, hidden=8, latent=2, mlp=8, conv_channels=[4, 4])
        model = NormalisedModel(config)
        model.set_statistics(data.statistics())
        whole = trajectory_nll(model, data, chunk_length=40)
        chunked = trajectory_nll(model, data, chunk_length=10, batch=2)
        assert whole["nll"].shape == (3,)
        np.testing.assert_allclose(whole["nll"], whole["obs"] + whole["act"] + whole["kl"])
        assert (whole["obs"] > 40 * 768 * 0.5 * np.log(2 * np.pi)).all()
        if kind == "recurrent-decoder":
            assert (whole["kl"] == 0).all()
            np.testing.assert_allclose(chunked["nll"], whole["nll"], rtol=1e-5)
        else:
            assert (whole["kl"] > 0).all()
