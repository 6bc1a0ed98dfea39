"""``zforce collect``: expert episodes from parallel actors into one MCAP dataset."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import torch

from zforce.common.envs import EnvConfig, env_spec, make_env
from zforce.common.policy import GaussianPolicy
from zforce.common.recording import read_log, summarize
from zforce.common.weights import save_checkpoint
from tests.helpers import run_zforce

pytestmark = pytest.mark.timeout(180)


def test_collect_records_expert_episodes_with_restorable_states(tmp_path):
    spec = env_spec(EnvConfig(id="Reacher-v5"))
    torch.manual_seed(0)
    policy = GaussianPolicy(spec.obs_shape[0], spec.act_shape[0], [16])
    save_checkpoint(tmp_path / "expert", "policy", 42, {"policy": policy.state_dict()},
                    {"model_config": policy.model_config})
    out = tmp_path / "data" / "reacher.mcap"
    result = run_zforce("collect", str(tmp_path / "expert"), "--env", "Reacher-v5", "--episodes", "6",
                        "--out", str(out), "--actors", "2", "--envs-per-actor", "2")
    assert result.returncode == 0, result.stdout + result.stderr
    assert out.exists() and "finished episodes" in result.stdout

    summary = summarize(out)
    assert summary["actors"] and all(info["missing_seq"] == [] for info in summary["actors"].values())
    episodes = [msgpack.unpackb(m.payload) for m in read_log(out, topics=["zforce/*/episodes/*"])]
    assert len(episodes) >= 6
    assert {e["behaviour"] for e in episodes} == {"expert"} and {e["policy_version"] for e in episodes} == {42}

    chunks = [msgpack.unpackb(m.payload) for m in read_log(out, topics=["zforce/*/traj/*"])]
    env = make_env(EnvConfig(id="Reacher-v5"))
    env.reset(seed=0)
    for body in chunks:
        steps = body["rewards"]["shape"][0]
        assert body["qpos"]["shape"][0] == steps + 1 and body["qvel"]["shape"][0] == steps + 1
        obs = np.frombuffer(body["obs"]["data"], "<f4").reshape(body["obs"]["shape"])
        qpos = np.frombuffer(body["qpos"]["data"], "<f8").reshape(body["qpos"]["shape"])
        qvel = np.frombuffer(body["qvel"]["data"], "<f8").reshape(body["qvel"]["shape"])
        for t in (0, steps // 2, steps):  # any visited state restores to its observation
            env.unwrapped.set_state(qpos[t], qvel[t])
            np.testing.assert_allclose(env.unwrapped._get_obs(), obs[t], rtol=1e-5, atol=1e-5)
    env.close()


def test_collect_refuses_a_missing_expert(tmp_path):
    result = run_zforce("collect", str(tmp_path / "nope"), "--env", "Reacher-v5", "--episodes", "1",
                        "--out", str(tmp_path / "x.mcap"))
    assert result.returncode != 0 and "does not exist" in result.stderr + result.stdout


def test_pixel_pool_renders_frames_and_keeps_states_for_acting():
    """obs = pixels: ``obs`` is frames, ``state_obs`` the state vectors; at an episode end the
    final frame shows the last state and ``obs`` the reset one."""
    from zforce.common.envs import EnvPool

    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=2, obs="pixels", image_size=16, max_episode_steps=3), seed=0,
                   record_state=True)
    assert pool.spec.obs_shape == (16, 16, 3) and pool.spec.state_shape == (10,)
    assert pool.obs.shape == (2, 16, 16, 3) and pool.obs.dtype == np.uint8 and pool.state_obs.shape == (2, 10)
    frames, states = [pool.obs.copy()], [pool.state_obs.copy()]
    for step in range(3):
        obs, _, terminated, truncated, final = pool.step(np.ones((2, 2), np.float32))
        frames.append(final.copy())
        states.append(pool.state_obs.copy())
    assert truncated.all()
    assert not np.array_equal(frames[0], frames[3])  # the arm moved
    assert not np.array_equal(obs, final)            # reset frame vs final frame
    # Rendering the restored final state gives the final frame again.
    env = make_env(EnvConfig(id="Reacher-v5", num_envs=1, obs="pixels", image_size=16))
    env.reset(seed=0)
    qpos, qvel = pool.final_sim_states[0]
    env.unwrapped.set_state(qpos, qvel)
    np.testing.assert_array_equal(env.render(), final[0])
    env.close()
    pool.close()
