"""Each role started on its own, as a user spreading a run over machines would, on 127.0.0.1;
then ``zforce replay`` of that run's log into fresh recorders.

One run (router, learner, recorder, two actors that stop by themselves) is made once for the
module; the replay tests read its MCAP. Every process is started here and stopped in ``finally``.
"""

from __future__ import annotations

import collections
import subprocess
import time

import msgpack
import pytest

from zforce.common.recording import RunLog, read_log, summarize
from tests.helpers import final_actor_stats, free_port, kill_group, ledger, run_zforce, start_zforce, stop, wait_for

pytestmark = pytest.mark.timeout(240)

TRAJ = "zforce/*/traj/**"
ACTORS = {"a7.0": 11, "a8.0": 12}  # name -> seed


def wait_for_line(process: subprocess.Popen, log_path, needle: str, timeout: float = 90) -> None:
    def ready():
        if process.poll() is not None:
            raise AssertionError(f"exited with {process.returncode} before {needle!r}:\n{log_path.read_text()}")
        return needle in log_path.read_text()

    wait_for(ready, timeout, f"{needle!r} in {log_path.name}")


def stop_clean(process: subprocess.Popen, log_path, timeout: float = 60) -> None:
    code = stop(process, timeout)
    assert code == 0, f"{log_path.name} exited with {code}:\n{log_path.read_text()[-3000:]}"


def traj_payloads(path, topics=(TRAJ,), **window) -> collections.Counter:
    return collections.Counter(m.payload for m in read_log(path, topics=list(topics), **window))


@pytest.fixture(scope="module")
def spread_run(tmp_path_factory):
    """A run with every role its own process: router, learner, recorder, two actors."""
    base = tmp_path_factory.mktemp("spread")
    run_dir = base / "run"
    logs = base / "logs"
    logs.mkdir()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started: list[subprocess.Popen] = []

    def start(name: str, *args: str) -> tuple[subprocess.Popen, object]:
        log_path = logs / f"{name}.log"
        process = start_zforce(*args, log_path=log_path)
        started.append(process)
        return process, log_path

    try:
        router, router_log = start("router", "router", "--listen", endpoint)
        wait_for_line(router, router_log, "zforce router listening")
        learner, learner_log = start("learner", "learner", "debug", "--run-dir", str(run_dir),
                                     "--connect", endpoint)
        wait_for_line(learner, learner_log, "learner up")
        recorder, recorder_log = start("recorder", "record", "debug", "--run-dir", str(run_dir),
                                       "--connect", endpoint)
        wait_for_line(recorder, recorder_log, "recorder up")
        actors = {name: start(name, "actor", "debug", "--connect", endpoint, "--name", name,
                              "--seed", str(seed), "--set", "actor.max_env_steps=2000")
                  for name, seed in ACTORS.items()}
        for name, (process, log_path) in actors.items():  # they stop by themselves
            try:
                code = process.wait(150)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"{name} did not stop by itself:\n{log_path.read_text()[-3000:]}")
            assert code == 0, f"{name} exited with {code}:\n{log_path.read_text()[-3000:]}"
        stop_clean(learner, learner_log)
        stop_clean(recorder, recorder_log)
        stop_clean(router, router_log)
    finally:
        for process in started:
            if process.poll() is None:
                kill_group(process)
    return run_dir


# ----------------------------------------------------------------------------- the spread run
def test_roles_run_separately_and_every_chunk_is_recorded_and_accounted(spread_run):
    run_dir = spread_run
    summary = summarize(run_dir)
    assert not summary["truncated"]
    assert set(summary["actors"]) == set(ACTORS)
    book = ledger(run_dir)
    assert book["version"] > 0 and book["updates"] > 0
    assert book["rejected"] == {}
    assert set(book["actors"]) == set(ACTORS)
    finals = final_actor_stats(run_dir)
    for actor, info in summary["actors"].items():
        assert info["first_seq"] == 0 and info["missing_seq"] == [] and info["duplicate_seq"] == [], info
        assert info["steps"] >= 2000
        recorded = {msgpack.unpackb(m.payload)["seq"] for m in read_log(run_dir, topics=[f"zforce/debug/traj/{actor}"])}
        assert recorded == set(range(info["last_seq"] + 1))
        if actor in finals:  # the final stats message (sent with DROP) says how many it published
            assert finals[actor]["actor/chunks_published"] == info["chunks"]
        outcomes = book["actors"][actor]
        assert set(outcomes) == {"consumed", "stale", "overflow", "pending"}
        accounted = [seq for seqs in outcomes.values() for seq in seqs]
        assert len(accounted) == len(set(accounted)), "a seq with two outcomes"
        assert set(accounted) == recorded, actor
        assert outcomes["consumed"], actor
    # The learner's weights went out and were recorded, with rising versions.
    versions = [msgpack.unpackb(m.payload)["version"] for m in read_log(run_dir, topics=["zforce/*/weights/policy"])]
    assert versions == sorted(versions) and versions[-1] == book["version"]
    # Every role joined the bus (liveliness tokens, recorded as alive messages).
    channels = summary["channels"]
    for key in ("alive/learner/0", "alive/recorder/0", "alive/actor/a7.0", "alive/actor/a8.0"):
        assert f"zforce/debug/{key}" in channels


# ----------------------------------------------------------------------------- replay
def record_replay(tmp_path, replay_args: list[str], recorder_set: list[str] = ()) -> tuple:
    """A fresh recorder listening on 127.0.0.1, ``zforce replay`` into it, recorder stopped."""
    run_dir = tmp_path / "replayed"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log_path = tmp_path / "recorder.log"
    extra = [a for s in recorder_set for a in ("--set", s)]
    recorder = start_zforce("record", "debug", "--run-dir", str(run_dir), "--listen", endpoint, *extra,
                            log_path=log_path)
    try:
        wait_for_line(recorder, log_path, "recorder up")
        result = run_zforce("replay", *replay_args, "--connect", endpoint, timeout=120)
        assert result.returncode == 0, result.stdout + result.stderr
        stop_clean(recorder, log_path)
    finally:
        if recorder.poll() is None:
            kill_group(recorder)
    return run_dir, result


def test_fast_replay_reproduces_every_trajectory_payload(spread_run, tmp_path):
    original = traj_payloads(spread_run)
    assert sum(original.values()) > 20
    run_dir, result = record_replay(tmp_path, [str(spread_run / "log-000.mcap"), "--fast", "--topic", TRAJ])
    assert f"zforce replay: {sum(original.values())} messages" in result.stdout
    again = traj_payloads(run_dir)
    assert again == original  # the same bytes, the same number of times
    assert summarize(run_dir)["actors"].keys() == set(ACTORS)
    # Only trajectories were replayed: nothing else under the recorded run's keys came back,
    # apart from the new recorder's own stats and token.
    kinds = {m.key.split("/")[2] for m in read_log(run_dir) if not m.key.startswith("zforce/debug/traj/")}
    assert kinds <= {"stats", "alive"}
    assert not any(k.startswith("zforce/debug/stats/learner") or k.startswith("zforce/debug/episodes")
                   for k in summarize(run_dir)["channels"])


def test_windowed_replay_under_another_run_name(spread_run, tmp_path):
    log_file = spread_run / "log-000.mcap"
    first_ns = next(iter(read_log(log_file))).log_time_ns
    times = [m.log_time_ns for m in read_log(log_file, topics=[TRAJ])]
    t_a, t_b = min(times), max(times)
    span = (t_b - t_a) / 1e9
    start = round((t_a - first_ns) / 1e9 + 0.2 * span, 3)
    end = round(start + 0.5 * span, 3)
    window = dict(start_ns=first_ns + int(start * 1e9), end_ns=first_ns + int(end * 1e9))
    expected = traj_payloads(log_file, **window)
    assert 0 < sum(expected.values()) < len(times)

    run_dir, result = record_replay(
        tmp_path, [str(spread_run), "--topic", TRAJ, "--start", str(start), "--end", str(end),
                   "--rate", "4", "--run", "replayed"], recorder_set=["name=replayed"])
    messages = list(read_log(run_dir, topics=[TRAJ]))
    assert {m.key.split("/")[1] for m in messages} == {"replayed"}
    assert {m.key.rsplit("/", 1)[1] for m in messages} <= set(ACTORS)
    got = collections.Counter(m.payload for m in messages)
    assert got == expected  # exactly the window: a strict subset of the log
    assert sum(got.values()) < len(times)
    assert set(got) < set(traj_payloads(log_file))


def test_rate_4_paces_a_window(spread_run, tmp_path):
    """A log with one real trajectory payload every 0.1 s for 12 s; the window [2 s, 10 s)
    holds 80 of them spread over 7.9 s, which at --rate 4 go out over about 2 s."""
    payloads = [m.payload for m in read_log(spread_run, topics=[TRAJ])][:120]
    assert len(payloads) == 120
    base = time.time_ns() - 60 * 10**9
    source = tmp_path / "paced"
    with RunLog(source, config=None) as run_log:
        for i, payload in enumerate(payloads):
            t = base + i * 10**8
            run_log.write(f"zforce/debug/traj/{msgpack.unpackb(payload)['actor']}", payload,
                          log_time_ns=t, publish_time_ns=t)
    expected = collections.Counter(payloads[20:100])

    run_dir, result = record_replay(tmp_path, [str(source), "--topic", TRAJ, "--start", "2",
                                               "--end", "10", "--rate", "4"])
    messages = list(read_log(run_dir, topics=[TRAJ]))
    assert collections.Counter(m.payload for m in messages) == expected
    expected_s = 7.9 / 4
    spread = (max(m.log_time_ns for m in messages) - min(m.log_time_ns for m in messages)) / 1e9
    assert 0.5 * expected_s <= spread <= 2 * expected_s + 1.5, (spread, expected_s)
    took = float(result.stdout.split(" messages in ")[1].split(" s")[0])
    assert 0.9 * expected_s <= took <= 2 * expected_s + 1.5, (took, expected_s)


def test_fast_is_much_faster_than_paced(spread_run, tmp_path):
    """--fast ignores the recorded times: a paced replay at rate 1 would take the log's span."""
    times = [m.log_time_ns for m in read_log(spread_run, topics=[TRAJ])]
    span = (max(times) - min(times)) / 1e9
    result = run_zforce("replay", str(spread_run), "--fast", "--topic", TRAJ, "--listen",
                        f"tcp/127.0.0.1:{free_port()}", timeout=120)
    assert result.returncode == 0, result.stderr
    took = float(result.stdout.split(" messages in ")[1].split(" s")[0])
    assert took < max(0.5, span / 2), (took, span)


@pytest.mark.parametrize("args, needle", [
    (["--rate", "0"], "--rate"),
    (["--rate", "-2"], "--rate"),
    (["--rate", "nan"], "--rate"),
    (["--start", "5", "--end", "2"], "--end"),
    (["--start", "-1"], "--start"),
    (["--run", "a/b"], "--run"),
])
def test_replay_refuses_bad_options(spread_run, args, needle):
    result = run_zforce("replay", str(spread_run / "log-000.mcap"), *args, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert needle in result.stderr and "Traceback" not in result.stderr


def test_replay_refuses_a_missing_file(tmp_path):
    result = run_zforce("replay", str(tmp_path / "nothing.mcap"), "--fast", timeout=60)
    assert result.returncode == 2 and "no such file" in result.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    result = run_zforce("replay", str(empty), "--fast", timeout=60)
    assert result.returncode == 2 and "no .mcap" in result.stderr


def test_replay_says_when_nothing_matches(spread_run):
    result = run_zforce("replay", str(spread_run), "--fast", "--topic", "zforce/*/nothing/**",
                        "--listen", f"tcp/127.0.0.1:{free_port()}", timeout=60)
    assert result.returncode == 1
    assert "zforce replay: 0 messages" in result.stdout and "no message matched" in result.stderr
