"""Tests for the wire protocol (common/protocol.py): round trips, and strict rejection of
everything else with a ProtocolError carrying a specific ``reason``."""

from __future__ import annotations

import dataclasses
import hashlib
import random

import msgpack
import numpy as np
import pytest

from zforce.common import protocol
from zforce.common.protocol import (
    EpisodeSummary,
    ProtocolError,
    Stats,
    TrajectoryChunk,
    Weights,
    check_chunk_against_space,
    decode,
    encode,
    pack_array,
    unpack_array,
)

T = 5
OBS_DIM = 3
ACT_DIM = 2
NQ, NV = 4, 3


# ----------------------------------------------------------------------------------- helpers
def make_chunk(*, optional: bool = True, steps: int = T, terminal: bool = True, seed: int = 0,
               **overrides) -> TrajectoryChunk:
    rng = np.random.default_rng(seed)
    terminated = np.zeros(steps, dtype=bool)
    terminated[-1] = terminal
    fields = dict(
        actor="actor-0.run-abc123", seq=7, env_index=1, episode=3, t0=40, policy_version=12,
        behaviour="mpc", env_id="HalfCheetah-v5",
        obs=rng.standard_normal((steps + 1, OBS_DIM)).astype(np.float32),
        actions=rng.uniform(-1, 1, (steps, ACT_DIM)).astype(np.float32),
        rewards=rng.standard_normal(steps).astype(np.float32),
        terminated=terminated,
        truncated=np.zeros(steps, dtype=bool),
        time_ns=1_700_000_000_123_456_789,
    )
    if optional:
        fields.update(
            logp=rng.standard_normal(steps).astype(np.float32),
            qpos=rng.standard_normal((steps + 1, NQ)),
            qvel=rng.standard_normal((steps + 1, NV)),
        )
    fields.update(overrides)
    return TrajectoryChunk(**fields)


def make_episode(**overrides) -> EpisodeSummary:
    fields = dict(actor="actor-1.7", env_index=0, episode=9, episode_return=-12.5, length=1000,
                  behaviour="ppo", policy_version=4, env_id="Hopper-v5", time_ns=123)
    fields.update(overrides)
    return EpisodeSummary(**fields)


def make_weights(data: bytes = b"\x00\x01safetensors-bytes\xff" * 10, **overrides) -> Weights:
    fields = dict(name="model", version=42, sha256=hashlib.sha256(data).hexdigest(), data=data,
                  config={"hidden": 256, "latent": 16, "layers": [128, 128], "act": "elu",
                          "nested": {"beta": 0.5}},
                  time_ns=99)
    fields.update(overrides)
    return Weights(**fields)


def make_stats(**overrides) -> Stats:
    fields = dict(role="actor", id="actor-0.1",
                  metrics={"rate/env_steps_per_s": 1234.5, "count/chunks": 17,
                           "state/behaviour": "mpc", "flag/ok": True, "last/error": None},
                  time_ns=5)
    fields.update(overrides)
    return Stats(**fields)


def body_of(message) -> dict:
    """The msgpack map that ``encode`` produces, for tampering with."""
    return msgpack.unpackb(encode(message), raw=False)


def pack(body) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def expect_reason(payload: bytes, reason: str, **kwargs) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode(payload, **kwargs)
    assert type(info.value) is ProtocolError
    assert info.value.reason == reason, str(info.value)
    return info.value


def assert_messages_equal(got, want) -> None:
    assert type(got) is type(want)
    for field in dataclasses.fields(want):
        a, b = getattr(got, field.name), getattr(want, field.name)
        if isinstance(b, np.ndarray):
            assert isinstance(a, np.ndarray), field.name
            assert a.dtype == b.dtype, (field.name, a.dtype, b.dtype)
            assert a.shape == b.shape, field.name
            assert np.array_equal(a, b), field.name
        else:
            assert a == b, (field.name, a, b)
            assert type(a) is type(b), (field.name, type(a), type(b))


def decode_or_protocol_error(payload: bytes):
    """Decode; a ProtocolError is a fine outcome, anything else escaping is a bug."""
    try:
        message = decode(payload)
    except ProtocolError as exc:
        assert isinstance(exc.reason, str) and exc.reason
        return None
    except BaseException as exc:  # pragma: no cover - reported as a failure
        pytest.fail(f"{type(exc).__name__} escaped decode for payload {payload[:80]!r}: {exc}")
    assert isinstance(message, (TrajectoryChunk, EpisodeSummary, Weights, Stats))
    return message


# ----------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("optional", [True, False])
def test_traj_round_trip(optional):
    chunk = make_chunk(optional=optional)
    got = decode(encode(chunk))
    assert_messages_equal(got, chunk)
    assert got.kind == "traj"
    assert got.steps == T
    if not optional:
        assert got.logp is None and got.qpos is None and got.qvel is None


@pytest.mark.parametrize("which", ["logp", "qpos", "qvel"])
def test_traj_round_trip_each_optional_alone(which):
    full = make_chunk(optional=True)
    chunk = make_chunk(optional=False, **{which: getattr(full, which)})
    got = decode(encode(chunk))
    assert_messages_equal(got, chunk)


def test_traj_round_trip_other_dtypes_and_shapes():
    # uint8 image observations, float64 actions, a single step, scalar actions, truncation.
    obs = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3)
    chunk = make_chunk(optional=False, steps=1, obs=obs,
                       actions=np.array([0.25], dtype=np.float64),
                       rewards=np.array([1.0], dtype=np.float64),
                       terminated=np.array([False]), truncated=np.array([True]))
    got = decode(encode(chunk))
    assert_messages_equal(got, chunk)
    check_chunk_against_space(got, (4, 4, 3), ())


def test_traj_round_trip_not_terminal():
    chunk = make_chunk(terminal=False)
    assert_messages_equal(decode(encode(chunk)), chunk)


def test_episode_round_trip():
    episode = make_episode()
    assert_messages_equal(decode(encode(episode)), episode)


def test_episode_integer_return_becomes_float():
    body = body_of(make_episode())
    body["episode_return"] = 7
    got = decode(pack(body))
    assert got.episode_return == 7.0 and type(got.episode_return) is float


def test_weights_round_trip():
    weights = make_weights()
    got = decode(encode(weights))
    assert_messages_equal(got, weights)
    assert got.sha256 == hashlib.sha256(got.data).hexdigest()


def test_weights_round_trip_empty_data():
    weights = make_weights(data=b"", config={})
    assert_messages_equal(decode(encode(weights)), weights)


def test_stats_round_trip():
    stats = make_stats()
    assert_messages_equal(decode(encode(stats)), stats)


def test_stats_round_trip_max_entries():
    metrics = {f"m/{i}": float(i) for i in range(protocol.MAX_STATS_ENTRIES)}
    stats = make_stats(metrics=metrics)
    assert_messages_equal(decode(encode(stats)), stats)


def test_encode_fills_time_ns_when_zero():
    stats = make_stats(time_ns=0)
    got = decode(encode(stats))
    assert got.time_ns > 0


@pytest.mark.parametrize("payload_type", [bytearray, memoryview])
def test_decode_accepts_bytes_like(payload_type):
    stats = make_stats()
    assert_messages_equal(decode(payload_type(encode(stats))), stats)


def test_envelope_has_version_and_kind():
    for message in (make_chunk(), make_episode(), make_weights(), make_stats()):
        body = body_of(message)
        assert body["v"] == protocol.VERSION
        assert body["kind"] == message.kind


# ----------------------------------------------------------------------------------- arrays
@pytest.mark.parametrize("dtype", ["float32", "float64", "int32", "int64", "uint8", "bool"])
def test_pack_unpack_array_all_dtypes(dtype):
    array = (np.arange(24).reshape(2, 3, 4) % 5).astype(dtype)
    obj = pack_array(array)
    assert obj["dtype"] == dtype and obj["shape"] == [2, 3, 4]
    assert isinstance(obj["data"], bytes)
    got = unpack_array(obj, "x")
    assert got.dtype == array.dtype and np.array_equal(got, array)


@pytest.mark.parametrize("dtype", [">f4", ">f8", ">i4", ">i8"])
def test_big_endian_input_is_sent_little_endian(dtype):
    array = np.array([[1.5, -2.0, 3.25], [1e6, -7.0, 0.0]]).astype(dtype)
    obj = pack_array(array)
    little = array.astype(array.dtype.newbyteorder("<"))
    assert obj["data"] == little.tobytes()
    assert obj["data"] != array.tobytes()  # the big-endian bytes did not travel as they were
    got = unpack_array(obj, "x")
    assert np.array_equal(got, array)
    assert got.dtype == np.dtype(dtype).newbyteorder("=")


def test_big_endian_chunk_round_trips():
    chunk = make_chunk(optional=True)
    be = dataclasses.replace(chunk, obs=chunk.obs.astype(">f4"), qpos=chunk.qpos.astype(">f8"))
    got = decode(encode(be))
    assert np.array_equal(got.obs, chunk.obs) and got.obs.dtype == np.float32
    assert np.array_equal(got.qpos, chunk.qpos) and got.qpos.dtype == np.float64


def test_pack_array_non_contiguous_is_c_order():
    array = np.arange(12, dtype=np.float32).reshape(3, 4).T  # Fortran-ordered view
    got = unpack_array(pack_array(array), "x")
    assert np.array_equal(got, array)


@pytest.mark.parametrize("dtype", [np.complex128, np.float16, np.int16, object])
def test_pack_array_unknown_dtype(dtype):
    with pytest.raises(ProtocolError) as info:
        pack_array(np.zeros(3, dtype=dtype))
    assert info.value.reason == "unknown_dtype"


def _unpack_reason(obj, **kwargs) -> str:
    with pytest.raises(ProtocolError) as info:
        unpack_array(obj, "x", **kwargs)
    return info.value.reason


def test_unpack_array_rejections():
    good = pack_array(np.zeros((2, 3), dtype=np.float32))
    assert _unpack_reason({**good, "shape": [2, 4]}) == "size_mismatch"
    assert _unpack_reason({**good, "data": good["data"][:-1]}) == "size_mismatch"
    assert _unpack_reason({**good, "dtype": "complex128"}) == "unknown_dtype"
    assert _unpack_reason({**good, "dtype": "object"}) == "unknown_dtype"
    assert _unpack_reason({**good, "dtype": 5}) == "unknown_dtype"
    assert _unpack_reason(good, dtype="float64") == "wrong_dtype"
    assert _unpack_reason(good, ndim=3) == "bad_shape"
    assert _unpack_reason({**good, "shape": [2, -3]}) == "bad_shape"
    assert _unpack_reason({**good, "shape": [2, 10**12]}) == "bad_shape"
    assert _unpack_reason({**good, "shape": [1, 1, 1, 1, 6]}) == "bad_shape"  # too many dims
    assert _unpack_reason({**good, "shape": [2.0, 3]}) == "bad_shape"
    assert _unpack_reason({**good, "shape": [True, 6]}) == "bad_shape"
    assert _unpack_reason({**good, "shape": "2x3"}) == "bad_shape"
    assert _unpack_reason({**good, "data": "not bytes"}) == "bad_array"
    assert _unpack_reason({**good, "extra": 1}) == "bad_array"
    assert _unpack_reason({"dtype": "float32", "shape": [2, 3]}) == "bad_array"
    assert _unpack_reason([1, 2, 3]) == "bad_array"


@pytest.mark.parametrize("shape", [[2 ** 22] * 4, [0, 2 ** 22, 2 ** 22, 2 ** 22],
                                   [2 ** 22, 2 ** 22, 0, 2 ** 22]])
def test_unpack_array_shape_product_overflow(shape):
    # 4 dims of 2**22 multiply to 2**88, which wraps to 0 in int64, and numpy refuses such a
    # shape even next to a 0 dim: each dim is within the per-dim cap, yet this must be a
    # ProtocolError (not numpy's ValueError from reshape).
    assert all(d <= protocol.MAX_CHUNK_STEPS * 64 for d in shape)
    obj = {"dtype": "float32", "shape": shape, "data": b""}
    assert _unpack_reason(obj) == "bad_shape"
    body = body_of(make_chunk())
    body["obs"] = obj
    expect_reason(pack(body), "bad_shape")


def test_unpack_array_empty_with_zero_dim():
    got = unpack_array({"dtype": "float32", "shape": [0, 1000, 3], "data": b""}, "x")
    assert got.shape == (0, 1000, 3) and got.dtype == np.float32


# ----------------------------------------------------------------------------------- envelope
def test_oversized_payload():
    payload = encode(make_chunk())
    expect_reason(payload, "oversized", max_bytes=len(payload) - 1)
    assert_messages_equal(decode(payload, max_bytes=len(payload)), make_chunk())


def test_not_bytes():
    for value in ("a string", 12, None, [1, 2]):
        expect_reason(value, "not_bytes")


def test_malformed_bytes():
    expect_reason(b"", "malformed")
    expect_reason(b"\xc1", "malformed")  # never-used msgpack byte
    expect_reason(encode(make_stats()) + b"\x00", "malformed")  # trailing data
    expect_reason(msgpack.packb(msgpack.ExtType(1, b"abc")), "malformed")


@pytest.mark.parametrize("value", [[1, 2], 5, "traj", b"bytes", None, 1.5])
def test_non_map_payload(value):
    expect_reason(pack(value), "malformed")


@pytest.mark.parametrize("version", [0, 2, -1, "1", 1.0, True, None, [1], {"a": 1}])
def test_bad_version(version):
    body = body_of(make_stats())
    body["v"] = version
    expect_reason(pack(body), "bad_version")


def test_missing_version():
    body = body_of(make_stats())
    del body["v"]
    expect_reason(pack(body), "bad_version")


@pytest.mark.parametrize("kind", ["nope", "TRAJ", "", None, 3, [1], {"a": 1}, b"traj"])
def test_unknown_kind(kind):
    body = body_of(make_stats())
    body["kind"] = kind
    expect_reason(pack(body), "unknown_kind")


def test_missing_kind():
    body = body_of(make_stats())
    del body["kind"]
    expect_reason(pack(body), "unknown_kind")


# ----------------------------------------------------------------------------------- traj
TRAJ_REQUIRED = ["actor", "seq", "env_index", "episode", "t0", "policy_version", "behaviour",
                 "env_id", "obs", "actions", "rewards", "terminated", "truncated", "time_ns"]


@pytest.mark.parametrize("name", TRAJ_REQUIRED)
def test_traj_missing_field(name):
    body = body_of(make_chunk())
    del body[name]
    expect_reason(pack(body), "missing_field")


@pytest.mark.parametrize("name,value", [
    ("seq", "7"), ("seq", -1), ("seq", True), ("seq", 7.0), ("seq", None),
    ("episode", -3), ("t0", False), ("env_index", [1]), ("policy_version", -1),
    ("time_ns", "now"), ("actor", 5), ("actor", "x" * (protocol.MAX_STR + 1)),
    ("behaviour", None), ("env_id", b"bytes"),
])
def test_traj_bad_field(name, value):
    body = body_of(make_chunk())
    body[name] = value
    expect_reason(pack(body), "bad_field")


def test_traj_max_length_string_accepted():
    chunk = make_chunk(actor="a" * protocol.MAX_STR)
    assert_messages_equal(decode(encode(chunk)), chunk)


@pytest.mark.parametrize("name", ["obs", "actions", "rewards", "terminated", "logp", "qpos"])
def test_traj_array_not_an_array_map(name):
    body = body_of(make_chunk())
    body[name] = [1.0, 2.0]
    expect_reason(pack(body), "bad_array")


def _tampered(name: str, array: np.ndarray, **kwargs) -> bytes:
    chunk = make_chunk(**kwargs)
    body = body_of(chunk)
    body[name] = pack_array(array)
    return pack(body)


def test_traj_obs_with_t_rows():
    expect_reason(_tampered("obs", np.zeros((T, OBS_DIM), np.float32)), "bad_shape")


def test_traj_obs_with_t_plus_2_rows():
    expect_reason(_tampered("obs", np.zeros((T + 2, OBS_DIM), np.float32)), "bad_shape")


@pytest.mark.parametrize("rows", [T - 1, T + 1])
def test_traj_actions_wrong_length(rows):
    expect_reason(_tampered("actions", np.zeros((rows, ACT_DIM), np.float32)), "bad_shape")


@pytest.mark.parametrize("name,array", [
    ("terminated", np.zeros(T + 1, bool)), ("truncated", np.zeros(T - 1, bool)),
    ("logp", np.zeros(T + 1, np.float32)), ("qpos", np.zeros((T, NQ))),
    ("qvel", np.zeros((T + 2, NV))),
])
def test_traj_other_arrays_wrong_length(name, array):
    expect_reason(_tampered(name, array), "bad_shape")


@pytest.mark.parametrize("name,array", [
    ("obs", np.float32(1.0).reshape(())),        # 0-d
    ("actions", np.float32(1.0).reshape(())),
    ("rewards", np.zeros((T, 1), np.float32)),   # 2-d rewards
    ("rewards", np.zeros(0, np.float32)),        # empty chunk
    ("terminated", np.zeros((T, 2), bool)),
    ("logp", np.zeros((T, 1), np.float32)),
    ("qpos", np.zeros(T + 1)),
    ("qvel", np.zeros((T + 1, NV, 1))),
])
def test_traj_wrong_ndim(name, array):
    expect_reason(_tampered(name, array), "bad_shape")


def test_traj_too_many_steps():
    steps = protocol.MAX_CHUNK_STEPS + 1
    body = body_of(make_chunk(optional=False))
    body["rewards"] = pack_array(np.zeros(steps, np.float32))
    expect_reason(pack(body), "bad_shape")


@pytest.mark.parametrize("name,array", [
    ("terminated", np.zeros(T, np.uint8)), ("truncated", np.zeros(T, np.float32)),
    ("obs", np.zeros((T + 1, OBS_DIM), np.int64)), ("obs", np.zeros((T + 1, OBS_DIM), bool)),
    ("actions", np.zeros((T, ACT_DIM), np.int32)), ("rewards", np.zeros(T, bool)),
    ("logp", np.zeros(T, np.int64)), ("qpos", np.zeros((T + 1, NQ), np.int64)),
    ("qvel", np.zeros((T + 1, NV), np.uint8)),
])
def test_traj_wrong_dtype(name, array):
    expect_reason(_tampered(name, array), "wrong_dtype")


def test_traj_unknown_dtype_in_array():
    for dtype in ("complex128", "object", "float16", "<f4", ""):
        body = body_of(make_chunk())
        body["obs"]["dtype"] = dtype
        expect_reason(pack(body), "unknown_dtype")


def test_traj_size_mismatch():
    body = body_of(make_chunk())
    body["obs"]["data"] = body["obs"]["data"][:-4]
    expect_reason(pack(body), "size_mismatch")
    body = body_of(make_chunk())
    body["actions"]["shape"] = [T, ACT_DIM + 1]
    expect_reason(pack(body), "size_mismatch")


@pytest.mark.parametrize("shape", [[T + 1, -OBS_DIM], [-(T + 1), OBS_DIM], [10**9, 10**9],
                                   [2**63, 1], [T + 1, OBS_DIM, 1, 1, 1], [T + 1, "3"]])
def test_traj_absurd_dims(shape):
    body = body_of(make_chunk())
    body["obs"]["shape"] = shape
    expect_reason(pack(body), "bad_shape")


def test_traj_nan_reward():
    chunk = make_chunk()
    chunk.rewards[2] = np.nan
    expect_reason(encode(chunk), "nonfinite_reward")


def test_traj_inf_reward():
    chunk = make_chunk()
    chunk.rewards[0] = -np.inf
    expect_reason(encode(chunk), "nonfinite_reward")


@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan])
def test_traj_nonfinite_obs(value):
    chunk = make_chunk()
    chunk.obs[T, 1] = value
    expect_reason(encode(chunk), "nonfinite_obs")


@pytest.mark.parametrize("name", ["actions", "logp", "qpos", "qvel"])
def test_traj_nonfinite_other(name):
    chunk = make_chunk()
    getattr(chunk, name).flat[0] = np.nan
    expect_reason(encode(chunk), f"nonfinite_{name}")


@pytest.mark.parametrize("name", ["terminated", "truncated"])
def test_traj_flag_before_last_step(name):
    chunk = make_chunk(terminal=False)
    getattr(chunk, name)[T // 2] = True
    expect_reason(encode(chunk), "bad_field")


def test_traj_flag_on_last_step_ok():
    chunk = make_chunk(terminal=True)
    chunk.truncated[-1] = True
    assert_messages_equal(decode(encode(chunk)), chunk)


def test_check_chunk_against_space():
    chunk = decode(encode(make_chunk()))
    check_chunk_against_space(chunk, (OBS_DIM,), (ACT_DIM,))
    check_chunk_against_space(chunk, [OBS_DIM], [ACT_DIM])  # lists work too
    for obs_shape in [(OBS_DIM + 1,), (), (OBS_DIM, 1), (1, OBS_DIM)]:
        with pytest.raises(ProtocolError) as info:
            check_chunk_against_space(chunk, obs_shape, (ACT_DIM,))
        assert info.value.reason == "wrong_obs_shape"
    for act_shape in [(ACT_DIM - 1,), (), (ACT_DIM, 1)]:
        with pytest.raises(ProtocolError) as info:
            check_chunk_against_space(chunk, (OBS_DIM,), act_shape)
        assert info.value.reason == "wrong_action_shape"
    nq, nv = chunk.qpos.shape[1], chunk.qvel.shape[1]
    check_chunk_against_space(chunk, (OBS_DIM,), (ACT_DIM,), sim_sizes=(nq, nv))
    for sizes in [(nq + 1, nv), (nq, nv - 1)]:
        with pytest.raises(ProtocolError) as info:
            check_chunk_against_space(chunk, (OBS_DIM,), (ACT_DIM,), sim_sizes=sizes)
        assert info.value.reason == "wrong_state_shape"
    bare = decode(encode(make_chunk(optional=False)))   # no states recorded: nothing to check
    check_chunk_against_space(bare, (OBS_DIM,), (ACT_DIM,), sim_sizes=(nq + 1, nv + 1))


# ----------------------------------------------------------------------------------- episode
EPISODE_REQUIRED = ["actor", "env_index", "episode", "episode_return", "length", "behaviour",
                    "policy_version", "env_id", "time_ns"]


@pytest.mark.parametrize("name", EPISODE_REQUIRED)
def test_episode_missing_field(name):
    body = body_of(make_episode())
    del body[name]
    expect_reason(pack(body), "missing_field")


@pytest.mark.parametrize("name,value", [
    ("length", -1), ("length", "1000"), ("length", True), ("episode", 1.5),
    ("episode_return", "1.0"), ("episode_return", True), ("episode_return", None),
    ("actor", 1), ("env_id", None), ("policy_version", -2),
])
def test_episode_bad_field(name, value):
    body = body_of(make_episode())
    body[name] = value
    expect_reason(pack(body), "bad_field")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_episode_nonfinite_return(value):
    expect_reason(encode(make_episode(episode_return=value)), "nonfinite_reward")


# ----------------------------------------------------------------------------------- weights
def test_weights_bad_digest():
    weights = make_weights()
    expect_reason(encode(dataclasses.replace(weights, sha256="0" * 64)), "bad_digest")
    expect_reason(encode(dataclasses.replace(weights, sha256=weights.sha256.upper())), "bad_digest")
    tampered = dataclasses.replace(weights, data=weights.data[:-1] + b"\x00")
    expect_reason(encode(tampered), "bad_digest")


@pytest.mark.parametrize("name", ["name", "version", "sha256", "data", "config", "time_ns"])
def test_weights_missing_field(name):
    body = body_of(make_weights())
    del body[name]
    expect_reason(pack(body), "missing_field")


@pytest.mark.parametrize("name,value", [
    ("data", "a string"), ("sha256", 5), ("version", -1), ("version", "42"), ("version", True),
    ("config", [1, 2]), ("name", None),
])
def test_weights_bad_field(name, value):
    body = body_of(make_weights())
    body[name] = value
    expect_reason(pack(body), "bad_field")


# ----------------------------------------------------------------------------------- stats
@pytest.mark.parametrize("value", [{"a": 1}, [1, 2], b"bytes"])
def test_stats_non_scalar_value(value):
    expect_reason(encode(make_stats(metrics={"ok": 1, "nested": value})), "bad_field")


def test_stats_bad_metric_name():
    expect_reason(encode(make_stats(metrics={"x" * (protocol.MAX_STR + 1): 1})), "bad_field")
    expect_reason(encode(make_stats(metrics={b"bytes-key": 1})), "bad_field")


def test_stats_too_many_entries():
    metrics = {f"m/{i}": i for i in range(protocol.MAX_STATS_ENTRIES + 1)}
    expect_reason(encode(make_stats(metrics=metrics)), "oversized")


def test_stats_far_too_many_entries():
    metrics = {f"m/{i}": i for i in range(protocol.MAX_STATS_ENTRIES * 4)}
    err = expect_reason_any(encode(make_stats(metrics=metrics)))
    assert err.reason in ("oversized", "malformed")


@pytest.mark.parametrize("name,value", [("metrics", [1]), ("metrics", None), ("role", 1),
                                        ("id", None), ("time_ns", -5)])
def test_stats_bad_field(name, value):
    body = body_of(make_stats())
    body[name] = value
    expect_reason(pack(body), "bad_field")


@pytest.mark.parametrize("name", ["role", "id", "metrics", "time_ns"])
def test_stats_missing_field(name):
    body = body_of(make_stats())
    del body[name]
    expect_reason(pack(body), "missing_field")


def expect_reason_any(payload: bytes) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode(payload)
    assert type(info.value) is ProtocolError
    return info.value


# ----------------------------------------------------------------------------------- fuzzing
def test_every_prefix_of_a_chunk_is_rejected():
    payload = encode(make_chunk())
    for end in range(len(payload)):
        err = expect_reason_any(payload[:end])
        assert err.reason == "malformed", (end, err)


@pytest.mark.parametrize("message", [make_episode(), make_weights(), make_stats()],
                         ids=["episode", "weights", "stats"])
def test_every_prefix_of_other_kinds_is_rejected(message):
    payload = encode(message)
    for end in range(len(payload)):
        assert expect_reason_any(payload[:end]).reason == "malformed"


def test_random_bytes_never_escape():
    rng = random.Random(1234)
    for _ in range(4000):
        length = rng.choice([rng.randrange(0, 8), rng.randrange(0, 64), rng.randrange(0, 2048)])
        payload = bytes(rng.getrandbits(8) for _ in range(length))
        decode_or_protocol_error(payload)


def test_random_bytes_starting_with_a_map_never_escape():
    # Start with a fixmap/map16 header so msgpack gets further into parsing.
    rng = random.Random(99)
    for _ in range(2000):
        head = bytes([rng.choice([0x80 | rng.randrange(16), 0xDE, 0xDF])])
        payload = head + bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 300)))
        decode_or_protocol_error(payload)


def _mutations(payload: bytes, rng: random.Random, count: int):
    for _ in range(count):
        data = bytearray(payload)
        op = rng.randrange(5)
        if op == 0:  # flip one bit
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
        elif op == 1:  # several random bytes
            for _ in range(rng.randrange(1, 8)):
                data[rng.randrange(len(data))] = rng.getrandbits(8)
        elif op == 2:  # delete a slice
            i = rng.randrange(len(data))
            del data[i:i + rng.randrange(1, 16)]
        elif op == 3:  # insert random bytes
            i = rng.randrange(len(data) + 1)
            data[i:i] = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 16)))
        else:  # duplicate a slice
            i = rng.randrange(len(data))
            j = min(len(data), i + rng.randrange(1, 32))
            data[i:i] = data[i:j]
        yield bytes(data)


def test_mutated_chunks_never_escape():
    rng = random.Random(7)
    payload = encode(make_chunk())
    decoded = 0
    for mutated in _mutations(payload, rng, 4000):
        message = decode_or_protocol_error(mutated)
        if message is not None:
            decoded += 1
            # Whatever got through is still internally consistent.
            assert isinstance(message, (TrajectoryChunk, EpisodeSummary, Weights, Stats))
            if isinstance(message, TrajectoryChunk):
                steps = message.steps
                assert message.obs.shape[0] == steps + 1
                assert message.actions.shape[0] == steps
                assert np.all(np.isfinite(message.rewards))
    # Bit flips inside array data usually leave a valid chunk: some must decode.
    assert decoded > 0


def test_every_single_bit_flip_of_a_small_chunk():
    payload = encode(make_chunk(optional=False, steps=2))
    for i in range(len(payload)):
        for bit in range(8):
            data = bytearray(payload)
            data[i] ^= 1 << bit
            decode_or_protocol_error(bytes(data))


def test_mutated_other_kinds_never_escape():
    rng = random.Random(11)
    for message in (make_episode(), make_weights(), make_stats()):
        for mutated in _mutations(encode(message), rng, 1000):
            decode_or_protocol_error(mutated)


def test_structural_fuzz_never_escapes():
    """Replace single values in a valid chunk's map with values of random other types."""
    rng = random.Random(3)
    weird = [None, True, False, -1, 0, 2**63, -2**63, 1.5, float("nan"), float("inf"), "",
             "x" * 300, b"", b"\x00" * 7, [], [1, "a"], {}, {"a": 1}, {"dtype": "float32"},
             {"dtype": "float32", "shape": [1], "data": b"\x00\x00\xc0\x7f"},
             {"dtype": "bool", "shape": [T], "data": b"\x02" * T},
             {"dtype": "float64", "shape": [0, 2**22, 2**22, 2**22], "data": b""},
             {"dtype": "float32", "shape": [2**22] * 4, "data": b""}]
    base = body_of(make_chunk())
    keys = list(base)
    array_keys = [k for k in keys if isinstance(base[k], dict)]
    for _ in range(3000):
        body = body_of(make_chunk())
        key = rng.choice(keys)
        if key in array_keys and rng.random() < 0.5:
            sub = rng.choice(["dtype", "shape", "data"])
            body[key][sub] = rng.choice(weird)
        else:
            body[key] = rng.choice(weird)
        decode_or_protocol_error(pack(body))
