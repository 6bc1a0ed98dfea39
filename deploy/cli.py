"""The ``zforce`` command: parses arguments and dispatches to one role's entry point."""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
import zlib
from pathlib import Path

from zforce.common.config import BusConfig, ConfigError, RunConfig, dumps_toml
from zforce.deploy.configs import load

log = logging.getLogger("zforce")


def _config_args(parser: argparse.ArgumentParser, bus: bool = True) -> None:
    parser.add_argument("config", help="a preset name (deploy/configs/*.toml) or a TOML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set ppo.lr=1e-4 (repeatable)")
    parser.add_argument("--run-dir", help="the run folder (default runs/<name>-<time>)")
    if bus:
        parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                            help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable)")
        parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                            help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
        parser.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh session mode")
        _security_args(parser)


def _security_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tls", metavar="DIR",
                        help="mutual TLS with the certificates in DIR (`zforce certs`): tls/ endpoints only, "
                             "this role's certificate; implies --mode client (sets bus.tls_dir)")
    parser.add_argument("--usrpwd", metavar="FILE",
                        help="Zenoh user/password: FILE holds this process's user:password line (a router's: "
                             "every user's); implies --mode client (sets bus.usrpwd_file)")


def _security_overrides(args) -> list[str]:
    out = []
    if getattr(args, "tls", None):
        out.append(f"bus.tls_dir={json.dumps(str(Path(args.tls).resolve()))}")
    if getattr(args, "usrpwd", None):
        out.append(f"bus.usrpwd_file={json.dumps(str(Path(args.usrpwd).resolve()))}")
    if out and not getattr(args, "mode", None):
        out.append('bus.mode="client"')  # a secured process joins through the router, never as a peer
    return out


def _resolve(args, extra: list[str] = (), role: str = "") -> RunConfig:
    """The run's config from the arguments; ``role`` names the certificate this process shows
    when bus.tls_dir is set and bus.tls_role is not (each role command passes its own)."""
    overrides = list(args.overrides) + list(extra)
    if getattr(args, "connect", None):
        overrides.append(f"bus.connect={json.dumps(args.connect)}")
    if getattr(args, "listen", None):
        overrides.append(f"bus.listen={json.dumps(args.listen)}")
    if getattr(args, "mode", None):
        overrides.append(f"bus.mode={json.dumps(args.mode)}")
    if getattr(args, "run_dir", None):
        overrides.append(f"run_dir={json.dumps(args.run_dir)}")
    config = load(args.config, overrides + _security_overrides(args))
    if config.bus.tls_dir and not config.bus.tls_role:
        config.bus.tls_role = role
    return config


def _check_env(config: RunConfig) -> None:
    """Refuse an environment id that cannot run here before any process or folder is made."""
    from zforce.common.envs import EnvError, env_spec

    try:
        env_spec(config.env)
    except EnvError as exc:
        raise ConfigError(f"{exc} (env.id must be a gymnasium id with Box observation and action "
                          f"spaces, e.g. Reacher-v5 or HalfCheetah-v5)") from None


def _run_dir(config: RunConfig) -> Path:
    from zforce.deploy.launcher import default_run_dir

    return default_run_dir(config)


def cmd_launch(args) -> int:
    from zforce.deploy.launcher import Launcher, disk_message, lock_run_dir

    extra = []
    if args.env_steps is not None:
        extra.append(f"learner.env_steps={args.env_steps}")
    if args.actors is not None:
        extra.append(f"launch.actors={args.actors}")
    config = _resolve(args, extra)
    _check_env(config)
    run_dir = _run_dir(config)
    try:
        lock = lock_run_dir(run_dir)  # held until this launch ends: a second launch here is refused
    except OSError as exc:
        print(disk_message(exc, f"the run folder {run_dir}"), file=sys.stderr)
        return 3
    with lock:
        used = sorted(p.name for p in [*run_dir.glob("log-*.mcap"), run_dir / "checkpoints"] if p.exists())
        if used and not args.resume:
            # A second run here would append its log to the first one's: two runs in one record.
            raise SystemExit(f"zforce: run folder {run_dir} already holds a run ({', '.join(used)}): pass --resume "
                             f"to continue it, or choose another --run-dir")
        if args.tls is not None:
            extra += _launch_tls(args.tls, run_dir, args.resume, config)
        config = load(args.config, list(args.overrides) + extra + [f"run_dir={json.dumps(str(run_dir))}"])
        print("zforce: resolved config\n" + dumps_toml(config), flush=True)
        try:
            return Launcher(config, run_dir, resume=args.resume).run()
        except OSError as exc:  # the launcher's own writes (config, logs, incarnations)
            print(disk_message(exc, f"into the run folder {run_dir}"), file=sys.stderr)
            return 3


def _launch_tls(tls_dir: str, run_dir: Path, resume: bool, config) -> list[str]:
    """``launch --tls [DIR]``: the overrides that secure the run's bus; without DIR, a fresh set of
    certificates for this machine in ``<run_dir>/certs`` (kept, and reused by ``--resume``): the
    roles', and one ``actor-<name>`` per actor incarnation the launcher can start (each slot's
    first and its ``launch.max_restarts`` restarts), so that the ACL pins each actor to its name."""
    from zforce.deploy.security import make_certs

    folder = Path(tls_dir) if tls_dir else run_dir / "certs"
    if not tls_dir and not (resume and (folder / "ca.pem").exists()):
        names = [f"a{slot}.{i}" for slot in range(config.launch.actors) for i in range(config.launch.max_restarts + 1)]
        make_certs(folder, actors=names)
        print(f"zforce: made a CA, role certificates and {len(names)} actor-name certificates for this machine "
              f"in {folder}", flush=True)
    return [f"bus.tls_dir={json.dumps(str(folder.resolve()))}", 'bus.mode="client"']


def cmd_learner(args) -> int:
    from zforce.learner.shell import has_learner_trace, run

    config = _resolve(args, role="learner")
    _check_env(config)
    run_dir = _run_dir(config)
    # A container restarted in place runs the same command again: it must resume, not start over.
    resume = args.resume or (args.resume_existing and has_learner_trace(run_dir))
    # The shell runs the method learner.method names (registry: learner/methods.py).
    return run(config, run_dir, learner_id=args.instance, resume=resume)


# An actor's name is a key-expression segment (traj/<name>, stats/actor/<name>): no '/', '*',
# '$', '?', '#'. Pod names (DNS labels and subdomains: a-z, 0-9, '-', '.') fit.
ACTOR_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,252}")


def actor_name(name: str | None, new_incarnation: bool) -> str:
    """The incarnation's name: ``name`` (with ``.<random hex>`` for ``--new-incarnation``), or a
    random one. Raises ConfigError for a name that cannot be a key segment."""
    if name is None:
        return f"x{os.getpid()}.{os.urandom(3).hex()}"
    full = f"{name}.{os.urandom(4).hex()}" if new_incarnation else name
    if not ACTOR_NAME.fullmatch(full):
        raise ConfigError(f"--name {name!r}: letters, digits, '.', '_' and '-' only, starting with a letter "
                          f"or digit, at most 253 characters in all (it is a key-expression segment)")
    return full


def cmd_actor(args) -> int:
    from zforce.actors.actor import run_actor

    config = _resolve(args, role="actor")
    _check_env(config)
    name = actor_name(args.name, args.new_incarnation)
    seed = args.seed
    if seed is None:
        # A fixed name keeps the config's seed (reproducible); a random suffix gives each
        # incarnation its own, so that replicas started from one command do not all step alike.
        seed = config.seed if not args.new_incarnation else (config.seed * 1_000_003 + zlib.crc32(name.encode()))
    log.info("actor %s, seed %d", name, seed)
    return run_actor(config, name, seed)


def cmd_record(args) -> int:
    from zforce.deploy.recorder import run_recorder

    config = _resolve(args, role="recorder")
    return run_recorder(config, _run_dir(config), recorder_id=args.instance)


def cmd_router(args) -> int:
    from zforce.deploy.router import run_router

    scheme = "tls" if args.tls else "tcp"
    return run_router(BusConfig(mode="router", listen=args.listen or [f"{scheme}/0.0.0.0:7447"], connect=args.connect,
                                tls_dir=str(Path(args.tls).resolve()) if args.tls else "",
                                tls_role="router" if args.tls else "",
                                usrpwd_file=str(Path(args.usrpwd).resolve()) if args.usrpwd else ""))


def cmd_certs(args) -> int:
    from zforce.deploy.security import make_certs

    hosts = args.hosts.split(",")
    actors = [a for a in args.actors.split(",") if a] if args.actors else []
    written = make_certs(Path(args.out), hosts, actors)
    if args.owner is not None:
        # For a folder mounted into containers that run as another user (the image's 10001): keys
        # stay 0600, so only that user (and root) reads them.
        for path in [Path(args.out), *written]:
            os.chown(path, args.owner, -1)
    print(f"zforce certs: a CA and {(len(written) - 1) // 2} role certificates for {', '.join(hosts)} in {args.out} "
          f"(keys readable by their owner only; the CA's key was not kept)")
    return 0


def cmd_inspect(args) -> int:
    from zforce.common.recording import format_summary, summarize

    summary = summarize(args.file)
    print(json.dumps(summary, default=str) if args.json else format_summary(summary))
    return 0


def cmd_collect(args) -> int:
    from zforce.deploy.collect import collect

    return collect(args.expert, args.env, args.episodes, Path(args.out), actors=args.actors,
                   envs_per_actor=args.envs_per_actor, seed=args.seed, stochastic=args.stochastic,
                   obs=args.obs, image_size=args.image_size, controller=args.controller,
                   max_episode_steps=args.max_episode_steps)


def cmd_plot(args) -> int:
    from zforce.deploy.plot import plot

    out = plot(args.runs, Path(args.out), args.label or None)
    print(f"zforce plot: {out}")
    return 0


def cmd_trace(args) -> int:
    if args.subgoals:
        from zforce.deploy.subgoals import trace_subgoals

        if args.episodes < 1:
            raise SystemExit("--episodes must be >= 1")
        result = trace_subgoals(args.checkpoint, args.subgoals, args.episodes, Path(args.out), seed=args.seed,
                                room_size=args.room_size)
        if not result.get("events"):
            print(f"zforce trace: no subgoal event in {result['episodes']} episodes; figure in {args.out}")
            return 0
        print(f"zforce trace: {result['events']} subgoal events in {result['episodes']} episodes: "
              f"{result['share_at_events']:.2f} followed by a sharp drop of the aux cost within {result['window']} "
              f"steps, {result['share_at_random_steps']:.2f} at random steps (p = {result['p_value']:.3g}); "
              f"{args.out} and {Path(args.out).with_suffix('.json')}")
        return 0
    from zforce.deploy.plot import trace

    if args.data is None:
        raise SystemExit("zforce trace: give a dataset (DATA), or --subgoals EXPERT to play BabyAI episodes")
    result = trace(args.checkpoint, args.data, args.episode, Path(args.out))
    print(f"zforce trace: {result['steps']} steps to {args.out}")
    return 0


def cmd_rollout(args) -> int:
    from zforce.deploy.rollout import rollout

    result = rollout(args.checkpoint, args.data, Path(args.out), steps=args.steps, context=args.context,
                     start=args.start, episode=args.episode, scale=args.scale, seed=args.seed)
    print(f"zforce rollout: {result['kind']} model, {result['steps']} open-loop steps, "
          f"{result['shape'][1]}x{result['shape'][0]} strip to {args.out} (frame MSE {result['mse']:.4f})")
    return 0


def cmd_watch(args) -> int:
    from zforce.deploy.watch import run_watch

    if args.interval <= 0 or (args.for_s is not None and args.for_s <= 0):
        raise ConfigError("--interval and --for: seconds > 0")
    if args.run is not None and not re.fullmatch(r"[A-Za-z0-9_-]+", args.run):
        raise ConfigError(f"--run {args.run!r}: a run name is letters, digits, '-' and '_' only")
    # Under TLS it reads the bus as the recorder does (the router's ACL lets that certificate
    # subscribe to everything and put nothing but the recorder's stats; watch puts nothing).
    return run_watch(args.connect, args.run, args.interval, args.for_s, args.once,
                     tls_dir=str(Path(args.tls).resolve()) if args.tls else "")


def cmd_replay(args) -> int:
    from zforce.deploy.replay import replay

    return replay(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="zforce", description=(
        "Distributed actor-learner for long-term-future latent dynamics models (Ke et al., 2019)."))
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("launch", help="run a whole training job (learner, recorder, actors) from one config")
    _config_args(p, bus=False)
    p.add_argument("--env-steps", type=int, help="stop after the learner has received this many env steps")
    p.add_argument("--actors", type=int, help="number of actor processes")
    p.add_argument("--resume", action="store_true", help="the learner resumes from the run folder's checkpoint")
    p.add_argument("--tls", nargs="?", const="", metavar="DIR",
                   help="secure the run's bus: the launcher is a TLS router with access control, every role its "
                        "client with its own certificate from DIR (default: a fresh set in <run-dir>/certs)")
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser("learner", help="run the learner role alone")
    _config_args(p)
    p.add_argument("--resume", action="store_true",
                   help="continue from the run folder's latest checkpoint (or, when the learner before died "
                        "before its first, from the initial weights; refused in a folder no learner ran in)")
    p.add_argument("--instance", default="0", metavar="ID",
                   help="this incarnation's id: its stats go out on stats/learner/<ID> (default 0)")
    p.add_argument("--resume-existing", action="store_true",
                   help="--resume when the run folder holds an earlier learner's checkpoints or journal, "
                        "start afresh otherwise (a container that restarts the learner in place)")
    p.set_defaults(func=cmd_learner)

    p = sub.add_parser("actor", help="run one actor process alone")
    _config_args(p)
    p.add_argument("--name", help="this incarnation's name, unique in the run (default: random)")
    p.add_argument("--new-incarnation", action="store_true",
                   help="append .<random hex> to --name at every start: a container restarted in place "
                        "(same pod name) is a new incarnation, so no (actor, seq) repeats")
    p.add_argument("--seed", type=int, help="environment and policy seed (default: the config's; with "
                                             "--new-incarnation, one derived from it and the name)")
    p.set_defaults(func=cmd_actor)

    p = sub.add_parser("record", help="run the recorder alone: every key of the run to MCAP")
    _config_args(p)
    p.add_argument("--instance", default="0", metavar="ID",
                   help="this incarnation's id: its stats go on stats/recorder/ID (the launcher gives each a fresh one)")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("router", help="run a Zenoh router (for runs spread over machines)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="other routers")
    p.add_argument("--tls", metavar="DIR", help="mutual TLS with DIR's router certificate, and access control by "
                                                "role from DIR's certificates (default listen tls/0.0.0.0:7447)")
    p.add_argument("--usrpwd", metavar="FILE", help="admit only the users of FILE (user:password lines), "
                                                    "with access control by user name (= role)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("watch", help="print a run's progress line (as launch does) from any machine on its bus")
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                   help="the run's router or launcher, e.g. tcp/10.0.0.1:7447 (repeatable)")
    p.add_argument("--run", help="the run's name (default: the one run on the bus)")
    p.add_argument("--interval", type=float, default=2.0, metavar="S", help="seconds between lines (default 2)")
    until = p.add_mutually_exclusive_group()
    until.add_argument("--once", action="store_true", help="listen one interval, print one line, exit")
    until.add_argument("--for", dest="for_s", type=float, metavar="S", help="print lines for S seconds, then exit")
    p.add_argument("--tls", metavar="DIR", help="mutual TLS with DIR's recorder certificate (read-only on the bus)")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("certs", help="make a run's CA and one TLS certificate per role (router, learner, recorder, actor)")
    p.add_argument("--out", required=True, metavar="DIR", help="an empty folder for ca.pem, <role>.pem and <role>.key")
    p.add_argument("--hosts", default="localhost,127.0.0.1", metavar="H1,H2",
                   help="host names and IP addresses the processes are reached at (default localhost,127.0.0.1)")
    p.add_argument("--actors", metavar="N1,N2",
                   help="also a certificate actor-<N> per actor name, which may publish under its own name only")
    p.add_argument("--owner", type=int, metavar="UID",
                   help="give the folder and its files to this user (as root: e.g. 10001, the image's user, "
                        "for a folder that containers mount)")
    p.set_defaults(func=cmd_certs)

    p = sub.add_parser("inspect", help="channels, counts, time range and sequence gaps of an MCAP log")
    p.add_argument("file", help="an .mcap file or a run folder")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("collect", help="record expert episodes (an imitation dataset) with parallel actors")
    p.add_argument("expert", nargs="?", help="a PPO checkpoint: its .json file or a checkpoints folder")
    p.add_argument("--controller", metavar="NAME",
                   help="instead of a checkpoint, one of zforce's own controllers: pursuit (pure pursuit "
                        "on the track, for --env zforce/CarRacing-v0)")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Reacher-v5 or zforce/CarRacing-v0")
    p.add_argument("--episodes", type=int, required=True, help="number of finished episodes to record")
    p.add_argument("--out", required=True, help="the dataset, an .mcap file")
    p.add_argument("--actors", type=int, default=2, help="actor processes (default 2)")
    p.add_argument("--envs-per-actor", type=int, default=4, help="environments per actor (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the policy's mean")
    p.add_argument("--obs", choices=["state", "pixels"], default="state",
                   help="what to record as observations: state vectors, or rendered RGB frames (the expert "
                        "acts on the state either way; pixels need MUJOCO_GL=egl or osmesa without a display)")
    p.add_argument("--image-size", type=int, default=64, help="frame size for --obs pixels (default 64)")
    p.add_argument("--max-episode-steps", type=int, default=0,
                   help="cut episodes at this many steps (default 0: the environment's own limit)")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("plot", help="test return and loss curves of runs (MCAP logs) to PNG")
    p.add_argument("runs", nargs="+", help="run folders or .mcap files (several are overlaid)")
    p.add_argument("--out", default="curves.png", help="the PNG to write (default curves.png)")
    p.add_argument("--label", action="append", default=[], help="a label per run (default: learner.method)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("trace", help="the auxiliary cost per step of an episode (subgoal signal) to PNG")
    p.add_argument("checkpoint", help="a latent-model checkpoint (.json) or a run's checkpoints folder")
    p.add_argument("data", nargs="?", help="a dataset or run log (.mcap or folder) holding the episode")
    p.add_argument("--episode", type=int, default=0, help="which finished episode (default 0)")
    p.add_argument("--out", default="trace.png")
    p.add_argument("--subgoals", metavar="EXPERT", help="BabyAI: play --episodes test episodes with this expert, "
                   "mark the subgoal events and test whether sharp drops of the aux cost follow them")
    p.add_argument("--episodes", type=int, default=50, help="with --subgoals: how many episodes (default 50)")
    p.add_argument("--seed", type=int, default=0, help="with --subgoals: the first episode's seed")
    p.add_argument("--room-size", type=int, default=None, help="with --subgoals: BabyAI's room size (default 15)")
    p.set_defaults(func=cmd_trace)

    p = sub.add_parser("rollout", help="open-loop frame predictions of a pixel model beside the real frames, to PNG")
    p.add_argument("checkpoint", help="a latent or recurrent-decoder checkpoint (.json) or a checkpoints folder")
    p.add_argument("--data", required=True, help="a pixel dataset or run log (.mcap or folder) holding the episode")
    p.add_argument("--episode", type=int, default=0, help="which finished episode (default 0)")
    p.add_argument("--start", type=int, default=100, help="the last real frame read; predictions follow it (default 100)")
    p.add_argument("--context", type=int, default=5, help="real frames read before it (default 5)")
    p.add_argument("--steps", type=int, default=15, help="open-loop steps (default 15)")
    p.add_argument("--scale", type=int, default=1, help="pixels per frame pixel in the strip (default 1)")
    p.add_argument("--seed", type=int, default=0, help="the latent model's prior samples")
    p.add_argument("--out", default="strip.png")
    p.set_defaults(func=cmd_rollout)

    p = sub.add_parser("replay", help="republish an MCAP log onto the bus")
    p.add_argument("file", help="an .mcap file or a run folder")
    p.add_argument("--topic", action="append", default=[], metavar="PATTERN",
                   help="key expression to replay, e.g. 'zforce/*/traj/**' (repeatable; default all)")
    p.add_argument("--start", type=float, help="seconds from the log's start")
    p.add_argument("--end", type=float, help="seconds from the log's start")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast)")
    p.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--run", help="republish under this run name instead of the recorded one")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--mode", choices=["peer", "client"], help="Zenoh session mode (default peer; client with --tls)")
    _security_args(p)
    p.add_argument("--tls-role", default="actor", metavar="ROLE",
                   help="with --tls, the certificate to publish with (default actor: traj, episodes, actor stats)")
    p.set_defaults(func=cmd_replay)
    return parser


def check_gl_backend() -> None:
    """MUJOCO_GL=osmesa with a torch that ships triton (the CUDA builds) is a segfault, not an
    error: ``import mujoco`` loads OSMesa and with it Mesa's LLVM, and triton's own LLVM then
    crashes on import (torch imports it with the first optimiser). Seen in the CUDA image; refuse
    it in one line instead, before either is imported."""
    import importlib.util

    if os.environ.get("MUJOCO_GL", "").strip().lower() == "osmesa" and importlib.util.find_spec("triton"):
        raise ConfigError("MUJOCO_GL=osmesa beside triton (a CUDA build of torch) crashes the process "
                          "(two LLVMs in one process): use MUJOCO_GL=egl")


def main(argv: list[str] | None = None) -> int:
    from zforce.common.bus import BusOpenError, BusSecurityError

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        check_gl_backend()
        return args.func(args)
    except BusSecurityError as exc:
        print(f"zforce: {exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"zforce: bad config: {exc}", file=sys.stderr)
        return 2
    except BusOpenError as exc:
        print(f"zforce: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
