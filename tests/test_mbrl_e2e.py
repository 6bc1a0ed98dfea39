"""The model-based loop end to end on ``debug-mbrl`` with real processes: MPC and exploration
actors, the mbrl learner, the recorder, the launcher (paper, Algorithm 2, distributed)."""

from __future__ import annotations

import os
import re
import signal
import time

import msgpack
import numpy as np

from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.protocol import Weights, decode, encode
from zforce.common.recording import read_log
from tests.helpers import (check_every_chunk_accounted, free_port, kill_group, launcher_summary, pids_of,
                           run_zforce, start_zforce, stop, wait_for)


def start_mbrl(run_dir, log_path, *extra: str, env_steps: int = 8000):
    return start_zforce("launch", "debug-mbrl", "--run-dir", str(run_dir), "--env-steps", str(env_steps),
                        *extra, log_path=log_path)


def finish_mbrl(run_dir, log_path, *extra: str, env_steps: int = 4000) -> dict:
    """A debug-mbrl run to its end (exit 0 within 240 s); its launcher summary."""
    launcher = start_mbrl(run_dir, log_path, *extra, env_steps=env_steps)
    try:
        assert launcher.wait(240) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    return launcher_summary(run_dir)


def messages(run_dir, segment: str) -> list:
    out = []
    for message in read_log(sorted(run_dir.glob("log-*.mcap"))):
        if message.key.split("/")[2] == segment:
            try:
                out.append((message.key, decode(message.payload)))
            except Exception:
                pass
    return out


def test_debug_mbrl_runs_the_whole_loop_and_loses_nothing(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_mbrl(run_dir, log_path)
    try:
        assert launcher.wait(240) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    summary = launcher_summary(run_dir)
    assert summary["lost"] == {} and "training budget" in summary["stop_reason"], summary["stop_reason"]
    check_every_chunk_accounted(run_dir)
    chunks = [m for _, m in messages(run_dir, "traj")]
    by_behaviour = {b: [c for c in chunks if c.behaviour == b] for b in ("mpc", "explore")}
    assert all(by_behaviour.values()), {b: len(c) for b, c in by_behaviour.items()}
    assert all(c.qpos is not None for c in chunks)  # both behaviours record the MuJoCo state
    # Exploration starts are states MPC visited: each starts message names its sources, which are
    # in the log with those very states, and explore episodes begin at one of them.
    starts = [m for _, m in messages(run_dir, "starts")]
    assert starts, "no starts message recorded"
    mpc = {(c.actor, c.seq): c for c in by_behaviour["mpc"]}
    for message in starts:
        for (actor, seq, t), qpos, qvel in zip(message.sources, message.qpos, message.qvel):
            np.testing.assert_array_equal(mpc[(actor, seq)].qpos[t], qpos)
            np.testing.assert_array_equal(mpc[(actor, seq)].qvel[t], qvel)
    offered = {tuple(q) for message in starts for q in message.qpos}
    restored = [c for c in by_behaviour["explore"] if c.t0 == 0 and tuple(c.qpos[0]) in offered]
    assert restored, "no exploration episode began at a start state"
    # Exploration segments: mbrl.explore_len (10) steps from a start, cut truncated; only the
    # chunks open when the actor stopped are shorter (cut, neither flag set).
    assert all(c.steps == 10 and c.truncated[-1] for c in restored if c.truncated[-1] or c.terminated[-1])
    assert all(c.steps <= 10 for c in restored)
    assert sum(c.steps == 10 for c in restored) >= 0.9 * len(restored)
    # Before the first starts each explore actor plays at most its seed share of plain episodes.
    first_restore = min(c.time_ns for c in restored)
    plain = sum(c.steps for c in by_behaviour["explore"] if c.time_ns < first_restore)
    assert plain <= 400 + 2 * 25, plain  # mbrl.seed_steps, plus the chunks open at the switch
    # Both weight streams rise monotonically as published.
    weights = messages(run_dir, "weights")
    for stream in ("model", "policy"):
        versions = [m.version for key, m in weights if key.endswith(f"/{stream}")]
        assert len(versions) >= 2 and versions == sorted(versions), (stream, versions)
    learner = summary["learner"]
    assert learner["learner/updates"] > 0 and learner["mbrl/starts_published"] >= 1
    # The replay ratio as run (mbrl.model_updates_per_chunk = 0.5): exploration waits for the
    # model (mbrl.max_updates_owed), and at the budget's end the learner makes what it still
    # owes (mbrl.finish_updates_s); with starts on the update count alone this run made 0.18.
    owed, chunks = learner["mbrl/updates_owed"], learner["learner/received_chunks"]
    assert owed == 0 and "count/updates_at_finish" in learner, learner
    # The learner caught up after the seed phase (its exploration actors wait while it owes more
    # than mbrl.max_updates_owed, 32, its MPC actors past twice that: learner/hold/<behaviour>)
    # and stayed near it.
    assert learner["mbrl/updates_owed_max"] is not None and learner["mbrl/updates_owed_max"] <= 8 * 32, learner
    assert 0.5 - 1 / chunks < learner["mbrl/updates_per_chunk"] <= 0.5, (learner["mbrl/updates_per_chunk"], chunks)
    assert "the learner ends owing" not in log_path.read_text()
    mpc_stats = [s for s in summary["actors"].values() if s.get("mpc/plans")]
    assert mpc_stats and mpc_stats[0]["mpc/plan_ms_p50"] > 0
    assert all(s["mpc/native"] is True for s in mpc_stats)  # the planner's compiled loops, in the actor process
    # zforce plot shows it per behaviour, with the model's losses and the plans' honesty.
    from zforce.deploy.plot import curves

    drawn = curves(run_dir)
    assert set(drawn["returns_by_behaviour"]) == {"mpc", "explore"}
    assert drawn["planning"]["mpc/segment_real_return"] and drawn["losses"]["loss/neg_elbo_per_step"]
    plotted = run_zforce("plot", str(run_dir), "--out", str(tmp_path / "curves.png"))
    assert plotted.returncode == 0, plotted.stderr
    assert (tmp_path / "curves.png").stat().st_size > 10_000


def test_a_learner_slower_than_its_actors_holds_them_and_the_replay_ratio_holds(tmp_path):
    """4 model updates a chunk (8x the preset's): the learner cannot keep up even with the MPC
    actor alone, so it holds both (learner/hold/explore past 32 owed, learner/hold/mpc past 64)
    and both wait for it. Without the hold on
    the MPC actor the owed count grew for the whole run (409 at its end, 357 made at finish,
    and the MPC actor took 3,662 of the 4,000 steps); with it the learner caught up after
    the seed phase and stayed within about 3x mbrl.max_updates_owed (100, limit 32)."""
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    summary = finish_mbrl(run_dir, log_path, "--set", "mbrl.model_updates_per_chunk=4")
    assert summary["lost"] == {}
    check_every_chunk_accounted(run_dir)
    learner = summary["learner"]
    assert learner["mbrl/updates_owed"] == 0 and learner["mbrl/updates_per_chunk"] == 4.0, learner
    limit = 32   # debug-mbrl's mbrl.max_updates_owed
    # Caught up after the seed phase (None: never owed <= the limit again), and bounded since:
    # the limit, and what the actors send before they hear a hold (it begins as the chunk that
    # makes it arrives, and is said at once), which is what they send while the learner does not
    # drain. On a 2-core AVX-512 VM with a second test beside it (2026-12-24) no chunk reached the
    # learner for 330 ms after a release (its loop ran on: it wrote checkpoints), while the actors,
    # unheld, sent 1,100 steps: 341 owed. Unheld all run they would leave most of its ~1,100 owed.
    assert learner["mbrl/updates_owed_max"] is not None and learner["mbrl/updates_owed_max"] <= 12 * limit, learner
    held = {name: (s.get("mpc/hold_waits") or s.get("explore/hold_waits") or 0, s["actor/env_steps"])
            for name, s in summary["actors"].items()}
    assert len(held) == 2 and all(waits > 0 for waits, _ in held.values()), held   # both waited
    # The holds are said in the learner's stats, which the log has: each began and ended, and
    # the MPC actors were never held without the exploration actors (theirs is the higher level).
    said = [(m.metrics.get("learner/hold/explore"), m.metrics.get("learner/hold/mpc"))
            for _, m in messages(run_dir, "stats") if m.role == "learner"]
    for i in (0, 1):
        assert True in [s[i] for s in said] and said[-1][i] is False, said
    assert all(explore for explore, mpc in said if mpc), said


def test_the_model_based_loop_runs_under_tls_and_its_actors_hear_the_learners_hold(tmp_path):
    """``zforce launch debug-mbrl --tls`` (the router's ACL in force), with the learner too slow
    for its actors (4 updates a chunk): start states reach the exploration actor, both weight
    streams the actors, and the learner's holds (stats/learner/**, which the ACL lets actors read)
    reach both behaviours, so both wait and the ratio holds. An ACL that denied any of these
    would leave exploration at its seed steps, or the actors never waiting."""
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_mbrl(run_dir, log_path, "--tls", "--set", "mbrl.model_updates_per_chunk=4", env_steps=3000)
    try:
        assert launcher.wait(240) == 0, log_path.read_text()[-3000:]
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert "mutual TLS" in log_path.read_text()
    summary = launcher_summary(run_dir)
    assert summary["lost"] == {}
    learner = summary["learner"]
    assert learner["mbrl/updates_owed"] == 0 and learner["mbrl/updates_per_chunk"] == 4.0, learner
    assert learner["mbrl/starts_published"] >= 1 and learner["mbrl/steps/explore"] > 400, learner   # past its seed share
    assert learner["mbrl/model_version"] >= 2 and learner["mbrl/policy_version"] >= 1, learner
    waits = {name: s.get("mpc/hold_waits") or s.get("explore/hold_waits") or 0 for name, s in summary["actors"].items()}
    assert len(waits) == 2 and all(n > 0 for n in waits.values()), waits
    rejected = {name: {k: v for k, v in s.items() if k.startswith("rejected/") and v} for name, s in summary["actors"].items()}
    assert not any(rejected.values()), rejected


def test_mpc_actor_killed_mid_plan_and_learner_killed_the_run_completes(tmp_path):
    """kill -9 the MPC actor, then the learner: both are restarted (the learner with --resume,
    rebuilding its replay buffer from the MCAP log), the run completes, nothing lost."""
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_mbrl(run_dir, log_path, env_steps=8000)
    try:
        wait_for(lambda: "mpc" in log_path.read_text() or (run_dir / "logs" / "a0.0.log").exists(), 60, "actors")
        wait_for(lambda: "updates" in log_path.read_text() and _updates(log_path) >= 2, 120, "model updates")
        os.kill(pids_of(log_path.read_text(), "a0.0")[0], signal.SIGKILL)   # slot 0 runs mpc
        wait_for(lambda: "restarting slot 0" in log_path.read_text(), 30, "the actor restart")
        wait_for(lambda: len(list((run_dir / "checkpoints").glob("model-v*.json"))) >= 1, 120, "a checkpoint")
        os.kill(pids_of(log_path.read_text(), "learner")[0], signal.SIGKILL)
        assert launcher.wait(300) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    text = log_path.read_text()
    assert "the learner died (exit -9); restarting it (1/3)" in text
    summary = launcher_summary(run_dir)
    assert summary["lost"] == {} and summary["restarts"]["learner"] == 1
    assert summary["learner"]["count/replay_rebuilt_chunks"] > 0, summary["learner"]
    check_every_chunk_accounted(run_dir, allow_truncated=False)


def _updates(log_path) -> int:
    found = re.findall(r"updates (\d+)", log_path.read_text())
    return int(found[-1]) if found else 0


class ActorStats:
    """The latest stats of each actor, read off the bus by the test's own subscription."""

    def __init__(self, bus: Bus):
        self.subscription = bus.subscribe_dropping(bus.topics.stats("actor"), capacity=1024)
        self.latest: dict[str, dict] = {}

    def of(self, name: str) -> dict:
        for received in self.subscription.drain():
            try:
                message = decode(received.payload)
                self.latest[message.id] = message.metrics
            except Exception:
                pass
        return self.latest.get(name, {})

    def metric(self, name: str, key: str) -> float:
        value = self.of(name).get(key)
        return value if isinstance(value, (int, float)) else 0


def test_mpc_actor_refuses_bad_model_weights_and_keeps_planning(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    port = free_port()
    launcher = start_mbrl(run_dir, log_path, "--set", f"launch.port={port}", env_steps=1_000_000)
    bus = None
    try:
        wait_for(lambda: re.search(r"plan \d+ ms", log_path.read_text()), 120, "the MPC actor to plan")
        bus = Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), "debug-mbrl")
        stats = ActorStats(bus)
        def latest_model():
            # A session that just joined may not have the route to the queryable yet: ask again.
            for reply in bus.query(bus.topics.latest("model"), timeout_s=2.0):
                message = decode(reply.payload)
                if isinstance(message, Weights):
                    return message
            return None

        real = wait_for(latest_model, 30, "the learner's latest model weights")
        publisher = bus.publisher(bus.topics.weights("model"))
        time.sleep(1.0)
        # A wrong digest, and well-formed weights whose tensors do not fit the model config.
        body = msgpack.unpackb(encode(real))
        body["version"] = real.version + 1000
        body["data"] = body["data"][:-1] + bytes([body["data"][-1] ^ 1])
        publisher.put(msgpack.packb(body, use_bin_type=True))
        import torch

        from zforce.common.weights import to_message

        publisher.put(encode(to_message("model", real.version + 1001, torch.nn.Linear(3, 3), real.config)))
        wait_for(lambda: stats.metric("a0.0", "rejected/bad_digest") >= 1, 60, "the digest refusal")
        wait_for(lambda: sum(v for k, v in stats.of("a0.0").items()
                             if k.startswith("rejected/") and k != "rejected/bad_digest") >= 1, 60, "the shape refusal")
        plans = stats.metric("a0.0", "mpc/plans")
        wait_for(lambda: stats.metric("a0.0", "mpc/plans") > plans, 60, "planning to go on")
        assert stats.metric("a0.0", "actor/policy_version") < real.version + 1000  # still its own weights
        # stopped before its learner's first update, a launch exits 1 (truthfully)
        wait_for(lambda: re.search(r"updates [1-9]", log_path.read_text()), 90, "the first update")
        assert stop(launcher, 120) == 0, log_path.read_text()
    finally:
        if bus is not None:
            bus.close()
        kill_group(launcher) if launcher.poll() is None else None


def test_the_loop_plans_with_the_learned_reward_head(tmp_path):
    """planner.reward = "learned": the learner trains the model's reward head with the ELBO and
    the MPC actor scores its candidates with it (no reward function of the observations)."""
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    summary = finish_mbrl(run_dir, log_path, "--set", "model.reward_head=true", "--set", 'planner.reward="learned"')
    assert summary["lost"] == {} and summary["learner"]["loss/reward_nll"] is not None
    planner = [s for s in summary["actors"].values() if s.get("mpc/plans")]
    assert planner and planner[0]["mpc/segment_predicted_return"] is not None


def test_the_loop_runs_with_observation_deltas_and_drawn_held_candidates(tmp_path):
    """The options beyond the paper that first earned the wheeled reward, through the whole loop:
    the learner trains a model that predicts o_t - o_{t-1} (model.obs_residual), its weights
    carry that to the MPC actor, which plans from the real o_t with candidates whose actions are
    drawn from the action decoder (planner.action_sample) and whose noise is held over the plan
    (planner.noise_correlation)."""
    import json

    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    summary = finish_mbrl(run_dir, log_path, "--set", "model.obs_residual=true", "--set", "planner.action_sample=true",
                          "--set", "planner.noise_correlation=0.9")
    assert summary["lost"] == {}
    planner = [s for s in summary["actors"].values() if s.get("mpc/plans")]
    assert planner and planner[0]["mpc/segment_predicted_return"] is not None
    meta = max((run_dir / "checkpoints").glob("model-v*.json"))
    assert json.loads(meta.read_text())["model_config"]["model"]["obs_residual"] is True
