"""``zforce collect EXPERT --env ENV --episodes N --out DATA.mcap``: an imitation dataset.

Runs the expert in parallel actor processes over Zenoh: a PPO checkpoint (``EXPERT``), or one
of zforce's own controllers, a behaviour that needs no weights (``--controller pursuit`` for
``zforce/CarRacing-v0``, actors/behaviours/pursuit.py). A recorder writes
every chunk (with MuJoCo qpos/qvel) and episode summary to MCAP, exactly as in a training
run, so the dataset is read with the same tools (``zforce inspect``, ``read_log``). The
episodes are shared among the actors; each actor stops after its share of finished episodes,
and the episodes still running in its other environments at that moment are recorded as cut
(their last chunk is neither terminated nor truncated), so a reader can tell them apart.
With ``--obs pixels`` the chunks record rendered frames while the expert acts on the state.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import msgpack

from zforce.actors.behaviours import make_behaviour
from zforce.common.bus import Bus
from zforce.common.config import BusConfig, RunConfig, dumps_toml, from_dict
from zforce.common.envs import env_spec
from zforce.common.recording import read_log, summarize
from zforce.common.topics import ANY_RUN
from zforce.deploy.launcher import free_port
from zforce.deploy.processes import spawn_role, stop_processes

log = logging.getLogger(__name__)


# The controllers ``--controller`` may name: behaviours that act with no learner and no weights.
CONTROLLERS = ("pursuit",)


def collect(expert: str | None, env_id: str, episodes: int, out: Path, *, actors: int = 2, envs_per_actor: int = 4,
            seed: int = 0, stochastic: bool = False, timeout_s: float = 3600.0, obs: str = "state",
            image_size: int = 64, controller: str | None = None, max_episode_steps: int = 0) -> int:
    """Record ``episodes`` finished episodes of ``expert`` (a PPO checkpoint) or ``controller``
    (one of :data:`CONTROLLERS`; exactly one of the two) into ``out``; ``max_episode_steps``
    > 0 cuts episodes shorter than the environment's own limit (truncated)."""
    if episodes < 1 or actors < 1 or envs_per_actor < 1 or max_episode_steps < 0:
        raise SystemExit("--episodes, --actors and --envs-per-actor must be >= 1, --max-episode-steps >= 0")
    if (expert is None) == (controller is None):
        raise SystemExit("give the expert as a PPO checkpoint (EXPERT) or as --controller NAME, not both or neither")
    if controller is not None and controller not in CONTROLLERS:
        raise SystemExit(f"--controller {controller!r}: one of {', '.join(CONTROLLERS)}")
    if expert is not None and not Path(expert).exists():
        raise SystemExit(f"expert checkpoint {expert} does not exist")
    out = Path(out)
    if out.suffix != ".mcap":
        raise SystemExit(f"--out {out}: expected a .mcap file name")
    work = out.parent / f".{out.stem}.collect"
    shutil.rmtree(work, ignore_errors=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = from_dict(RunConfig, {
        "name": "collect", "seed": seed, "run_dir": str(work),
        "env": {"id": env_id, "num_envs": envs_per_actor, "obs": obs, "image_size": image_size,
                "max_episode_steps": max_episode_steps},
        "actor": ({"behaviour": controller} if controller else
                  {"behaviour": "expert", "expert": str(Path(expert).resolve()), "deterministic": not stochastic})
                 | {"record_state": True},
    })
    spec = env_spec(config.env)  # a bad env id fails here, before any process starts
    if controller:
        make_behaviour(config, spec, seed, fetch=None)  # and a controller for another env (it takes no weights)
    work.mkdir(parents=True)
    (work / "config.toml").write_text(dumps_toml(config))
    processes = {"recorder": spawn_role("record", "recorder", work, ["--listen", endpoint])}
    bus = Bus(BusConfig(connect=[endpoint]), config.name)
    try:
        deadline = time.monotonic() + 60
        while not bus.alive(bus.topics.alive("recorder"), timeout_s=0.5):
            if time.monotonic() > deadline or processes["recorder"].poll() is not None:
                raise SystemExit(f"the recorder did not start; see {work / 'logs' / 'recorder.log'}")
        actor_names = []
        for slot in range(actors):
            share = episodes // actors + (slot < episodes % actors)
            if share == 0:
                continue
            name = f"e{slot}.0"
            actor_names.append(name)
            processes[name] = spawn_role("actor", name, work, [
                "--connect", endpoint, "--name", name, "--seed", str(seed * 1000 + slot),
                "--set", f"actor.max_episodes={share}"])
        deadline = time.monotonic() + timeout_s
        for name in actor_names:
            code = processes[name].wait(max(1.0, deadline - time.monotonic()))
            if code != 0:
                raise SystemExit(f"actor {name} exited with {code}; see {work / 'logs' / (name + '.log')}")
    finally:
        bus.close()
        stop_processes(processes)
    files = sorted(work.glob("log-*.mcap"))
    targets = [out] if len(files) == 1 else [out.with_name(f"{out.stem}-{i:03d}.mcap") for i in range(len(files))]
    for source, target in zip(files, targets):
        source.replace(target)
    shutil.rmtree(work, ignore_errors=True)
    returns = [msgpack.unpackb(m.payload)["episode_return"] for m in read_log(targets, topics=[ANY_RUN.episodes()])]
    summary = summarize(targets)
    steps = sum(a["steps"] for a in summary["actors"].values())
    gaps = {a: i["missing_seq"] for a, i in summary["actors"].items() if i["missing_seq"]}
    print(f"zforce collect: {len(returns)} finished episodes (asked for at least {episodes}; "
          f"{steps:,} steps) of {env_id} in "
          f"{', '.join(str(t) for t in targets)}; expert return {sum(returns) / max(len(returns), 1):.2f}"
          + (f"; MISSING chunks {gaps}" if gaps else ""))
    return 1 if gaps or len(returns) < episodes else 0
