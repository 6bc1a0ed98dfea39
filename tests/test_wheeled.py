"""The wheeled sparse-reward task: goal logic, environment layout, goals per seed, a scripted
controller's reward, exact restores of recorded states, and the EnvPool / pixels paths."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import zforce.common.envs  # noqa: F401  registers zforce/WheeledGoals-v0
from zforce.common import wheeled
from zforce.common.config import EnvConfig
from zforce.common.envs import EnvPool, make_env, render
from zforce.common.wheeled import ENV_ID, REACH, goal_step, make_goals


def make(**kwargs) -> gym.Env:
    return gym.make(ENV_ID, **kwargs)


def drive(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Differential drive toward ``goal``: the heading error sets the wheel speed difference,
    forward speed falls off as the car faces away."""
    x, y, _, sin, cos = obs[:5]
    error = np.arctan2(goal[1] - y, goal[0] - x) - np.arctan2(sin, cos)
    error = (error + np.pi) % (2 * np.pi) - np.pi
    forward = 20.0 * max(np.cos(error), 0.0) ** 2
    turn = float(np.clip(12.0 * error, -12.0, 12.0))
    return np.clip([forward - turn, forward + turn], -20.0, 20.0)


# ------------------------------------------------------------------------------ goal logic
def test_goal_step_agrees_on_numpy_and_torch():
    rng = np.random.default_rng(0)
    goals = make_goals(0, 10)
    xy = rng.uniform(-2, 2, size=(4096, 2))
    xy[::3] = goals[rng.integers(0, 10, size=len(xy[::3]))] + rng.uniform(-0.5, 0.5, size=(len(xy[::3]), 2))
    index = rng.integers(0, 11, size=4096)
    reward_np, next_np = goal_step(xy, index, goals)
    reward_t, next_t = goal_step(torch.as_tensor(xy), torch.as_tensor(index), torch.as_tensor(goals))
    np.testing.assert_array_equal(reward_np, reward_t.numpy())
    np.testing.assert_array_equal(next_np, next_t.numpy())
    assert reward_np.sum() > 0 and (next_np != index).sum() > reward_np.sum()  # both cases occur


def test_every_third_goal_is_rewarded_once_and_nothing_after_the_last():
    goals = make_goals(3, 10)
    index, rewards = 0, []
    for goal in goals:
        outside = goal + np.array([REACH + 0.05, 0.0])
        reward, same = goal_step(outside, index, goals)
        assert (reward, same) == (0.0, index)                  # not reached from outside REACH
        reward, index_after = goal_step(goal + np.array([REACH - 0.05, 0.0]), index, goals)
        assert index_after == index + 1
        rewards.append(reward)
        again, index_again = goal_step(goal, index_after, goals)  # staying there: the next goal is elsewhere
        assert again == 0.0 and index_again == index_after
        index = int(index_after)
    assert rewards == [0, 0, 1, 0, 0, 1, 0, 0, 1, 0]
    for goal in goals:                                           # every goal reached: nothing more
        assert goal_step(goal, index, goals) == (0.0, index)


# ------------------------------------------------------------------------------ the environment
def test_spaces_and_observation_layout():
    env = make(goal_in_obs=True)
    plain = make()
    try:
        unwrapped = env.unwrapped
        assert env.spec.max_episode_steps == 950
        assert plain.observation_space.shape == (9,)
        assert env.observation_space.shape == (9 + 11,)
        assert isinstance(env.action_space, gym.spaces.Box)
        np.testing.assert_array_equal(env.action_space.low, [-20, -20])
        np.testing.assert_array_equal(env.action_space.high, [20, 20])
        assert unwrapped.model.opt.timestep == pytest.approx(0.01) and unwrapped.frame_skip == 3
        model = unwrapped.model
        assert (model.geom_friction[:, 0] == pytest.approx(0.4))
        assert [model.actuator(i).name for i in range(model.nu)] == ["left_wheel", "right_wheel"]
        wheel = model.geom("left_wheel")
        assert wheel.type[0] == mujoco.mjtGeom.mjGEOM_CYLINDER and wheel.size[0] == pytest.approx(0.1)
        walls = [model.geom(f"wall_{side}") for side in ("east", "west", "north", "south")]
        inner = sorted(abs(w.pos[i]) - w.size[i] for w, i in zip(walls, (0, 0, 1, 1)))
        assert inner == pytest.approx([wheeled.PEN] * 4) and wheeled.PEN == 2.0
        goal_geom = model.geom("goal")
        assert goal_geom.contype[0] == 0 and goal_geom.conaffinity[0] == 0

        obs, info = env.reset(seed=1)
        assert info["goal_index"] == 0 and unwrapped.goal_index == 0
        for _ in range(30):
            obs, reward, terminated, truncated, info = env.step(np.array([15.0, 5.0]))
        qpos, qvel = unwrapped.data.qpos, unwrapped.data.qvel
        np.testing.assert_allclose(obs[:3], qpos[:3])
        np.testing.assert_allclose(obs[3:5], [np.sin(qpos[3]), np.cos(qpos[3])])
        np.testing.assert_allclose(obs[5:9], qvel[:4])
        assert abs(qvel[:4]).sum() > 0.1 and abs(qvel[4:6]).sum() > 0.1  # the wheels spin, and are left out
        one_hot = np.zeros(11)
        one_hot[unwrapped.goal_index] = 1
        np.testing.assert_array_equal(obs[9:], one_hot)
        assert info["ctrl_cost"] > 0 and reward == 0.0 and not terminated
    finally:
        env.close()
        plain.close()


def test_reset_starts_at_the_origin_with_seeded_noise():
    env = make()
    try:
        first, _ = env.reset(seed=5)
        again, _ = env.reset(seed=5)
        other, _ = env.reset(seed=6)
        np.testing.assert_array_equal(first, again)
        assert not np.array_equal(first, other)
        for obs in (first, other):
            assert np.hypot(obs[0], obs[1]) < 0.1 and env.unwrapped.goal_index == 0
        np.testing.assert_array_equal(env.unwrapped.data.qpos[wheeled.MARKER], env.unwrapped.goals[0])
    finally:
        env.close()


def test_goals_are_fixed_per_seed_and_differ_across_seeds():
    for seed in range(20):
        goals = make_goals(seed, 10)
        np.testing.assert_array_equal(goals, make_goals(seed, 10))
        assert goals.shape == (10, 2) and np.abs(goals).max() <= wheeled.GOAL_LIMIT < 2.0
        steps = np.linalg.norm(np.diff(goals, axis=0), axis=1)
        assert steps.min() >= 0.8
        assert np.linalg.norm(goals[0]) > REACH + 0.1          # not on the start point
        pairwise = np.linalg.norm(goals[:, None] - goals[None], axis=-1) + np.eye(10) * 9
        assert pairwise.min() >= wheeled.GOAL_DISTINCT
    assert not np.allclose(make_goals(0, 10), make_goals(1, 10))
    env_a, env_b, env_c = make(goal_seed=4), make(goal_seed=4, n_goals=6), make(goal_seed=7)
    try:
        np.testing.assert_array_equal(env_a.unwrapped.goals, make_goals(4, 10))
        np.testing.assert_array_equal(env_b.unwrapped.goals, make_goals(4, 6))
        assert not np.allclose(env_a.unwrapped.goals, env_c.unwrapped.goals)
    finally:
        for env in (env_a, env_b, env_c):
            env.close()


@pytest.mark.parametrize("goal_seed", [0, 1, 2])
def test_a_scripted_controller_collects_one_reward_per_three_goals(goal_seed):
    env = make(goal_seed=goal_seed)
    try:
        obs, _ = env.reset(seed=goal_seed)
        unwrapped = env.unwrapped
        total, reached, steps, done = 0.0, 0, 0, False
        while not done:
            goal = unwrapped.marker_spot(unwrapped.goal_index)
            before = unwrapped.goal_index
            obs, reward, terminated, truncated, info = env.step(drive(obs, goal))
            steps += 1
            if info["reached"]:
                reached += 1
                assert info["goal_index"] == before + 1
                assert reward == (1.0 if before % 3 == 2 else 0.0)
            else:
                assert reward == 0.0
            total += reward
            done = terminated or truncated
        assert steps == 950 and reached == unwrapped.goal_index
        assert reached >= 6
        assert total == reached // 3
        if reached == unwrapped.n_goals:   # the marker is parked once the list is done
            np.testing.assert_array_equal(unwrapped.data.qpos[wheeled.MARKER], wheeled.PARKED)
    finally:
        env.close()


def _record(env: gym.Env, steps: int, seed: int):
    """A rollout of noisy scripted driving (so goals get reached in it) mixed with random
    actions: (qpos[t], qvel[t], obs[t], action[t]) for every step, and obs[steps]."""
    rng = np.random.default_rng(seed)
    unwrapped = env.unwrapped
    obs, _ = env.reset(seed=seed)
    record = []
    for t in range(steps):
        goal = unwrapped.marker_spot(unwrapped.goal_index)
        random = env.action_space.sample() if (t // 25) % 3 == 1 else drive(obs, goal) + rng.normal(0, 3, 2)
        action = np.clip(random, -20, 20).astype(np.float32)
        record.append((unwrapped.data.qpos.copy(), unwrapped.data.qvel.copy(), obs.copy(), action, unwrapped.goal_index))
        obs, *_ = env.step(action)
    return record, obs


def test_restoring_a_recorded_state_reproduces_the_recorded_observations():
    recorder, replayer = make(goal_in_obs=True, goal_seed=2), make(goal_in_obs=True, goal_seed=2)
    try:
        recorder.action_space.seed(0)
        record, last_obs = _record(recorder, 900, seed=3)
        indices = [entry[4] for entry in record]
        assert indices[-1] >= 3                                   # the window spans goal changes
        changes = [t for t in range(1, len(indices)) if indices[t] != indices[t - 1]]
        starts = [0, 37, changes[0] - 1, changes[0], changes[1] + 5, 350, 800]
        observed = [entry[2] for entry in record[1:]] + [last_obs]
        replayer.reset(seed=99)                                   # a different car, at goal 0
        for start in starts:
            qpos, qvel, obs, _, index = record[start]
            restored = replayer.unwrapped.restore_state(qpos, qvel)
            assert replayer.unwrapped.goal_index == index
            np.testing.assert_allclose(restored, obs, atol=1e-6)
            for t in range(start, len(record)):
                next_obs, *_ = replayer.step(record[t][3])
                np.testing.assert_allclose(next_obs, observed[t], atol=1e-6, err_msg=f"restored at {start}, step {t}")
                if t + 1 < len(record):
                    assert replayer.unwrapped.goal_index == record[t + 1][4]
    finally:
        recorder.close()
        replayer.close()


def test_restore_recovers_the_parked_marker_and_refuses_a_marker_at_no_goal():
    env = make(goal_in_obs=True, n_goals=3)
    try:
        env.reset(seed=0)
        unwrapped = env.unwrapped
        qpos, qvel = unwrapped.data.qpos.copy(), unwrapped.data.qvel.copy()
        qpos[wheeled.MARKER] = wheeled.PARKED
        obs = unwrapped.restore_state(qpos, qvel)
        assert unwrapped.goal_index == 3 and obs[-1] == 1.0 and obs[9:-1].sum() == 0
        qpos[wheeled.MARKER] = unwrapped.goals[1]
        unwrapped.restore_state(qpos, qvel)
        assert unwrapped.goal_index == 1
        before = unwrapped.data.qpos.copy()
        for bad_xy in (unwrapped.goals[1] + 1e-3, np.array([0.0, 0.0])):
            qpos[wheeled.MARKER] = bad_xy
            with pytest.raises(ValueError, match="marker"):
                unwrapped.restore_state(qpos, qvel)
        with pytest.raises(ValueError):
            unwrapped.restore_state(qpos[:5], qvel)
        with pytest.raises(ValueError):
            unwrapped.restore_state(np.full_like(before, np.nan), qvel)
        np.testing.assert_array_equal(unwrapped.data.qpos, before)  # a refused restore changes nothing
        assert unwrapped.goal_index == 1
    finally:
        env.close()


def test_registration_is_idempotent():
    wheeled._register()
    assert gym.spec(ENV_ID).max_episode_steps == 950


# ------------------------------------------------------------------------------ through the project's env paths
def test_env_pool_runs_the_task_and_records_its_state():
    pool = EnvPool(EnvConfig(id=ENV_ID, num_envs=2), seed=0, record_state=True)
    try:
        assert pool.spec.obs_shape == (9,) and pool.spec.act_shape == (2,) and pool.spec.max_episode_steps == 950
        assert pool.obs.shape == (2, 9)
        for _ in range(20):
            obs, rewards, terminated, truncated, final_obs = pool.step(np.full((2, 2), 10.0, np.float32))
        assert obs.shape == (2, 9) and rewards.shape == (2,) and not terminated.any()
        assert (obs[:, 0] > 0.3).all()                            # both cars drove forward (+x)
        qpos, qvel = pool.sim_states[0]
        assert qpos.shape == (8,) and qvel.shape == (8,)
        np.testing.assert_array_equal(qpos[wheeled.MARKER], pool.envs[0].unwrapped.goals[0])
    finally:
        pool.close()


def test_rgb_frames_render_from_above_the_pen():
    env = make_env(EnvConfig(id=ENV_ID, num_envs=1, obs="pixels", image_size=32))
    try:
        env.reset(seed=0)
        still = render(env, 32)
        for _ in range(30):
            env.step(np.array([20.0, 20.0]))
        moved = render(env, 32)
        assert still.shape == (32, 32, 3) and still.dtype == np.uint8
        assert np.abs(still.astype(int) - moved.astype(int)).sum() > 0   # the car is in view and moved
    finally:
        env.close()


def test_the_indexed_id_appends_the_goal_one_hot_and_plans_with_the_same_reward():
    import gymnasium as gym

    from zforce.common.wheeled import ENV_ID_GOAL_IN_OBS
    from zforce.planner import task_reward

    env = gym.make(ENV_ID_GOAL_IN_OBS)
    obs, _ = env.reset(seed=0)
    n_goals = env.unwrapped.n_goals
    assert obs.shape == (9 + n_goals + 1,) and obs[9] == 1.0 and obs[9:].sum() == 1.0
    assert task_reward(ENV_ID_GOAL_IN_OBS, goals=env.unwrapped.goals) is not None
    env.close()


# ------------------------------------------------------------------------------ the shaped planner reward
def test_the_shaped_reward_telescopes_to_the_goal_potential_and_a_reached_goal_raises_it():
    """planner.reward = "shaped": over a real rollout that reaches goals, the shaped steps sum to
    the sparse reward plus Phi(last) - Phi(first); each reaching step is worth more than any
    other; the torch steps, the numpy potential and the env's own goal index agree."""
    from zforce.planner.rewards import shaped_reward

    env = make(goal_seed=1)
    try:
        record, last_obs = _record(env, 400, seed=1)
        goals = env.unwrapped.goals
        final_index = env.unwrapped.goal_index
    finally:
        env.close()
    reward = shaped_reward(ENV_ID, goals)
    observations = [r[2] for r in record] + [last_obs]
    state = reward.initial_state(1, goal_index=[0], obs=observations[0][None])
    np.testing.assert_allclose(state[0, 1].item(), reward.potential(observations[0][None], goal_index=[0])[0], atol=1e-5)
    shaped, sparse, index, reaching = [], 0.0, 0, []
    for t in range(1, len(observations)):
        obs = torch.as_tensor(observations[t][None])
        r, state = reward.step(obs, torch.zeros(1, 2), state)
        step_sparse, next_index = goal_step(observations[t][:2].astype(np.float64), index, goals)
        assert int(state[0, 0]) == next_index
        if t < len(record):
            assert next_index == record[t][4]                      # the env's own goal index
        reaching.append(next_index > index)
        shaped.append(r.item())
        sparse, index = sparse + step_sparse, next_index
    assert index == final_index and index >= 3 and sparse >= 1     # the rollout reached goals, and the third
    phi = reward.potential(np.stack([observations[0], observations[-1]]), goal_index=[0, index])
    np.testing.assert_allclose(sum(shaped), sparse + phi[1] - phi[0], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(state[0, 1].item(), phi[1], atol=1e-4)
    shaped, reaching = np.array(shaped), np.array(reaching)
    # a step moves the car at most 6 cm (2 m/s x 0.03 s); reaching a goal is worth at least 6 - 4 sqrt 2
    assert shaped[~reaching].max() < 0.1 and shaped[reaching].min() > wheeled.GOAL_VALUE - 4 * np.sqrt(2)


def test_the_shaped_reward_ranks_plans_toward_the_goal_where_the_sparse_one_is_flat():
    """20-step straight drives from the origin in 16 headings: the task's reward scores every one
    0 (goal 0 lies at least 1 m off, the reward comes at goal 2); the shaped one ranks them by how
    near goal 0 they end, best the one aimed at it (goal_seed 0's goal 0 lies 2.13 m off, beyond
    the 1 m drives: none reaches it)."""
    from zforce.planner.rewards import shaped_reward, task_reward

    goals = make_goals(0)
    headings = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    speed = 0.05   # metres a step
    steps = torch.arange(1, 21, dtype=torch.float32)[None, :, None]
    direction = torch.as_tensor(np.stack([np.cos(headings), np.sin(headings)], 1), dtype=torch.float32)[:, None]
    xy = steps * speed * direction                                  # (16, 20, 2)
    obs = torch.zeros(16, 20, 9)
    obs[..., 0:2] = xy
    start = np.zeros((16, 9), np.float32)
    scores = {}
    for name, reward in (("task", task_reward(ENV_ID, goals)), ("shaped", shaped_reward(ENV_ID, goals))):
        state = reward.initial_state(16, goal_index=np.zeros(16), obs=start)
        total = torch.zeros(16)
        for t in range(20):
            r, state = reward.step(obs[:, t], torch.zeros(16, 2), state)
            total += r
        scores[name] = total.numpy()
    assert (scores["task"] == 0).all()
    end_distance = np.linalg.norm(xy[:, -1].numpy() - goals[0], axis=1)
    np.testing.assert_allclose(scores["shaped"], np.linalg.norm(goals[0]) - end_distance, atol=1e-4)
    aim = np.arctan2(goals[0][1], goals[0][0]) % (2 * np.pi)
    best = headings[scores["shaped"].argmax()]
    assert abs((best - aim + np.pi) % (2 * np.pi) - np.pi) <= np.pi / 16


def test_the_shaped_reward_is_refused_off_the_wheeled_tasks():
    from zforce.common.config import ConfigError, resolve
    from zforce.planner.rewards import shaped_reward

    with pytest.raises(ValueError, match="shaped"):
        shaped_reward("HalfCheetah-v5")
    with pytest.raises(ConfigError, match="planner.reward"):
        resolve({"env": {"id": "HalfCheetah-v5"}}, ['planner.reward="shaped"'])
    resolve({"env": {"id": ENV_ID}}, ['planner.reward="shaped"'])
    with pytest.raises(ValueError, match="observations"):
        shaped_reward(ENV_ID, make_goals(0)).initial_state(2, goal_index=[0, 0])


def load_bench_mbrl():
    """bench/mbrl.py as a module (its motion measures are what the README's car figures use)."""
    import importlib.util
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parent.parent / "bench"
    sys.path.insert(0, str(bench))
    try:
        spec = importlib.util.spec_from_file_location("bench_mbrl", bench / "mbrl.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(bench))
    return module


def test_motion_stats_tell_a_straight_drive_from_jitter_in_place():
    mbrl = load_bench_mbrl()
    t = np.arange(41, dtype=float)[:, None]
    straight = (np.concatenate([t * 0.01, t * 0.0], 1), np.full((40, 2), 20.0))
    signs = np.where(np.arange(40)[:, None] % 2, -20.0, 20.0) * np.ones((40, 2))
    back_and_forth = (np.concatenate([(t % 2) * 0.01, t * 0.0], 1), signs)
    line = mbrl.motion_stats([straight])
    jitter = mbrl.motion_stats([back_and_forth])
    assert line["mm_per_step"] == pytest.approx(10.0)
    assert line["net_mm_per_step_over_19"] == pytest.approx(10.0)
    assert line["mean_abs_action"] == pytest.approx(20.0)
    assert line["action_lag1_correlation"] is None   # a held command has no correlation
    assert jitter["mm_per_step"] == pytest.approx(10.0)
    assert jitter["net_mm_per_step_over_19"] == pytest.approx(10.0 / 19)   # 19 steps: one net step
    assert jitter["action_lag1_correlation"] == pytest.approx(-1.0)
    assert line["turn_share"] == 0.0 and jitter["turn_share"] == 0.0
    spin = (np.zeros((41, 2)), np.array([[20.0, -20.0]] * 30 + [[20.0, 10.0]] * 10))
    assert mbrl.motion_stats([spin])["turn_share"] == pytest.approx(0.75)


def test_held_commands_drive_the_car_where_iid_ones_leave_it_jittering():
    """The wheels are velocity servos: the same Gaussian draws, AR(1) over time at rho 0.95 (what
    ``mbrl.explore_noise_correlation`` gives the explore behaviour), take the car more than twice
    as far in net over 19 steps as iid ones, at the same marginal |action|."""
    mbrl = load_bench_mbrl()
    iid = mbrl.random_motion(episodes=1, rho=0.0)
    held = mbrl.random_motion(episodes=1, rho=0.95)
    assert abs(iid["action_lag1_correlation"]) < 0.1 and held["action_lag1_correlation"] > 0.85
    assert held["mean_abs_action"] == pytest.approx(iid["mean_abs_action"], rel=0.2)
    assert held["net_mm_per_step_over_19"] > 2 * iid["net_mm_per_step_over_19"]
