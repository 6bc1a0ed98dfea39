"""``pursuit``: zforce's own CarRacing expert, a pure-pursuit controller on the state vector of
``zforce/CarRacing-v0`` (common/carracing.py), with speed control from the track's curvature.

Per env and step, from the state vector alone (car frame: forward, left):

    look-ahead  L = clip(LOOKAHEAD_BASE + LOOKAHEAD_PER_SPEED * v, LOOKAHEAD_MIN, LOOKAHEAD_MAX)
    target      the point at arc length L along the path car -> centre-line points (linear between)
    steering    pure pursuit: curvature k = 2 sin(alpha) / d (alpha, d: the target's bearing
                and distance),
                wheel angle atan(WHEELBASE * k) times STEER_GAIN (the tyres slip), as CarRacing's
                steer action (-1 right .. +1 left is -angle in radians)
    speed       each bend ahead allows sqrt(LATERAL_ACCEL / curvature); the target is the
                most the car may go now and still brake (BRAKE_ACCEL) down to every bend in
                time; gas below it (less while steering hard), brake well above

It needs no learner and no weights (version 0, fixed), acts on ``state_obs`` (the state vector)
while the chunks record frames, and is deterministic. Its score is measured by
``bench/carracing_expert.py`` (README, CarRacing).
"""

from __future__ import annotations

import numpy as np

from zforce.actors.behaviours import BaseBehaviour, register
from zforce.common.carracing import ENV_ID, STATE_DIM, TRACK_POINTS

WHEELBASE = 3.24            # CarRacing's axle distance (car_dynamics.WHEELPOS x SIZE)
STEER_GAIN = 1.6
LOOKAHEAD_BASE, LOOKAHEAD_PER_SPEED = 6.0, 0.25
LOOKAHEAD_MIN, LOOKAHEAD_MAX = 6.0, 30.0
MAX_SPEED = 80.0            # world units per second on a straight
LATERAL_ACCEL = 42.0        # units/s^2 the tyres hold in a bend
BRAKE_ACCEL = 30.0          # units/s^2 of braking the speed target plans with
MAX_WHEEL_ANGLE = 0.4       # CarRacing's steering joint limit (radians)
TURN_THROTTLE_CUT = 0.85    # share of the throttle taken away at full lock
SPEED_GAIN, BRAKE_MARGIN, BRAKE_GAIN, MAX_BRAKE = 0.1, 4.0, 0.05, 0.6


def pursuit_actions(states: np.ndarray) -> np.ndarray:
    """(N, STATE_DIM) state vectors -> (N, 3) actions (steer, gas, brake), float32."""
    speed = states[:, 0]
    points = states[:, 4:].reshape(-1, TRACK_POINTS, 2)                        # (N, P, 2) forward, left
    # The path from the car (the origin) through the centre line's points; arc lengths along it.
    line = np.concatenate([np.zeros_like(points[:, :1]), points], 1)          # (N, P+1, 2)
    segments = np.diff(line, axis=1)                                           # (N, P, 2)
    lengths = np.linalg.norm(segments, axis=-1)
    arc = np.concatenate([np.zeros_like(lengths[:, :1]), np.cumsum(lengths, 1)], 1)   # (N, P+1)
    lookahead = np.clip(LOOKAHEAD_BASE + LOOKAHEAD_PER_SPEED * speed, LOOKAHEAD_MIN, LOOKAHEAD_MAX)
    targets = np.empty((len(states), 2))
    for i in range(len(states)):
        targets[i] = [np.interp(lookahead[i], arc[i], line[i, :, k]) for k in range(2)]
    bearing = np.arctan2(targets[:, 1], targets[:, 0])
    distance = np.maximum(np.linalg.norm(targets, axis=-1), 1e-3)
    wheel_angle = np.arctan(WHEELBASE * 2 * np.sin(bearing) / distance)
    steer = np.clip(-STEER_GAIN * wheel_angle, -1, 1)
    # The speed each bend ahead allows, v^2 = LATERAL_ACCEL / curvature, and what the car may
    # go now to brake down to it in time, v^2 + 2 BRAKE_ACCEL d (d: the bend's distance).
    headings = np.unwrap(np.arctan2(segments[:, 1:, 1], segments[:, 1:, 0]), axis=1)  # (N, P-1)
    curvature = np.abs(np.diff(headings, axis=1)) / np.maximum(lengths[:, 2:], 1e-3)  # (N, P-2)
    bend_speed = np.sqrt(LATERAL_ACCEL / np.maximum(curvature, 1e-6))
    allowed = np.sqrt(np.minimum(bend_speed, MAX_SPEED) ** 2 + 2 * BRAKE_ACCEL * arc[:, 2:-1])
    target_speed = np.minimum(allowed.min(1), MAX_SPEED)
    # Less throttle while steering hard: the rear wheels spin out otherwise.
    grip = 1 - TURN_THROTTLE_CUT * np.minimum(np.abs(wheel_angle) / MAX_WHEEL_ANGLE, 1)
    gas = np.clip(SPEED_GAIN * (target_speed - speed), 0, 1) * grip
    brake = np.clip(BRAKE_GAIN * (speed - target_speed - BRAKE_MARGIN), 0, MAX_BRAKE)
    return np.stack([steer, gas, brake], 1).astype(np.float32)


class PursuitBehaviour(BaseBehaviour):
    name = "pursuit"
    acts_on = "state_obs"

    def act(self, obs: np.ndarray):
        return pursuit_actions(obs), None


@register("pursuit")
def pursuit_behaviour(config, spec, seed: int, fetch) -> PursuitBehaviour:
    if spec.env_id != ENV_ID or tuple(spec.state_shape) != (STATE_DIM,):
        raise SystemExit(f"actor.behaviour 'pursuit' drives {ENV_ID} (its state vector of {STATE_DIM}), "
                         f"not {spec.env_id} (env.id)")
    return PursuitBehaviour()
