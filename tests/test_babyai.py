"""BabyAI PickupUnlock: the env (sizes, reset options, determinism), the subgoal detector on a
scripted episode whose events are known, and the PPO curriculum's level logic."""

from __future__ import annotations

import collections
import json

import gymnasium as gym
import numpy as np
import pytest

from zforce.common import babyai
from zforce.common.config import CurriculumConfig, EnvConfig
from zforce.common.envs import EnvPool, env_spec
from zforce.common.protocol import TrajectoryChunk
from zforce.learner.curriculum import Curriculum

LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE = range(6)
HEADINGS = [(1, 0), (0, 1), (-1, 0), (0, -1)]  # minigrid's agent_dir 0..3


def _path(inner, goal: tuple[int, int]) -> list[int]:
    """Shortest turn/forward actions that leave the agent facing ``goal`` (breadth first over
    position and heading; the agent walks on empty cells and open doors only)."""
    start = (*inner.agent_pos, inner.agent_dir)
    parents = {start: None}
    queue = collections.deque([start])
    while queue:
        x, y, d = state = queue.popleft()
        if (x + HEADINGS[d][0], y + HEADINGS[d][1]) == goal:
            actions = []
            while parents[state] is not None:
                state, action = parents[state]
                actions.append(action)
            return actions[::-1]
        moves = [((x, y, (d - 1) % 4), LEFT), ((x, y, (d + 1) % 4), RIGHT)]
        ahead = (x + HEADINGS[d][0], y + HEADINGS[d][1])
        cell = inner.grid.get(*ahead)
        if cell is None or (cell.type == "door" and cell.is_open):
            moves.append(((*ahead, d), FORWARD))
        for nxt, action in moves:
            if nxt not in parents:
                parents[nxt] = (state, action)
                queue.append(nxt)
    raise AssertionError(f"no path to {goal}")


def scripted_episode(seed: int, room_size: int = 6):
    """Solve one episode by a scripted controller: key, door, drop the key, box. Returns the
    actions, the subgoal flags after each step and the steps at which each phase's action ran."""
    env = gym.make(babyai.ENV_ID, room_size=room_size)
    env.reset(seed=seed)
    inner = env.unwrapped.inner
    actions, flags, marks = [], [babyai.subgoals(env)], {}

    def run(sequence, mark=None):
        for action in sequence:
            _, reward, terminated, truncated, _ = env.step(action)
            actions.append(action)
            flags.append(babyai.subgoals(env))
        if mark:
            marks[mark] = len(actions)   # flags[len(actions)]: the state right after that action
        return reward, terminated

    run(_path(inner, tuple(inner.key.cur_pos)))
    run([PICKUP], "picked")
    run(_path(inner, tuple(inner.door.cur_pos)))
    run([TOGGLE], "opened")
    run([FORWARD, FORWARD])                         # through the door
    for turn in range(4):                           # drop the key on a free cell in front
        x, y = inner.front_pos
        if inner.grid.get(x, y) is None:
            break
        run([LEFT])
    run([DROP])
    run(_path(inner, tuple(inner.target.cur_pos)))
    reward, terminated = run([PICKUP], "done")
    env.close()
    return actions, flags, marks, reward, terminated


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_subgoal_detector_marks_the_events_of_a_scripted_episode(seed):
    actions, flags, marks, reward, terminated = scripted_episode(seed)
    assert terminated and reward > 0, "the scripted controller must solve the episode"
    steps = range(len(flags))
    first = {name: next((t for t in steps if flags[t][name]), None) for name in babyai.SUBGOALS}
    # Known from the script: the key is picked up by the PICKUP action and the door opened by
    # the TOGGLE, not a step earlier or later.
    assert first["key_picked"] == marks["picked"]
    assert first["door_open"] == marks["opened"]
    # The agent faced the key when it picked it up, so the key was in view before; once carried
    # it is no longer "lying in view".
    assert first["key_in_view"] is not None and first["key_in_view"] < marks["picked"]
    assert not flags[marks["picked"]]["key_in_view"]
    # The box is in the other room: in view only once the door is open, and before the end.
    assert first["target_in_view"] is not None and marks["opened"] <= first["target_in_view"] < marks["done"]
    assert all(flags[t]["door_open"] for t in range(marks["opened"], len(flags)))


def test_env_spaces_sizes_and_reset_options():
    spec = env_spec(EnvConfig(id=babyai.ENV_ID, num_envs=1))
    assert spec.obs_shape == (7, 7, 3) and spec.act_n == 7 and spec.discrete
    env = gym.make(babyai.ENV_ID, room_size=6)
    obs, info = env.reset(seed=3)
    assert obs.shape == (7, 7, 3) and obs.dtype == np.uint8 and info["room_size"] == 6
    assert env.unwrapped.max_steps == 8 * 6 ** 2
    _, info = env.reset(options={"room_size": 15})
    assert info["room_size"] == 15 and env.unwrapped.max_steps == 8 * 15 ** 2
    assert env.unwrapped.inner.width == 2 * 14 + 1
    with pytest.raises(ValueError, match="room_size"):
        env.reset(options={"room_size": 2})
    with pytest.raises(ValueError):
        env.step(7)


def test_episodes_are_deterministic_per_seed_and_differ_across_seeds():
    def rollout(seed):
        pool = EnvPool(EnvConfig(id=babyai.ENV_ID, num_envs=2), seed=seed, reset_options={"room_size": 6})
        frames = [pool.obs.copy()]
        rng = np.random.default_rng(0)
        for _ in range(30):
            frames.append(pool.step(rng.integers(0, 7, 2))[0].copy())
        pool.close()
        return np.stack(frames)

    np.testing.assert_array_equal(rollout(5), rollout(5))
    assert not np.array_equal(rollout(5), rollout(6))


def test_pool_applies_the_curriculums_option_at_each_envs_next_reset():
    pool = EnvPool(EnvConfig(id=babyai.ENV_ID, num_envs=2, max_episode_steps=3), seed=0, reset_options={"room_size": 5})
    assert [env.unwrapped.room_size for env in pool.envs] == [5, 5]
    pool.reset_options = {"room_size": 8}
    assert [env.unwrapped.room_size for env in pool.envs] == [5, 5]  # the episodes under way keep theirs
    for _ in range(3):
        pool.step(np.array([LEFT, LEFT]))   # the 3-step limit ends both episodes
    assert [env.unwrapped.room_size for env in pool.envs] == [8, 8]
    pool.close()


def _episode_chunk(actor: str, episode: int, version: int, solved: bool) -> TrajectoryChunk:
    rewards = np.array([0.0, 0.8 if solved else 0.0], np.float32)
    return TrajectoryChunk(actor=actor, seq=episode, env_index=0, episode=episode, t0=0, policy_version=version,
                           behaviour="ppo", env_id=babyai.ENV_ID, obs=np.zeros((3, 7, 7, 3), np.float32),
                           actions=np.zeros(2, np.int64), rewards=rewards, terminated=np.array([False, solved]),
                           truncated=np.array([False, not solved]))


def test_curriculum_steps_up_only_on_episodes_played_at_the_level():
    curriculum = Curriculum(CurriculumConfig(levels=[4, 6, 8], success_rate=0.75, window_episodes=8))
    assert curriculum.env_options() == {"room_size": 4}
    # 8 episodes, 6 solved: 0.75 -> level up; version 3 is the first of room size 6
    assert curriculum.observe([_episode_chunk("a", i, 0, i % 4 != 0) for i in range(8)], next_version=3)
    assert curriculum.env_options() == {"room_size": 6} and curriculum.since_version == 3
    # Episodes begun under older versions do not count for the new level, however they end.
    assert not curriculum.observe([_episode_chunk("a", 100 + i, 2, True) for i in range(20)], next_version=4)
    assert curriculum.episodes_at_level == 0
    # An episode whose first chunk came at the new level counts when its last one comes.
    first = _episode_chunk("b", 0, 3, False)
    first.terminated[-1] = first.truncated[-1] = False
    last = _episode_chunk("b", 0, 4, True)
    last.t0 = 2
    curriculum.observe([first], next_version=5)
    curriculum.observe([last], next_version=6)
    assert curriculum.episodes_at_level == 1 and curriculum.success_rate() == 1.0
    # Failing episodes keep it at the level; the last level is never left.
    assert not curriculum.observe([_episode_chunk("c", i, 6, False) for i in range(8)], next_version=7)
    state = curriculum.state()
    again = Curriculum(CurriculumConfig(levels=[4, 6, 8], success_rate=0.75, window_episodes=8))
    again.load(state, version=10)
    assert again.level == 1 and again.since_version == 3 and list(again.window) == list(curriculum.window)


def test_policy_weights_carry_the_level_and_a_bad_one_is_refused():
    from zforce.actors.adoption import WeightsRejected
    from zforce.actors.behaviours.policy import PolicyBehaviour
    from zforce.common.config import PPOConfig
    from zforce.common.policy import make_policy
    from zforce.common.weights import to_message

    policy = make_policy(env_spec(EnvConfig(id=babyai.ENV_ID, num_envs=1)), PPOConfig(hidden=[16]))
    good = to_message("policy", 1, policy, {**policy.model_config, "env_options": {"room_size": 8}})
    behaviour = PolicyBehaviour.from_learner(good, "cpu", seed=0)
    assert behaviour.env_options == {"room_size": 8} and behaviour.version == 1
    for options in ({"room_size": [8]}, ["room_size"], {str(i): i for i in range(20)}):
        bad = to_message("policy", 2, policy, {**policy.model_config, "env_options": options})
        with pytest.raises(WeightsRejected) as caught:
            behaviour.offer_weights(bad)
        assert caught.value.reason == "bad_env_options"
    assert behaviour.env_options == {"room_size": 8} and behaviour.version == 1  # the held ones stay


def test_debug_babyai_collects_trains_and_evaluates_over_the_bus(tmp_path):
    """The whole system on BabyAI with real processes: the PPO expert collects a dataset of
    integer actions, the latent model trains on it, evaluation actors play its weights."""
    from tests.helpers import run_zforce, traj_chunks
    from zforce.common.imitation import Dataset

    data = tmp_path / "babyai.mcap"
    result = run_zforce("collect", "experts/babyai-unlockpickup", "--env", babyai.ENV_ID, "--stochastic",
                        "--episodes", "8", "--actors", "1", "--out", str(data))
    assert result.returncode == 0, result.stdout + result.stderr
    dataset = Dataset.from_log([data])
    assert len(dataset.episodes) >= 8 and dataset.discrete and dataset.model_obs()["obs"] == "grid"
    # The shipped expert solves room size 15 (99.5 % over 200 episodes when measured).
    assert sum(e.episode_return > 0 for e in dataset.episodes) >= 6
    run_dir = tmp_path / "run"
    result = run_zforce("launch", "debug-babyai", "--run-dir", str(run_dir), "--set", f"imitate.dataset={data}")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    chunks = [c for c in traj_chunks(run_dir) if c["behaviour"] == "imitate"]
    assert chunks, "the evaluation actors' chunks are in the log"
    for actor in {c["actor"] for c in chunks}:
        seqs = sorted(c["seq"] for c in chunks if c["actor"] == actor)
        assert seqs == list(range(len(seqs))), f"{actor}: gaps in {seqs[:20]}"
    actions = np.concatenate([np.frombuffer(c["actions"]["data"], np.int64) for c in chunks])
    assert chunks[0]["actions"]["dtype"] == "int64" and 0 <= actions.min() and actions.max() < babyai.ACTIONS
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["exit_code"] == 0 and not any(summary["lost"].values()), summary
    # The subgoal trace of the trained model: test episodes played by the expert, events marked.
    out = tmp_path / "trace.png"
    result = run_zforce("trace", str(run_dir / "checkpoints"), "--subgoals", "experts/babyai-unlockpickup",
                        "--episodes", "2", "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    traced = json.loads(out.with_suffix(".json").read_text())
    assert out.stat().st_size > 10_000 and traced["episodes"] == 2 and traced["events"] >= 4
    assert set(traced["by_event"]) <= set(babyai.SUBGOALS) and 0 <= traced["p_value"] <= 1


def _traced(aux: np.ndarray, event_steps: list[int]):
    from zforce.deploy.subgoals import TracedEpisode

    flags = [{name: False for name in babyai.SUBGOALS} for _ in range(len(aux) + 1)]
    for k, t in enumerate(event_steps):   # a different subgoal comes on at each event step, and stays on
        for u in range(t, len(flags)):
            flags[u][babyai.SUBGOALS[k % 4]] = True
    return TracedEpisode(obs=np.zeros((len(aux) + 1, 7, 7, 3), np.float32), actions=np.zeros(len(aux), np.int64),
                         rewards=np.zeros(len(aux), np.float32), flags=flags, aux=aux)


def test_subgoal_statistic_finds_planted_drops_and_not_noise():
    from zforce.deploy.subgoals import statistic

    rng = np.random.default_rng(0)
    planted, noise = [], []
    for _ in range(10):
        events = sorted(rng.choice(np.arange(5, 75), 4, replace=False).tolist())
        aux = rng.normal(20, 0.3, 80)
        for t in events:          # the cost falls sharply one step after o_t shows the subgoal
            aux[t:] -= 3.0
        planted.append(_traced(aux, events))
        noise.append(_traced(rng.normal(20, 0.3, 80), events))
    found = statistic(planted, draws=500)
    assert found["events"] == 40 and found["share_at_events"] > 0.9
    assert found["share_at_random_steps"] < 0.5 and found["p_value"] < 0.01
    unrelated = statistic(noise, draws=500)
    assert unrelated["p_value"] > 0.05 and abs(unrelated["share_at_events"] - unrelated["share_at_random_steps"]) < 0.2
