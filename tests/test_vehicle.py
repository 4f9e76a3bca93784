"""Physics of the racecar against the kinematic Ackermann model (eq. 2) and its command limits."""

from __future__ import annotations

import gc
import math

import numpy as np
import pybullet as p
import pytest

from sim_pybullet.layout import Layout
from sim_pybullet.state import Command, EgoState, VehicleLimits
from sim_pybullet.vehicle import URDF_AXLE_HEIGHT_M, URDF_BODY_CENTRE, VehicleParams, racecar_urdf
from sim_pybullet.world import World

PARAMS = VehicleParams()
L = PARAMS.wheelbase_m
# Tyre slip makes the simulated car turn 2-3% wider than the kinematic model (see
# docs/experiments/); 5% still catches a wrong wheelbase, Ackermann geometry or reference point.
RADIUS_TOL_FRAC = 0.05
# The turning centre shifts with the same slip and with the hinge's lag behind the steering target.
CENTRE_TOL_FRAC = 0.05
# The body speed read per tick wobbles with chassis pitch and wheel slip under full braking.
DECEL_MARGIN_MPS2 = 1.5


def fit_circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least-squares circle (Kasa): centre (2,), radius."""
    A = np.c_[2.0 * xy, np.ones(len(xy))]
    b = np.sum(xy ** 2, axis=1)
    (cx, cy, c), *_ = np.linalg.lstsq(A, b, rcond=None)
    return np.array([cx, cy]), float(np.sqrt(c + cx ** 2 + cy ** 2))


def kinematic_centre(v: float, delta: float, settle_s: float, dt: float) -> np.ndarray:
    """Turning centre of eq. 2 from the origin at yaw 0, steering ramped at the rate limit
    exactly as Vehicle.apply does, evaluated once the steering has settled."""
    x = y = phi = d = 0.0
    step = PARAMS.max_steer_rate_radps * dt
    for _ in range(int(round(settle_s / dt))):
        d += float(np.clip(delta - d, -step, step))
        x += v * math.cos(phi) * dt
        y += v * math.sin(phi) * dt
        phi += v * math.tan(d) / L * dt
    R = L / math.tan(delta)
    return np.array([x - R * math.sin(phi), y + R * math.cos(phi)])


@pytest.fixture
def world():
    with World(Layout()) as w:
        yield w


def drive(world: World, car, ticks: int) -> list[EgoState]:
    out = []
    for _ in range(ticks):
        world.step()
        out.append(car.state())
    return out


@pytest.mark.parametrize("v, delta", [(5.0, 0.15), (10.0, 0.1)])
def test_constant_command_drives_the_kinematic_circle(world, v, delta):
    car = world.add_vehicle(EgoState(0.0, 0.0, v, 0.0))
    car.set_command(Command(v, delta))
    R = L / math.tan(delta)
    settle_s = delta / PARAMS.max_steer_rate_radps + 1.0  # steering ramp plus transients
    drive(world, car, int(round(settle_s / world.control_dt_s)))
    lap_s = 2 * math.pi * R / v
    trace = drive(world, car, int(math.ceil(1.05 * lap_s / world.control_dt_s)))  # > one lap
    xy = np.array([[s.x_m, s.y_m] for s in trace])
    centre, radius = fit_circle(xy)
    assert abs(radius - R) <= RADIUS_TOL_FRAC * R, f"radius {radius:.3f} m vs model {R:.3f} m"
    expected = kinematic_centre(v, delta, settle_s, world.physics_dt_s)
    assert np.linalg.norm(centre - expected) <= CENTRE_TOL_FRAC * R, \
        f"centre {centre} vs model {expected} (R={R:.2f})"
    # The trace really is a circle (not a spiral): every point near the fitted radius.
    dist = np.linalg.norm(xy - centre, axis=1)
    assert np.ptp(dist) < 0.02 * R
    # Heading matches the tangent of a counter-clockwise circle; yaw rate matches v / R_fit.
    yaw_rate = np.mean([s.yaw_rate_radps for s in trace])
    speed = np.mean([s.v_mps for s in trace])
    assert speed == pytest.approx(v, rel=0.03)
    assert yaw_rate == pytest.approx(speed / radius, rel=0.02)


def test_accelerates_to_commanded_speed_and_holds_it(world):
    car = world.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0))
    drive(world, car, 5)  # settle on the ground
    car.set_command(Command(10.0, 0.0))
    vs = np.array([s.v_mps for s in drive(world, car, 100)])
    t = np.arange(1, len(vs) + 1) * world.control_dt_s
    deadline = 10.0 / PARAMS.max_accel_mps2 + 1.5
    reached = np.nonzero(vs >= 9.5)[0]
    assert reached.size and t[reached[0]] <= deadline, f"95% reached at {t[reached[0]] if reached.size else None}"
    # The accel limit is respected too (no faster than 3 m/s^2 plus the wobble margin).
    assert np.max(np.diff(np.r_[0.0, vs])) / world.control_dt_s <= PARAMS.max_accel_mps2 + DECEL_MARGIN_MPS2
    after = vs[t > deadline]
    assert np.all(np.abs(after - 10.0) <= 0.03 * 10.0), f"speed range {after.min():.3f}..{after.max():.3f}"


def test_braking_respects_decel_limit(world):
    car = world.add_vehicle(EgoState(0.0, 0.0, 10.0, 0.0))
    car.set_command(Command(10.0, 0.0))
    drive(world, car, 10)
    car.set_command(Command(0.0, 0.0))
    vs = np.array([car.state().v_mps] + [s.v_mps for s in drive(world, car, 40)])
    decel = -np.diff(vs) / world.control_dt_s
    assert decel.max() <= PARAMS.max_decel_mps2 + DECEL_MARGIN_MPS2, f"peak decel {decel.max():.2f}"
    # ... but it does brake at about the limit: stopped within 10/6 s plus 0.5 s.
    stop_tick = int(np.nonzero(np.abs(vs) < 0.05)[0][0])
    assert stop_tick * world.control_dt_s <= 10.0 / PARAMS.max_decel_mps2 + 0.5
    assert np.all(np.abs(vs[stop_tick:]) < 0.05)  # and stays stopped, no reverse creep


def test_steering_rate_limit(world):
    car = world.add_vehicle(EgoState(0.0, 0.0, 5.0, 0.0))
    max_step = PARAMS.max_steer_rate_radps * world.control_dt_s
    deltas = [car.steering_rad()]
    for target in (0.5, -0.5, 0.2):
        car.set_command(Command(5.0, target))
        for _ in range(20):
            world.step()
            deltas.append(car.steering_rad())
        assert deltas[-1] == pytest.approx(target, abs=1e-9)  # 20 ticks suffice to get there
    steps = np.abs(np.diff(deltas))
    assert steps.max() <= max_step + 1e-9
    assert steps.max() == pytest.approx(max_step, rel=1e-6)  # the limit is reached, not lower


def test_commands_are_clamped(world):
    car = world.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0))
    assert car.clamp(Command(100.0, 2.0)) == Command(PARAMS.max_speed_mps, PARAMS.max_steer_rad)
    assert car.clamp(Command(-3.0, -2.0)) == Command(PARAMS.min_speed_mps, -PARAMS.max_steer_rad)
    assert car.clamp(Command(4.0, 0.1)) == Command(4.0, 0.1)
    car.set_command(Command(1e3, -9.0))
    assert car.command == Command(PARAMS.max_speed_mps, -PARAMS.max_steer_rad)


@pytest.mark.parametrize("bad", [Command(float("nan"), 0.0), Command(1.0, float("inf")),
                                 Command(float("-inf"), 0.0)])
def test_non_finite_command_raises(world, bad):
    car = world.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        car.set_command(bad)
    assert car.command == Command(0.0, 0.0)  # the previous command is kept


def test_straight_driving_stays_straight(world):
    car = world.add_vehicle(EgoState(0.0, 0.0, 10.0, 0.0))
    car.set_command(Command(10.0, 0.0))
    trace = []
    while not trace or trace[-1].x_m < 100.0:
        trace += drive(world, car, 1)
        assert len(trace) < 200, "did not cover 100 m"
    lateral = np.abs([s.y_m for s in trace])
    assert lateral.max() < 0.2, f"lateral drift {lateral.max():.3f} m over 100 m"
    assert abs(trace[-1].phi_rad) < 0.01


def test_two_worlds_are_independent():
    with World(Layout()) as w1, World(Layout()) as w2:
        assert w1.client != w2.client
        a = w1.add_vehicle(EgoState(0.0, 0.0, 5.0, 0.0))
        b = w2.add_vehicle(EgoState(0.0, 0.0, 5.0, 0.0))
        a.set_command(Command(5.0, 0.0))
        b.set_command(Command(5.0, 0.0))
        w2.step()  # settle w2's car once, then freeze it
        before = b.state()
        for _ in range(10):
            w1.step()
        after = b.state()
        assert a.state().x_m > 4.5  # w1's car moved about 5 m
        assert (after.x_m, after.y_m, after.phi_rad) == (before.x_m, before.y_m, before.phi_rad)
        assert w2.time_s == pytest.approx(0.1) and w1.time_s == pytest.approx(1.0)


def _construction_error(**kwargs) -> type | None:
    """Type of the exception World(**kwargs) raises, None if none. The half-built World is
    collected here: its __del__ raises AttributeError (world.py bug, reported), and if the
    garbage collector ran it later, e.g. inside pytest's assertion rewriting, CPython 3.11.7
    aborts the whole session with "SystemError: AST constructor recursion depth mismatch"."""
    try:
        World(Layout(), **kwargs).close()
    except Exception as exc:  # noqa: BLE001 - the type is what is tested
        err = type(exc)
    else:
        err = None
    gc.collect()
    return err


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("physics_dt, control_dt", [
    (1 / 240, 0.105), (0.01, 0.015), (1 / 240, -0.1),
    (0.0, 0.1),
    (0.1, 1e-8),  # would round to 0 substeps: step() would not advance the physics
])
def test_world_rejects_bad_time_steps(physics_dt, control_dt):
    assert _construction_error(physics_dt_s=physics_dt, control_dt_s=control_dt) is ValueError


def test_world_accepts_multiple_time_steps():
    with World(Layout(), physics_dt_s=0.01, control_dt_s=0.05) as w:
        assert w.substeps == 5


def test_urdf_chassis_has_box_collision(world):
    path = racecar_urdf(PARAMS.chassis_mass_kg, PARAMS.wheel_mass_kg)
    with open(path) as f:
        assert "<box" in f.read()
    car = world.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0))
    drive(world, car, 3)
    # Horizontal ray from the left at the body centre (mid-wheelbase, so no wheel in the way).
    z = (URDF_AXLE_HEIGHT_M + URDF_BODY_CENTRE[2]) * PARAMS.scale
    x = PARAMS.centre_offset_m
    (hit,) = p.rayTestBatch([[x, 10.0, z]], [[x, -10.0, z]], physicsClientId=world.client)
    assert hit[0] == car.body_id
    assert hit[3][1] == pytest.approx(PARAMS.width_m / 2, abs=0.03)  # the box's side face
    # ... and from the front: the box's front face, body centre + half length.
    (hit,) = p.rayTestBatch([[20.0, 0.0, z]], [[0.0, 0.0, z]], physicsClientId=world.client)
    assert hit[0] == car.body_id
    assert hit[3][0] == pytest.approx(x + PARAMS.length_m / 2, abs=0.03)


def test_overlapping_cars_make_contact(world):
    a = world.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0), name="a")
    b = world.add_vehicle(EgoState(2.0, 1.0, 0.0, 0.0), name="b")  # bodies overlap by ~2.5 x 1.3 m
    world.step()
    assert b.body_id in world.contacts(a.body_id)
    assert a.body_id in world.contacts(b.body_id)
    assert world.gap_m(a.body_id, b.body_id) == 0.0


def test_separate_cars_have_no_contact(world):
    a = world.add_vehicle(EgoState(0.0, 0.0, 0.0, 0.0), name="a")
    b = world.add_vehicle(EgoState(0.0, 4.0, 0.0, 0.0), name="b")
    world.step()
    assert world.contacts(a.body_id) == {}
    assert world.gap_m(a.body_id, b.body_id) == pytest.approx(4.0 - PARAMS.width_m, abs=0.05)


# -- parameters ------------------------------------------------------------------------------
def test_vehicle_params_are_the_shared_limits():
    """VehicleParams is a VehicleLimits whose geometry follows from the URDF scale; the
    defaults of VehicleLimits are those of the default car."""
    import dataclasses

    assert isinstance(PARAMS, VehicleLimits)
    assert VehicleLimits.from_params(PARAMS) == VehicleLimits()
    assert (PARAMS.wheelbase_m, PARAMS.length_m, PARAMS.width_m, PARAMS.centre_offset_m) == (2.6, 4.5, 2.32, 1.3)
    half = dataclasses.replace(PARAMS, scale=4.0)
    assert half.wheelbase_m == PARAMS.wheelbase_m / 2 and half.centre_offset_m == PARAMS.centre_offset_m / 2
    assert half.max_speed_mps == PARAMS.max_speed_mps
    assert VehicleParams(max_speed_mps=12.0).max_speed_mps == 12.0
    with pytest.raises(TypeError):
        VehicleParams(wheelbase_m=3.0)  # the geometry follows from scale
    with pytest.raises(TypeError):
        VehicleParams(8.0)  # keyword-only: positions would mean different fields
    for bad in ({"scale": 0.0}, {"chassis_mass_kg": -1.0}, {"max_speed_mps": 0.0},
                {"max_steer_rad": float("nan")}, {"min_speed_mps": 25.0}):
        with pytest.raises(ValueError):
            VehicleParams(**bad)
