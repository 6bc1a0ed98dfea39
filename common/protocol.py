"""The wire protocol: every message kind, its fields and its version, in one place.

Every payload is a msgpack map with ``"v"`` (schema version) and ``"kind"``. Arrays travel as
``{"dtype": str, "shape": [..], "data": bin}``, little-endian, C order. No pickle anywhere.

Decoding is strict: every length is capped, only known dtypes are accepted, shapes must agree
with each other and (via :func:`check_chunk_against_space`) with the environment's spaces, and
fields that must be finite are checked. Anything wrong raises :class:`ProtocolError` with a
reason; callers count it and go on.

Kinds:
  ``traj``     trajectory chunk, actor -> learner, recorder
  ``episode``  episode summary, actor -> all
  ``weights``  versioned safetensors weights, learner -> actors
  ``stats``    flat metrics map, all -> all
  ``starts``   MuJoCo states (qpos, qvel) picked from recent MPC chunks, learner -> exploration actors
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from typing import Any

import msgpack
import numpy as np

from zforce.common.topics import split

VERSION = 1

# Caps on what a decoder accepts. A message over any of them is rejected before it is parsed
# further, so a hostile or broken peer cannot make a process allocate without bound.
MAX_PAYLOAD_BYTES = 256 * 1024 * 1024  # weights are the largest messages
MAX_TRAJ_BYTES = 16 * 1024 * 1024
MAX_STR = 256
MAX_DIMS = 4
MAX_CHUNK_STEPS = 100_000
MAX_STATS_ENTRIES = 512
MAX_EPISODE_BYTES = 64 * 1024  # an episode summary is a few scalars

DTYPES = {
    "float32": np.float32,
    "float64": np.float64,
    "int32": np.int32,
    "int64": np.int64,
    "uint8": np.uint8,
    "bool": np.bool_,
}


class ProtocolError(ValueError):
    """A payload that does not follow the protocol; ``reason`` is a short counter label."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def now_ns() -> int:
    return time.time_ns()


# ----------------------------------------------------------------------------------- arrays
def pack_array(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    name = array.dtype.name
    if name not in DTYPES:
        raise ProtocolError("unknown_dtype", name)
    little = array.astype(array.dtype.newbyteorder("<"), copy=False)
    return {"dtype": name, "shape": list(array.shape), "data": little.tobytes()}


def unpack_array(obj: Any, field: str, *, dtype: str | None = None, ndim: int | None = None) -> np.ndarray:
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise ProtocolError("bad_array", f"{field} is not an array map")
    name, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(name, str) or name not in DTYPES:
        raise ProtocolError("unknown_dtype", f"{field}: {name!r}")
    if dtype is not None and name != dtype:
        raise ProtocolError("wrong_dtype", f"{field}: {name}, expected {dtype}")
    if (not isinstance(shape, list) or len(shape) > MAX_DIMS
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_CHUNK_STEPS * 64 for d in shape)):
        raise ProtocolError("bad_shape", f"{field}: {shape!r}")
    if ndim is not None and len(shape) != ndim:
        raise ProtocolError("bad_shape", f"{field}: {len(shape)} dims, expected {ndim}")
    if not isinstance(data, bytes):
        raise ProtocolError("bad_array", f"{field}: data is not bytes")
    # numpy refuses a shape whose nonzero dims multiply past intp, even alongside a 0 dim
    if math.prod(max(d, 1) for d in shape) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("bad_shape", f"{field}: {shape!r} is too large")
    np_dtype = np.dtype(DTYPES[name]).newbyteorder("<")
    expected = math.prod(shape) * np_dtype.itemsize  # Python ints: np.prod(int64) can wrap to 0
    if expected != len(data):
        raise ProtocolError("size_mismatch", f"{field}: {len(data)} bytes for shape {shape} {name}")
    return np.frombuffer(data, dtype=np_dtype).reshape(shape).astype(DTYPES[name], copy=False)


# ----------------------------------------------------------------------------------- messages
@dataclasses.dataclass
class TrajectoryChunk:
    """T consecutive steps of one environment of one actor; never spans an episode boundary.

    ``obs`` holds T+1 observations: ``obs[t]`` is seen before ``actions[t]``, ``obs[T]`` after
    the last one (the true final observation when the episode ends inside the chunk).
    """

    actor: str
    seq: int
    env_index: int
    episode: int
    t0: int
    policy_version: int
    behaviour: str
    env_id: str
    obs: np.ndarray          # (T+1, *obs_shape) float32
    actions: np.ndarray      # (T, *act_shape) float32; (T,) int64 indices for Discrete(n)
    rewards: np.ndarray      # (T,) float32
    terminated: np.ndarray   # (T,) bool
    truncated: np.ndarray    # (T,) bool
    logp: np.ndarray | None = None   # (T,) float32, behaviour log-probabilities (PPO)
    qpos: np.ndarray | None = None   # (T+1, nq) float64, MuJoCo state per step
    qvel: np.ndarray | None = None   # (T+1, nv) float64
    time_ns: int = 0

    kind = "traj"

    @property
    def steps(self) -> int:
        return int(self.rewards.shape[0])


@dataclasses.dataclass
class EpisodeSummary:
    actor: str
    env_index: int
    episode: int
    episode_return: float
    length: int
    behaviour: str
    policy_version: int
    env_id: str
    time_ns: int = 0

    kind = "episode"


@dataclasses.dataclass
class Weights:
    """Versioned weights: ``data`` is a safetensors file's bytes, ``sha256`` its digest."""

    name: str
    version: int
    sha256: str
    data: bytes
    config: dict
    time_ns: int = 0

    kind = "weights"


@dataclasses.dataclass
class Stats:
    """A flat map of namespaced metrics (``rate/env_steps_per_s``) from one process."""

    role: str
    id: str
    metrics: dict
    time_ns: int = 0

    kind = "stats"


MAX_STARTS = 4096  # states in one starts message


@dataclasses.dataclass
class Starts:
    """Start states for exploration episodes (paper, Algorithm 2: "run the exploration policy
    starting from a random point on the trajectory visited by MPC"): S MuJoCo states, each
    recorded at step ``t`` of chunk ``(actor, seq)`` of an MPC actor (``sources``, S x [actor,
    seq, t]: where it came from, so a log can be checked against it)."""

    id: int                  # per learner incarnation, from 0
    env_id: str
    model_version: int       # the model version current when they were picked
    qpos: np.ndarray         # (S, nq) float64
    qvel: np.ndarray         # (S, nv) float64
    sources: list            # S x [actor: str, seq: int, t: int]
    time_ns: int = 0

    kind = "starts"


Message = TrajectoryChunk | EpisodeSummary | Weights | Stats | Starts
KINDS = {cls.kind: cls for cls in (TrajectoryChunk, EpisodeSummary, Weights, Stats, Starts)}
_TRAJ_ARRAYS = ("obs", "actions", "rewards", "terminated", "truncated", "logp", "qpos", "qvel")
_TRAJ_OPTIONAL = ("logp", "qpos", "qvel")


def encode(message: Message) -> bytes:
    body: dict[str, Any] = {"v": VERSION, "kind": message.kind}
    for field in dataclasses.fields(message):
        value = getattr(message, field.name)
        if field.name == "time_ns":
            value = value or now_ns()
        if isinstance(value, np.ndarray):
            value = pack_array(value)
        elif value is None:
            continue
        body[field.name] = value
    return msgpack.packb(body, use_bin_type=True)


def decode(payload: bytes, *, max_bytes: int = MAX_PAYLOAD_BYTES) -> Message:
    """Decode one payload or raise :class:`ProtocolError`; never anything else."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError("not_bytes", type(payload).__name__)
    if len(payload) > max_bytes:
        raise ProtocolError("oversized", f"{len(payload)} bytes > {max_bytes}")
    try:
        body = msgpack.unpackb(
            bytes(payload), raw=False, strict_map_key=True, use_list=True,
            max_str_len=max(MAX_STR, 64 * 1024), max_bin_len=max_bytes,
            max_array_len=MAX_CHUNK_STEPS, max_map_len=MAX_STATS_ENTRIES + 16, max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        raise ProtocolError("malformed", f"{type(exc).__name__}: {exc}") from None
    if not isinstance(body, dict):
        raise ProtocolError("malformed", "payload is not a map")
    version = body.get("v")
    if type(version) is not int or version != VERSION:  # True == 1 and 1.0 == 1 in Python
        raise ProtocolError("bad_version", repr(version)[:64])
    kind = body.get("kind")
    if not isinstance(kind, str) or kind not in KINDS:  # a list or map kind is unhashable
        raise ProtocolError("unknown_kind", repr(kind)[:64])
    return _DECODERS[kind](body)


def _field(body: dict, name: str, kind: type | tuple, *, optional: bool = False, default=None):
    if name not in body:
        if optional:
            return default
        raise ProtocolError("missing_field", name)
    value = body[name]
    if isinstance(value, bool) and kind in (int, (int, float)):
        raise ProtocolError("bad_field", f"{name} is a bool")
    if not isinstance(value, kind):
        raise ProtocolError("bad_field", f"{name} is {type(value).__name__}")
    if isinstance(value, str) and len(value) > MAX_STR:
        raise ProtocolError("bad_field", f"{name} longer than {MAX_STR}")
    return value


def _nonneg(body: dict, name: str) -> int:
    value = _field(body, name, int)
    if value < 0:
        raise ProtocolError("bad_field", f"{name} is negative")
    return value


def _check_finite(array: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(array)):
        raise ProtocolError(f"nonfinite_{name}", f"{name} holds NaN or inf")


def _decode_traj(body: dict) -> TrajectoryChunk:
    arrays: dict[str, np.ndarray | None] = {}
    for name in _TRAJ_ARRAYS:
        if name in _TRAJ_OPTIONAL and name not in body:
            arrays[name] = None
            continue
        if name not in body:
            raise ProtocolError("missing_field", name)
        arrays[name] = unpack_array(body[name], name)
    rewards = arrays["rewards"]
    if rewards.ndim != 1 or not 1 <= rewards.shape[0] <= MAX_CHUNK_STEPS:
        raise ProtocolError("bad_shape", f"rewards shape {rewards.shape}")
    steps = rewards.shape[0]
    expect = {"obs": steps + 1, "actions": steps, "terminated": steps, "truncated": steps,
              "logp": steps, "qpos": steps + 1, "qvel": steps + 1}
    for name, length in expect.items():
        array = arrays[name]
        if array is not None and (array.ndim == 0 or array.shape[0] != length):
            raise ProtocolError("bad_shape", f"{name} shape {array.shape}, expected leading {length}")
    for name in ("terminated", "truncated", "logp"):
        if arrays[name] is not None and arrays[name].ndim != 1:
            raise ProtocolError("bad_shape", f"{name} shape {arrays[name].shape}, expected 1-D")
    for name in ("qpos", "qvel"):
        array = arrays[name]
        if array is not None:
            if array.ndim != 2:
                raise ProtocolError("bad_shape", f"{name} shape {array.shape}, expected 2-D")
            if array.dtype not in (np.float32, np.float64):
                raise ProtocolError("wrong_dtype", f"{name} is {array.dtype}")
            _check_finite(array, name)
    for name in ("terminated", "truncated"):
        if arrays[name].dtype != np.bool_:
            raise ProtocolError("wrong_dtype", f"{name} must be bool")
        if arrays[name][:-1].any():
            raise ProtocolError("bad_field", f"{name} set before the chunk's last step")
    for name in ("obs", "actions", "rewards", "logp"):
        array = arrays[name]
        if name == "actions" and array.dtype in (np.int32, np.int64) and array.ndim == 1:
            continue  # indices of a Discrete(n) space, (T,): their range is checked against n by the receiver
        if array is not None:
            if array.dtype not in (np.float32, np.float64, np.uint8):
                raise ProtocolError("wrong_dtype", f"{name} is {array.dtype}")
            _check_finite(array, "reward" if name == "rewards" else name)
    return TrajectoryChunk(
        actor=_field(body, "actor", str), seq=_nonneg(body, "seq"),
        env_index=_nonneg(body, "env_index"), episode=_nonneg(body, "episode"),
        t0=_nonneg(body, "t0"), policy_version=_nonneg(body, "policy_version"),
        behaviour=_field(body, "behaviour", str), env_id=_field(body, "env_id", str),
        time_ns=_nonneg(body, "time_ns"), **arrays,
    )


def _decode_episode(body: dict) -> EpisodeSummary:
    episode_return = _field(body, "episode_return", (int, float))
    if not math.isfinite(episode_return):
        raise ProtocolError("nonfinite_reward", "episode_return")
    return EpisodeSummary(
        actor=_field(body, "actor", str), env_index=_nonneg(body, "env_index"),
        episode=_nonneg(body, "episode"), episode_return=float(episode_return),
        length=_nonneg(body, "length"), behaviour=_field(body, "behaviour", str),
        policy_version=_nonneg(body, "policy_version"), env_id=_field(body, "env_id", str),
        time_ns=_nonneg(body, "time_ns"),
    )


def _decode_weights(body: dict) -> Weights:
    data = _field(body, "data", bytes)
    sha = _field(body, "sha256", str)
    if hashlib.sha256(data).hexdigest() != sha:
        raise ProtocolError("bad_digest", "sha256 does not match the weights' bytes")
    return Weights(
        name=_field(body, "name", str), version=_nonneg(body, "version"), sha256=sha, data=data,
        config=_field(body, "config", dict), time_ns=_nonneg(body, "time_ns"),
    )


def _decode_stats(body: dict) -> Stats:
    metrics = _field(body, "metrics", dict)
    if len(metrics) > MAX_STATS_ENTRIES:
        raise ProtocolError("oversized", "too many metrics")
    for key, value in metrics.items():
        if not isinstance(key, str) or len(key) > MAX_STR:
            raise ProtocolError("bad_field", "metric name")
        if not isinstance(value, (int, float, str, bool)) and value is not None:
            raise ProtocolError("bad_field", f"metric {key} is {type(value).__name__}")
    return Stats(role=_field(body, "role", str), id=_field(body, "id", str), metrics=metrics,
                 time_ns=_nonneg(body, "time_ns"))


def _decode_starts(body: dict) -> Starts:
    qpos, qvel = unpack_array(body.get("qpos"), "qpos", ndim=2), unpack_array(body.get("qvel"), "qvel", ndim=2)
    sources = _field(body, "sources", list)
    count = qpos.shape[0]
    if not 1 <= count <= MAX_STARTS or qvel.shape[0] != count or len(sources) != count:
        raise ProtocolError("bad_shape", f"starts: {count} qpos, {qvel.shape[0]} qvel, {len(sources)} sources")
    for name, array in (("qpos", qpos), ("qvel", qvel)):
        if array.dtype not in (np.float32, np.float64):
            raise ProtocolError("wrong_dtype", f"{name} is {array.dtype}")
        _check_finite(array, name)
    for source in sources:
        if not (isinstance(source, list) and len(source) == 3 and isinstance(source[0], str)
                and len(source[0]) <= MAX_STR and all(type(v) is int and v >= 0 for v in source[1:])):
            raise ProtocolError("bad_field", "a starts source is not [actor, seq, t]")
    return Starts(id=_nonneg(body, "id"), env_id=_field(body, "env_id", str),
                  model_version=_nonneg(body, "model_version"), qpos=qpos.astype(np.float64),
                  qvel=qvel.astype(np.float64), sources=sources, time_ns=_nonneg(body, "time_ns"))


_DECODERS = {"traj": _decode_traj, "episode": _decode_episode, "weights": _decode_weights,
             "stats": _decode_stats, "starts": _decode_starts}


@dataclasses.dataclass
class Header:
    """What :func:`peek` reads of a payload without validating the rest."""

    kind: str
    actor: str | None = None   # traj: the sender's name
    seq: int | None = None     # traj: the sender's sequence number
    steps: int | None = None   # traj: its env steps


def peek(payload: bytes) -> Header | None:
    """The kind (and, for a trajectory chunk, actor, seq and steps) of a payload, or None.

    Deliberately lenient and cheap: for a log's bookkeeping (``zforce inspect``, which must
    describe even payloads the learner would refuse, and the learner's re-read from the log,
    which skips what a checkpoint already consumed before the full :func:`decode`)."""
    try:
        body = msgpack.unpackb(bytes(payload), raw=False, max_bin_len=MAX_PAYLOAD_BYTES)
    except Exception:  # msgpack raises several unrelated types for bad bytes
        return None
    if not isinstance(body, dict) or not isinstance(body.get("kind"), str):
        return None
    header = Header(kind=body["kind"][:MAX_STR])
    if header.kind == "traj":
        actor, seq, rewards = body.get("actor"), body.get("seq"), body.get("rewards")
        steps = rewards.get("shape", [None])[0] if isinstance(rewards, dict) and rewards.get("shape") else None
        if isinstance(actor, str) and len(actor) <= MAX_STR:
            header.actor = actor
        if type(seq) is int and seq >= 0:
            header.seq = seq
        if type(steps) is int and steps >= 0:
            header.steps = steps
    return header


def check_chunk_against_space(chunk: TrajectoryChunk, obs_shape: tuple, act_shape: tuple, act_n: int = 0,
                              sim_sizes: tuple = ()) -> None:
    """Reject a chunk whose arrays do not fit the environment the receiver expects: the shapes,
    the actions' kind (integer indices in [0, ``act_n``) for a Discrete(act_n) space (``act_n``
    > 0), floats for a Box), and where ``sim_sizes`` = (nq, nv) is given, the widths of the
    recorded qpos / qvel (the learner restores them in its exploration actors' envs)."""
    if sim_sizes:
        for name, width in zip(("qpos", "qvel"), sim_sizes):
            array = getattr(chunk, name)
            if array is not None and array.shape[1] != width:
                raise ProtocolError("wrong_state_shape", f"{name} of width {array.shape[1]}, the env's is {width}")
    if tuple(chunk.obs.shape[1:]) != tuple(obs_shape):
        raise ProtocolError("wrong_obs_shape", f"{chunk.obs.shape[1:]} != {tuple(obs_shape)}")
    if tuple(chunk.actions.shape[1:]) != tuple(act_shape):
        raise ProtocolError("wrong_action_shape", f"{chunk.actions.shape[1:]} != {tuple(act_shape)}")
    integer = chunk.actions.dtype in (np.int32, np.int64)
    if act_n > 0:
        if not integer:
            raise ProtocolError("wrong_action_dtype", f"{chunk.actions.dtype} actions for a Discrete({act_n}) space")
        if chunk.actions.size and (chunk.actions.min() < 0 or chunk.actions.max() >= act_n):
            raise ProtocolError("action_out_of_range", f"actions in [{chunk.actions.min()}, {chunk.actions.max()}], "
                                                      f"Discrete({act_n}) takes 0..{act_n - 1}")
    elif integer:
        raise ProtocolError("wrong_action_dtype", f"{chunk.actions.dtype} actions for a Box action space")


# ----------------------------------------------------------------------------------- senders
def sender_of(key: str, segment: str) -> str | None:
    """``zforce/<run>/traj/a0.1`` -> ``a0.1``: the actor a key under ``segment`` names, or None."""
    parts = split(key)
    if parts is None or parts[1] != segment or not parts[2]:
        return None
    return "/".join(parts[2])


def check_sender(actor: str, key: str | None, segment: str) -> None:
    """Raise ``impersonation`` when a message's ``actor`` is not the one its key names
    (``key`` None: no key to check against, as in unit tests)."""
    if key is not None and sender_of(key, segment) != actor:
        raise ProtocolError("impersonation", f"{actor[:MAX_STR]!r} on {key[:MAX_STR]}")


def decode_from_actor(payload: bytes, key: str | None, attachment_error: str, kind: type, segment: str,
                      max_bytes: int):
    """Decode one sample an actor sent on ``<segment>/<actor>``: its attachment, the payload, its
    kind and its sender, in that order; raise :class:`ProtocolError` with the first reason."""
    if attachment_error:
        raise ProtocolError(attachment_error, key or "")
    message = decode(payload, max_bytes=max_bytes)
    if not isinstance(message, kind):
        raise ProtocolError("wrong_kind", message.kind)
    check_sender(message.actor, key, segment)
    return message


MAX_COUNT = 1 << 53   # the largest count a float still holds exactly; above it a value is junk
HOLD = "learner/hold/"   # + a behaviour: a learner's stats say whether it holds those actors (actors/hold.py)


def is_count(value) -> bool:
    """A count as stats carry it: an int (not a bool) in [0, MAX_COUNT]."""
    return type(value) is int and 0 <= value <= MAX_COUNT


def check_stats(payload: bytes, key: str, attachment_error: str = "") -> Stats:
    """Decode one ``stats/<role>/<id>`` sample: its attachment, its key, the payload, its kind,
    and the role and id it names, which must be its key's; raise :class:`ProtocolError` with the
    first reason (``bad_key``, ``wrong_kind``, ``wrong_identity``, or decoding's)."""
    if attachment_error:
        raise ProtocolError(attachment_error, key)
    parts = split(key)
    if parts is None or parts[1] != "stats" or len(parts[2]) != 2:
        raise ProtocolError("bad_key", key[:MAX_STR])
    role, id = parts[2]
    message = decode(payload)
    if not isinstance(message, Stats):
        raise ProtocolError("wrong_kind", message.kind)
    if message.role != role or message.id != id:
        raise ProtocolError("wrong_identity", f"{message.role[:MAX_STR]}/{message.id[:MAX_STR]} on {key[:MAX_STR]}")
    return message


def check_episode(payload: bytes, key: str | None, attachment_error: str = "") -> EpisodeSummary:
    """Decode one ``episodes/<actor>`` sample; raise :class:`ProtocolError` with the reason
    (the same checks as a trajectory chunk's: attachment, decoding, kind, sender)."""
    return decode_from_actor(payload, key, attachment_error, EpisodeSummary, "episodes", MAX_EPISODE_BYTES)
