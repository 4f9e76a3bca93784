"""Constrained NMPC (observenet.control.nmpc): tracking, bounds, warm start, failure path.

Closed loops use a local numpy RK4 of the kinematic Ackermann model (independent of
observenet's own), with the commanded speed reached in one tick (a = (v_cmd - v) / dt) and the
commanded steering applied at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from observenet.control import NMPC, NMPCConfig, NMPCResult
from observenet.control.bench_ocp import python_control_ratio
from sim_pybullet.state import Command, EgoState

# Bounded by iterations only: IPOPT's 50 ms wall/CPU limit would turn a slow solve on a loaded
# machine into a fallback, so these tests would depend on the load (solve times: the bench).
UNTIMED = NMPCConfig(max_solve_time_s=None)

DT = 0.1
N = 20
L = 2.6
V_MAX, A_MAX, D_MAX, STEER_MAX, RATE_MAX = 20.0, 3.0, 6.0, 0.5, 0.7
TOL = 1e-6


def plant_step(z: np.ndarray, a: float, delta: float, wheelbase: float = L) -> np.ndarray:
    def f(s: np.ndarray) -> np.ndarray:
        return np.array([s[2] * np.cos(s[3]), s[2] * np.sin(s[3]), a,
                         s[2] * np.tan(delta) / wheelbase])
    k1 = f(z)
    k2 = f(z + DT / 2 * k1)
    k3 = f(z + DT / 2 * k2)
    k4 = f(z + DT * k3)
    return z + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True)
class Traj:
    """Trajectory-like: t_s (M,), states (M, 4) [x, y, v, phi]."""

    t_s: np.ndarray
    states: np.ndarray


def line_ref(t0: float, y: float = 0.0, v: float = 8.0) -> np.ndarray:
    """Array reference at the MPC spacing, row 0 = now: along +x at height y."""
    t = t0 + DT * np.arange(N + 1)
    return np.stack([v * t, np.full_like(t, y), np.full_like(t, v), np.zeros_like(t)], axis=1)


def circle_traj(radius: float = 30.0, v: float = 8.0, duration: float = 25.0,
                step: float = 0.05) -> Traj:
    t = np.arange(0.0, duration, step)
    th = v * t / radius
    phi = np.angle(np.exp(1j * th))  # wrapped to (-pi, pi]: the NMPC must unwrap it
    states = np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), np.full_like(t, v), phi],
                      axis=1)
    return Traj(t, states)


def closed_loop(ctrl: NMPC, reference, z0, steps: int, wheelbase: float = L,
                time_indexed: bool = False):
    """Run the loop; ``reference(t)`` gives the reference of tick t (or a Traj with
    time_indexed). Returns (states (steps+1, 4), results, applied steering (steps+1,))."""
    z = np.asarray(z0, dtype=float)
    delta = 0.0
    zs, results, deltas = [z.copy()], [], [delta]
    for i in range(steps):
        t = i * DT
        if time_indexed:
            res = ctrl.control(z, reference, delta, t_now_s=t)
        else:
            res = ctrl.control(z, reference(t), delta)
        results.append(res)
        a = (res.command.v_mps - z[2]) / DT
        delta = res.command.delta_rad
        z = plant_step(z, a, delta, wheelbase)
        zs.append(z.copy())
        deltas.append(delta)
    return np.array(zs), results, np.array(deltas)


def check_result_within_limits(res: NMPCResult, v_now: float, delta_now: float) -> None:
    x, u = res.predicted_states, res.inputs
    assert x.shape == (N + 1, 4) and u.shape == (N, 2)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(u))
    assert np.all(u[:, 0] >= -D_MAX - TOL) and np.all(u[:, 0] <= A_MAX + TOL)
    assert np.all(np.abs(u[:, 1]) <= STEER_MAX + TOL)
    steer = np.concatenate([[delta_now], u[:, 1]])
    assert np.all(np.abs(np.diff(steer)) <= RATE_MAX * DT + TOL)
    assert np.all(x[1:, 2] >= -TOL) and np.all(x[1:, 2] <= V_MAX + TOL)
    cmd = res.command
    assert isinstance(cmd, Command)
    assert 0.0 <= cmd.v_mps <= V_MAX
    assert -D_MAX * DT - TOL <= cmd.v_mps - min(max(v_now, 0.0), V_MAX) <= A_MAX * DT + TOL
    assert abs(cmd.delta_rad) <= STEER_MAX
    assert abs(cmd.delta_rad - delta_now) <= RATE_MAX * DT + TOL


def test_straight_line_from_1m_offset_converges_without_overshoot():
    ctrl = NMPC(UNTIMED)
    zs, results, _ = closed_loop(ctrl, line_ref, [0.0, 1.0, 8.0, 0.0], steps=80)
    y = zs[:, 1]
    t = DT * np.arange(len(y))
    inside = np.abs(y) < 0.1
    # Converged (and staying < 0.1 m up to 8 s) within 5 s.
    first = next(i for i in range(len(y)) if inside[i:].all())
    assert t[first] <= 5.0
    assert abs(y[-1]) < 0.01
    # Overshoot bound: at most 0.08 m to the other side (measured 0.037 m).
    assert y.min() > -0.08
    assert all(r.fallback is None for r in results) and ctrl.fallback_count == 0


def test_circle_tracking_cross_track():
    """R = 30 m at 8 m/s from a wrapped-heading Trajectory, 200 warm-started solves:
    mean |cross-track| < 0.02 m (measured 0.002 m), max < 0.1 m. Bounded by iterations only, so
    a loaded machine cannot turn slow solves into fallbacks; solve times are measured by
    ``python -m observenet.bench control`` (median 3.9-4.4 ms), not asserted here."""
    ctrl = NMPC(NMPCConfig(max_solve_time_s=None))
    zs, results, deltas = closed_loop(ctrl, circle_traj(), [0.0, 0.0, 8.0, 0.0], steps=200,
                                      time_indexed=True)
    cross_track = np.abs(np.hypot(zs[:, 0], zs[:, 1] - 30.0) - 30.0)
    assert cross_track.mean() < 0.02
    assert cross_track.max() < 0.1
    assert abs(np.mean(deltas[100:]) - math.atan(L / 30.0)) < 0.01  # steady-state steering
    assert all(r.fallback is None for r in results)


def test_circle_tracking_with_yaw_rate_mismatch():
    """The simulator's car turns ~15-20% less than the model: bounded steady offset."""
    ctrl = NMPC(UNTIMED)
    zs, _, _ = closed_loop(ctrl, circle_traj(), [0.0, 0.0, 8.0, 0.0], steps=150,
                           wheelbase=L / 0.8, time_indexed=True)
    cross_track = np.abs(np.hypot(zs[:, 0], zs[:, 1] - 30.0) - 30.0)
    assert cross_track.mean() < 0.15  # measured 0.08 m
    assert ctrl.fallback_count == 0


def _lateral_step_ref(t0: float) -> np.ndarray:
    """A 10 m lateral step at 8 m/s."""
    return line_ref(t0, y=10.0)


def _overspeed_ref(t0: float) -> np.ndarray:
    """25 m/s along +x, above the 20 m/s limit."""
    return line_ref(t0, v=25.0)


def _stop_ref(t0: float) -> np.ndarray:
    """Stand still at x = 20 m (from 20 m/s: 33 m needed at 6 m/s^2)."""
    return np.tile([20.0, 0.0, 0.0, 0.0], (N + 1, 1))


def _tight_circle_ref(t0: float) -> np.ndarray:
    """R = 3 m at 3 m/s needs atan(2.6 / 3) = 0.71 rad > 0.5 rad of steering."""
    th = t0 + DT * np.arange(N + 1)
    return np.stack([3 * np.sin(th), 3 * (1 - np.cos(th)), np.full_like(th, 3.0), th], axis=1)


@pytest.mark.parametrize("name,reference,z0,steps", [
    ("lateral", _lateral_step_ref, [0.0, 0.0, 8.0, 0.0], 100),
    ("overspeed", _overspeed_ref, [0.0, 0.0, 8.0, 0.0], 60),
    ("stop", _stop_ref, [0.0, 0.0, 20.0, 0.0], 60),
    ("tight", _tight_circle_ref, [0.0, 0.0, 3.0, 0.0], 60),
])
def test_every_bound_holds_on_aggressive_references(name, reference, z0, steps):
    ctrl = NMPC(UNTIMED)
    zs, results, deltas = closed_loop(ctrl, reference, z0, steps)
    for i, res in enumerate(results):
        assert res.fallback is None, res.status
        check_result_within_limits(res, zs[i, 2], deltas[i])
    first = np.array([r.inputs[0] for r in results])
    assert np.all(zs[:, 2] <= V_MAX + TOL) and np.all(zs[:, 2] >= -TOL)
    # Each case drives a bound active, so the checks above mean something.
    if name == "lateral":
        assert np.abs(np.diff(deltas)).max() == pytest.approx(RATE_MAX * DT, abs=1e-4)
        assert zs[:, 1].max() < 11.0  # overshoot bound 1 m (measured 0.50 m)
        assert abs(zs[-1, 1] - 10.0) < 0.1
    elif name == "overspeed":
        assert first[:, 0].max() == pytest.approx(A_MAX, abs=1e-4)
        assert zs[-1, 2] == pytest.approx(V_MAX, abs=1e-4)
    elif name == "stop":
        assert first[:, 0].min() == pytest.approx(-D_MAX, abs=1e-4)
        assert zs[-1, 2] == pytest.approx(0.0, abs=1e-3)
    else:
        assert np.abs(first[:, 1]).max() == pytest.approx(STEER_MAX, abs=1e-4)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(y0=st.floats(-5, 5), phi0=st.floats(-math.pi, math.pi), v0=st.floats(-0.5, 21.0),
       delta0=st.floats(-0.6, 0.6), v_ref=st.floats(0.0, 25.0), phi_ref=st.floats(-4.0, 4.0))
def test_bounds_hold_for_random_states_and_references(y0, phi0, v0, delta0, v_ref, phi_ref):
    """Whatever the state (speed and steering even slightly outside the limits) and the
    reference, the plan and the command respect every bound, and the status is recorded."""
    ctrl = _shared_ctrl()
    ctrl.reset()
    t = DT * np.arange(N + 1)
    ref = np.stack([v_ref * t * math.cos(phi_ref), v_ref * t * math.sin(phi_ref),
                    np.full_like(t, v_ref), np.full_like(t, phi_ref)], axis=1)
    res = ctrl.control(EgoState(0.0, y0, v0, phi0), ref, delta0)
    assert isinstance(res.status, str) and res.status
    check_result_within_limits(res, v0, min(max(delta0, -STEER_MAX), STEER_MAX))


_CTRL: list[NMPC] = []


def _shared_ctrl() -> NMPC:
    if not _CTRL:
        _CTRL.append(NMPC(UNTIMED))
    return _CTRL[0]


def test_heading_reference_across_pi_has_no_2pi_jump():
    """Driving along -x: the state's heading is -pi + 0.01, the reference's pi - 0.01."""
    ctrl = NMPC(UNTIMED)
    t = DT * np.arange(N + 1)
    ref = np.stack([-8.0 * t, np.zeros_like(t), np.full_like(t, 8.0),
                    np.full_like(t, math.pi - 0.01)], axis=1)
    res = ctrl.control([0.0, 0.0, 8.0, -math.pi + 0.01], ref, 0.0)
    assert res.fallback is None
    assert np.abs(res.inputs[:, 1]).max() < 0.05
    grid = ctrl.reference_on_grid(Traj(circle_traj().t_s, circle_traj().states), t_now_s=11.0,
                                  phi_now_rad=11.0 * 8.0 / 30.0)
    assert np.all(np.diff(grid[:, 3]) > 0) and np.all(np.diff(grid[:, 3]) < 0.05)
    assert abs(grid[0, 3] - 11.0 * 8.0 / 30.0) < 1e-9


def test_warm_start_needs_fewer_iterations_than_cold():
    z0 = np.array([0.0, 1.0, 7.0, 0.1])
    traj = circle_traj()
    warm_ctrl = NMPC(UNTIMED)
    first = warm_ctrl.control(z0, traj, 0.0, t_now_s=0.0)
    z1 = plant_step(z0, (first.command.v_mps - z0[2]) / DT, first.command.delta_rad)
    warm = warm_ctrl.control(z1, traj, first.command.delta_rad, t_now_s=DT)
    cold = NMPC(UNTIMED).control(z1, traj, first.command.delta_rad, t_now_s=DT)
    assert warm.fallback is None and cold.fallback is None
    assert warm.iterations < cold.iterations
    # Warm and cold agree on the (almost identical: the applied acceleration differs) problem.
    assert warm.command.delta_rad == pytest.approx(cold.command.delta_rad, abs=0.02)


def test_failure_falls_back_to_shifted_plan_then_brakes_and_reset_clears():
    ctrl = NMPC(UNTIMED)
    z = np.array([0.0, 0.5, 8.0, 0.0])
    good = ctrl.control(z, line_ref(0.0), 0.0)
    assert good.fallback is None and good.status == "Solve_Succeeded"
    plan = np.array(good.inputs)
    delta = good.command.delta_rad
    bad_ref = line_ref(0.1)
    bad_ref[5, 1] = np.nan
    for j in range(1, N):
        v = z[2]
        res = ctrl.control(z, bad_ref, delta)
        assert res.fallback == "shifted" and res.status == "invalid_input"
        assert ctrl.fallback_count == j
        assert res.command.delta_rad == pytest.approx(plan[j, 1], abs=1e-9)
        assert res.command.v_mps == pytest.approx(v + plan[j, 0] * DT, abs=1e-9)
        check_result_within_limits(res, v, delta)
        z = plant_step(z, plan[j, 0], res.command.delta_rad)
        delta = res.command.delta_rad
    # The last good plan is used up: brake at the maximum deceleration, steering held.
    for j in range(2):
        res = ctrl.control(z, bad_ref, delta)
        assert res.fallback == "brake" and ctrl.fallback_count == N + j
        assert res.command.delta_rad == pytest.approx(delta)
        assert res.command.v_mps == pytest.approx(max(z[2] - D_MAX * DT, 0.0))
        check_result_within_limits(res, z[2], delta)
        z = plant_step(z, (res.command.v_mps - z[2]) / DT, delta)
    # A non-finite state fails the same way (the last plan's prediction of the state stands in
    # for it, so the car does not stop dead); a good solve recovers.
    res = ctrl.control([np.nan, 0, np.nan, 0], line_ref(0.0), delta)
    assert res.fallback == "brake" and res.status == "invalid_input"
    assert res.command.v_mps == pytest.approx(max(z[2] - D_MAX * DT, 0.0))
    z = plant_step(z, (res.command.v_mps - z[2]) / DT, delta)
    count = ctrl.fallback_count
    ok = ctrl.control(z, line_ref(0.0), delta)
    assert ok.fallback is None and ctrl.fallback_count == count
    # reset(): counter and warm start cleared, i.e. the same result as a fresh controller.
    ctrl.reset()
    assert ctrl.fallback_count == 0
    after_reset = ctrl.control(z, line_ref(0.0), delta)
    fresh = NMPC(UNTIMED).control(z, line_ref(0.0), delta)
    assert after_reset.iterations == fresh.iterations
    np.testing.assert_allclose(after_reset.inputs, fresh.inputs, atol=1e-12)
    assert ctrl.control(z, bad_ref, delta).fallback == "shifted"
    ctrl.reset()
    assert ctrl.control(z, bad_ref, delta).fallback == "brake"  # no plan after reset


def test_solver_failure_is_recorded_and_falls_back():
    """IPOPT itself fails (iteration limit): the status is IPOPT's, the fallback applies."""
    ctrl = NMPC(NMPCConfig(max_iter=3, max_solve_time_s=None))
    z = np.array([0.0, 0.0, 8.0, 0.0])
    easy = ctrl.control(z, line_ref(0.0), 0.0)  # already on the reference: 1 iteration
    assert easy.fallback is None
    hard = ctrl.control(easy.predicted_states[1], line_ref(0.1, y=10.0), easy.command.delta_rad)
    assert hard.status == "Maximum_Iterations_Exceeded" and hard.fallback == "shifted"
    assert hard.command.delta_rad == pytest.approx(easy.inputs[1, 1])
    assert ctrl.fallback_count == 1
    check_result_within_limits(hard, easy.predicted_states[1, 2], easy.command.delta_rad)
    never = NMPC(NMPCConfig(max_iter=0, max_solve_time_s=None))
    res = never.control(z, line_ref(0.0, y=2.0), 0.1)
    assert res.status == "Maximum_Iterations_Exceeded" and res.fallback == "brake"
    assert res.command == Command(v_mps=pytest.approx(8.0 - D_MAX * DT), delta_rad=0.1)
    assert never.fallback_count == 1


def test_limits_from_object_and_keywords():
    @dataclass(frozen=True)
    class Limits:
        wheelbase_m: float = 3.0
        max_speed_mps: float = 10.0
        max_steer_rad: float = 0.3
        max_accel_mps2: float = 1.0
        max_decel_mps2: float = 2.0
        max_steer_rate_radps: float = 0.5

    ctrl = NMPC(UNTIMED, limits=Limits(), max_speed_mps=12.0)
    assert ctrl.limits.wheelbase_m == 3.0 and ctrl.limits.max_speed_mps == 12.0
    assert ctrl.limits.min_speed_mps == 0.0
    res = ctrl.control(EgoState(0.0, 0.0, 11.5, 0.0), line_ref(0.0, y=5.0, v=20.0), 0.0)
    assert np.all(res.inputs[:, 0] <= 1.0 + TOL) and np.all(np.abs(res.inputs[:, 1]) <= 0.3 + TOL)
    assert np.all(res.predicted_states[:, 2] <= 12.0 + TOL)
    assert np.all(np.abs(np.diff(res.inputs[:, 1])) <= 0.05 + TOL)
    with pytest.raises(AttributeError):
        NMPC(limits=object())
    with pytest.raises(ValueError):
        NMPCConfig(horizon_steps=1)
    with pytest.raises(ValueError):
        NMPC(max_steer_rad=-1.0)


def test_defaults_match_vehicle_params():
    pytest.importorskip("pybullet")
    from sim_pybullet.vehicle import VehicleParams

    assert NMPC(limits=VehicleParams()).limits == NMPC(UNTIMED).limits


def test_accepts_dynamics_vehicle_limits():
    dynamics = pytest.importorskip("observenet.dynamics")
    assert NMPC(limits=dynamics.VehicleLimits()).limits == NMPC(UNTIMED).limits
    assert NMPC(UNTIMED).limits == dynamics.VehicleLimits()  # the one limits type, its defaults


@pytest.mark.slow
def test_same_problem_as_python_control_and_faster():
    out = python_control_ratio(n_solves=1)
    assert out["python_control_success"]
    assert out["ours_objective"] == pytest.approx(out["python_control_objective"], rel=1e-4)
    assert out["max_input_difference"] < 0.01
    assert out["ratio"] > 10.0


def test_sqpmethod_alternative_tracks_and_fails_loudly():
    ctrl = NMPC(NMPCConfig(solver="sqpmethod", max_solve_time_s=None))
    zs, results, deltas = closed_loop(ctrl, _lateral_step_ref, [0.0, 0.0, 8.0, 0.0], 80)
    for i, res in enumerate(results):
        assert res.fallback is None, res.status
        check_result_within_limits(res, zs[i, 2], deltas[i])
    assert abs(zs[-1, 1] - 10.0) < 0.1
    never = NMPC(NMPCConfig(solver="sqpmethod", max_iter=0, max_solve_time_s=None))
    res = never.control([0.0, 0.0, 8.0, 0.0], line_ref(0.0, y=2.0), 0.0)
    assert res.fallback == "brake" and res.status == "Maximum_Iterations_Exceeded"


def test_result_is_frozen_and_command_shortcut():
    ctrl = NMPC(UNTIMED)
    res = ctrl.control(EgoState(0.0, 0.5, 8.0, 0.0, yaw_rate_radps=0.1), line_ref(0.0), 0.0)
    with pytest.raises(AttributeError):
        res.status = "x"  # type: ignore[misc]
    with pytest.raises(ValueError):
        res.inputs[0, 0] = 1.0
    assert res.command == NMPC(UNTIMED).command(EgoState(0.0, 0.5, 8.0, 0.0), line_ref(0.0), 0.0)
    with pytest.raises(ValueError):
        ctrl.control([0.0, 0.0, 8.0, 0.0], np.zeros((5, 3)), 0.0)


def test_planning_trajectory_in_ego_frame():
    """observenet.planning.trajectory.Trajectory (times relative to now, first sample at
    t = dt, ego frame): the state is [0, 0, v, 0] and the reference starts one step ahead."""
    trajectory = pytest.importorskip("observenet.planning.trajectory")
    t = DT * np.arange(1, 31)
    states = np.stack([8.0 * t, np.full_like(t, 0.5), np.full_like(t, 8.0), np.zeros_like(t)],
                      axis=1)
    traj = trajectory.Trajectory(t, states)
    ctrl = NMPC(UNTIMED)
    grid = ctrl.reference_on_grid(traj)
    np.testing.assert_allclose(grid[1:, 0], 8.0 * DT * np.arange(1, N + 1))
    res = ctrl.control(EgoState(0.0, 0.0, 8.0, 0.0), traj, 0.0)
    assert res.fallback is None and res.command.delta_rad > 0.0  # steers left, towards y = 0.5
    assert res.predicted_states[-1, 1] == pytest.approx(0.5, abs=0.2)
