"""The pass decision (observenet.planning.overtake): its view of the lanes on synthetic grids, its
phases on synthetic views, and, closed loop (slow), the three roads of the overtaking issue."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from observenet.eval.closed_loop import EvalConfigError, temporal_config
from observenet.perception import GridSpec
from observenet.planning import ReferencePath, TemporalConfig
from observenet.planning import overtake as ot
from sim_pybullet.state import VehicleLimits

SPEC = GridSpec()
LIM = VehicleLimits()
CFG = ot.OvertakeConfig(enabled=True)
FRONT = LIM.centre_offset_m + LIM.length_m / 2  # 3.55 m ahead of the rear axle


def test_the_body_s_front_and_rear_lie_where_its_box_puts_them():
    assert LIM.front_m == pytest.approx(3.55) and LIM.rear_m == pytest.approx(-0.95)
    assert LIM.front_m - LIM.rear_m == pytest.approx(LIM.length_m)
REAR = LIM.centre_offset_m - LIM.length_m / 2
STRAIGHT = ReferencePath(np.array([[-20.0, 0.0], [120.0, 0.0]]))


def box(grid: np.ndarray, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """Mark the cells whose centres lie in [x0, x1] x [y0, y1] (ego frame) occupied."""
    xy = SPEC.cell_to_xy(*np.indices(SPEC.shape).reshape(2, -1)).reshape(SPEC.shape + (2,))
    grid[(xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)] = 1.0
    return grid


def view_of(observed, predicted=None, *, times=(-2.0, 0.0), ego_s=100.0, route_left=500.0, path=STRAIGHT,
            seen=None):
    pred = np.zeros((0,) + SPEC.shape, np.float32) if predicted is None else np.asarray(predicted)
    return ot.lane_view(path, np.asarray(observed), np.asarray(times), pred, (np.arange(len(pred)) + 1) * 0.5,
                        spec=SPEC, limits=LIM, config=CFG,
                        seen=seen, ego_s_m=ego_s, ego_speed_mps=4.0, route_left_m=route_left, occupied_threshold=0.5,
                        predicted_threshold=0.3)


def empty() -> np.ndarray:
    return np.zeros(SPEC.shape, np.float32)


MOUNT = np.array([LIM.centre_offset_m, 0.0, 1.77])  # 0.25 m above a 1.52 m roof
BAND = (0.25, 1.52)


def seen(points, ranges, elevation_deg):
    return ot.seen_points(points, ranges, np.radians(elevation_deg), MOUNT, band_m=BAND, max_distance_m=50.0,
                          fov_half_deg=80.0, tolerance_m=0.8)


def test_a_ray_shows_the_stretch_where_it_runs_through_the_cars_height_band():
    n_az = 720
    ranges = np.full((2, n_az), np.inf)  # channels at -1 and -3 deg; nothing hit but ...
    ranges[1, 0] = 8.0 / math.cos(math.radians(3))  # ... the -3 deg ray ahead, by a car 8 m ahead of the sensor
    ahead = lambda d: [MOUNT[0] + d, 0.0]  # noqa: E731
    pts = np.array([ahead(6.0), ahead(11.0), ahead(20.0), ahead(45.0), ahead(49.0), [MOUNT[0], 20.0],
                    [-20.0, 2.0]])
    got = seen(pts, ranges, [-1.0, -3.0])
    # 6 m: the -3 deg ray, in the band from 4.8 m, hit at 8 m; 11 m: behind that car, and the -1 deg
    # ray is above the roofs until 14.3 m; 20 and 45 m: the -1 deg ray, over the car; 49 m from
    # the sensor is 50.3 m from the ego's origin, beyond the perception; beside the ego: the side
    # wedge the perception drops; behind: seen
    assert got.tolist() == [True, False, True, True, False, False, True]
    # a hit of the -1 deg ray at 30 m hides what lies behind it
    ranges[0, 0] = 30.0
    assert seen(np.array([ahead(25.0), ahead(40.0)]), ranges, [-1.0, -3.0]).tolist() == [True, False]
    assert not seen(np.array([ahead(20.0)]), ranges, [1.0, 3.0]).any()  # rays above the roofs show nothing


def test_the_leader_its_speed_and_the_free_passing_lane():
    old = box(empty(), 16.0, 20.5, -1.1, 1.1)  # 2 s ago, 4 m further back: 2 m/s
    new = box(empty(), 20.0, 24.5, -1.1, 1.1)
    v = view_of([old, new])
    assert v.leader_gap_m == pytest.approx(20.0 - FRONT, abs=0.9)
    assert v.leader_speed_mps == pytest.approx(2.0, abs=0.5)
    assert v.ego_lateral_m == pytest.approx(0.0, abs=1e-9)
    assert v.free_ahead_m >= CFG.clear_ahead_m  # to the grid's edge
    assert v.blocked_ahead_m > 50.0 and v.clear_behind

    # an oncoming car 30 m ahead in the passing lane blocks it from there
    onc = box(new.copy(), 33.0, 37.5, 2.4, 4.6)
    v2 = view_of([old, onc])
    assert v2.free_ahead_m == pytest.approx(33.0 - FRONT, abs=0.9)
    assert v2.blocked_ahead_m == pytest.approx(33.0 - REAR, abs=0.9)
    # ... and so does a prediction of one, in a frame of the first predicted_horizon_s (1 s) ...
    pred = np.stack([empty(), box(empty(), 8.0, 12.5, 2.4, 4.6)])
    v3 = view_of([old, new], pred)
    assert v3.blocked_ahead_m == pytest.approx(8.0 - REAR, abs=0.9)
    # ... but not in a later one, nor the leader's edge predicted one sample into the lane
    assert view_of([old, new], np.stack([empty(), empty(), pred[1]])).blocked_ahead_m > 50.0
    assert CFG.lane_offset_m + ot.PASSING_LANE_SAMPLES_M[0] == pytest.approx(2.6)  # the inner sample
    askew = box(empty(), 8.0, 30.0, -1.1, 2.8)  # reaches the inner sample only
    assert view_of([old, new], np.stack([askew])).blocked_ahead_m > 50.0
    # where the scan saw nothing of the passing lane beyond 30 m, it is not free beyond: no start
    # on what is unseen
    v4 = view_of([old, new], seen=lambda xy: xy[:, 0] < 30.0)
    assert v4.free_ahead_m == pytest.approx(30.0 - FRONT, abs=0.9)
    assert v4.blocked_ahead_m > 50.0  # hidden is not blocked: a pass under way is not aborted on it


def gated_view_of(observed, predicted):
    return ot.lane_view(STRAIGHT, np.asarray(observed), np.array([-2.0, 0.0]), np.asarray(predicted),
                        (np.arange(len(predicted)) + 1) * 0.5, spec=SPEC, limits=LIM, config=CFG, seen=None,
                        ego_s_m=100.0, ego_speed_mps=4.0, route_left_m=500.0, occupied_threshold=0.5,
                        predicted_threshold=0.3, reach_speed_mps=17.0, reach_margin_m=2.0)


def test_the_reach_gate_drops_the_leaders_blur_and_roadside_sources_and_keeps_an_oncoming_car():
    old = box(empty(), 16.0, 20.5, -1.1, 1.1)  # the leader at 2 m/s, its front cells moving
    new = box(empty(), 20.0, 24.5, -1.1, 1.1)
    blur = np.stack([box(empty(), 20.0, 30.0, 1.2, 3.8)])  # its cells smeared past the centre line, 0.5 s on
    assert view_of([old, new], blur).blocked_ahead_m == pytest.approx(20.0 - REAR, abs=0.9)  # ungated: blocks
    # gated: the leader, in its own lane, is no source, and the grid's border (51 m) is out of
    # reach within 0.5 s
    assert gated_view_of([old, new], blur).blocked_ahead_m > 50.0
    # nor is something newly in view by the road, 7 m left of the route (within 10.5 m of the blur)
    kerb = box(new.copy(), 10.0, 14.0, 6.5, 8.0)
    assert gated_view_of([old, kerb], blur).blocked_ahead_m > 50.0
    # an oncoming car that came into view in the passing lane (40 m ahead now, out of the grid 2 s
    # ago) and is predicted 5 m nearer 0.5 s on: within reach of its own cells, it blocks
    onc = box(new.copy(), 40.0, 44.5, 2.4, 4.6)
    onc_pred = np.stack([box(empty(), 35.0, 39.5, 2.4, 4.6)])
    assert gated_view_of([old, onc], onc_pred).blocked_ahead_m == pytest.approx(35.0 - REAR, abs=0.9)
    # a car predicted where nothing that moved could be (a phantom 10 m ahead) is gated out
    phantom = np.stack([box(empty(), 8.0, 12.5, 2.4, 4.6)])
    assert view_of([old, new], phantom).blocked_ahead_m < 10.0
    assert gated_view_of([old, new], phantom).blocked_ahead_m > 50.0


def test_a_car_astride_the_centre_line_blocks_the_passing_lane():
    parked = box(empty(), 10.0, 14.5, 1.4, 3.6)
    assert view_of([parked, parked]).blocked_ahead_m < 15.0
    wall = box(empty(), 5.0, 60.0, 5.6, 6.4)  # beyond the passing lane's left edge (5.25 m)
    assert view_of([wall, wall]).blocked_ahead_m > 50.0


def test_traffic_behind_in_the_passing_lane_keeps_the_ego_in_its_lane():
    new = box(empty(), 20.0, 24.5, -1.1, 1.1)
    v = view_of([new, box(new.copy(), -12.0, -7.5, 2.4, 4.6)])
    assert not v.clear_behind


def lane_view(**kw) -> ot.LaneView:
    """A synthetic view: a leader 15 m ahead at 4 m/s, the passing lane free, the own lane free
    except for the leader."""
    stations = np.arange(-40.0, 56.0, ot.STATION_STEP_M)
    base = dict(ego_s_m=100.0, ego_lateral_m=0.0, ego_speed_mps=4.5, leader_gap_m=15.0, leader_speed_mps=4.0, free_ahead_m=45.0,
                blocked_ahead_m=55.0, clear_behind=True, stations_m=stations,
                own_lane_free=np.ones(len(stations), bool), route_left_m=500.0)
    base.update(kw)
    return ot.LaneView(**base)


def run_phases(views_and_times, ref=10.0, cfg=CFG, state=None):
    state = state or ot.PassState()
    out = []
    for t, v in views_and_times:
        state = ot.decide(state, v, t, ref, LIM, cfg)
        out.append(state)
    return out


def test_a_pass_runs_through_its_phases_and_is_counted():
    views = [(0.0, lane_view()), (1.0, lane_view(ego_s_m=104.0)), (2.0, lane_view(ego_s_m=108.0))]
    states = run_phases(views)
    assert [s.phase for s in states] == ["following", "following", "pulling_out"]  # followed 1.5 s first
    assert ot.path_offset_m(states[-1], CFG) == CFG.lane_offset_m
    s = states[-1]
    # in the passing lane: passing; the leader (carried on at 4 m/s) beside, then passed
    s = ot.decide(s, lane_view(ego_s_m=118.0, ego_lateral_m=3.2, leader_gap_m=None), 3.0, 10.0, LIM, CFG)
    assert s.phase == "passing"
    leader_rear = 108.0 + FRONT + 15.0 + 4.0 * (6.0 - 2.0)  # the tracked leader at t = 6 s
    ego_s = leader_rear + LIM.length_m + CFG.return_gap_m - REAR + 0.5
    s = ot.decide(s, lane_view(ego_s_m=ego_s - 2.0, ego_lateral_m=3.5, leader_gap_m=None), 6.0 - 0.2, 10.0, LIM, CFG)
    assert s.phase == "passing"  # not yet return_gap_m ahead
    s = ot.decide(s, lane_view(ego_s_m=ego_s, ego_lateral_m=3.5, leader_gap_m=None), 6.0, 10.0, LIM, CFG)
    assert s.phase == "returning" and ot.path_offset_m(s, CFG) == 0.0
    s = ot.decide(s, lane_view(ego_s_m=ego_s + 10, ego_lateral_m=0.3, leader_gap_m=None), 7.5, 10.0, LIM, CFG)
    assert (s.phase, s.completed, s.aborted) == ("following", 1, 0)


def test_the_ego_lane_must_be_free_to_return():
    stations = np.arange(-40.0, 56.0, ot.STATION_STEP_M)
    free = np.ones(len(stations), bool)
    free[(stations > REAR - 2.0) & (stations < REAR - 1.0)] = False  # a car 1-2 m behind the ego's rear
    s = ot.PassState(phase="passing", leader_s_m=100.0, leader_speed_mps=0.0, leader_t_s=0.0)
    far = 100.0 + LIM.length_m + CFG.return_gap_m - REAR + 1.0
    assert ot.leader_passed(s, lane_view(ego_s_m=far), 0.0, LIM, CFG)
    assert not ot.leader_passed(s, lane_view(ego_s_m=far, own_lane_free=free), 0.0, LIM, CFG)


def test_a_car_in_the_passing_lane_aborts_the_pass_and_holds_the_next_one_off():
    # the leader where lane_view() sees it (118.55 m) at 10.5 s
    s = ot.PassState(phase="pulling_out", since_s=10.0, started_s=10.0, leader_s_m=100.0 + FRONT + 15.0 - 2.0,
                     leader_speed_mps=4.0, leader_t_s=10.0, leader_since_s=5.0)
    car = lane_view(ego_lateral_m=1.5, blocked_ahead_m=30.0)
    confirm = replace(CFG, conflict_confirm_s=0.1)  # with it, one blocked frame is not enough
    assert ot.decide(s, car, 10.4, 10.0, LIM, confirm).phase == "pulling_out"
    assert ot.decide(ot.decide(s, car, 10.4, 10.0, LIM, confirm), car, 10.5, 10.0, LIM, confirm).phase == "aborted"
    s = ot.decide(s, car, 10.5, 10.0, LIM, CFG)
    assert (s.phase, s.aborted, s.retry_at_s) == ("aborted", 1, 10.5 + CFG.retry_after_s)
    assert ot.target_speed_mps(s, car, 10.5, 10.0, LIM, ot.OvertakeConfig()) == pytest.approx(4.0)  # falls in behind the leader
    assert ot.path_offset_m(s, CFG) == 0.0
    s = ot.decide(s, lane_view(ego_lateral_m=0.2, blocked_ahead_m=30.0), 11.0, 10.0, LIM, CFG)
    assert s.phase == "following"
    s = ot.decide(s, lane_view(), 11.2, 10.0, LIM, CFG)
    assert s.phase == "following"  # within retry_after_s of the abort
    s = ot.decide(s, lane_view(), 11.6, 10.0, LIM, CFG)
    assert s.phase == "pulling_out"
    # a pass that takes too long is given up
    assert s.conflict_since_s is None  # the new pass forgets the last one's car
    s = ot.decide(s, lane_view(ego_lateral_m=3.4), 12.0, 10.0, LIM, CFG)
    assert s.phase == "passing"
    # a blocked frame between free ones is no conflict
    flicker = run_phases([(12.1, lane_view(ego_lateral_m=3.4, blocked_ahead_m=30.0)), (12.2, lane_view(ego_lateral_m=3.4)),
                          (12.3, lane_view(ego_lateral_m=3.4, blocked_ahead_m=30.0))], state=s, cfg=confirm)
    assert [x.phase for x in flicker] == ["passing"] * 3 and flicker[-1].conflict_since_s == 12.3
    s = ot.decide(s, lane_view(ego_lateral_m=3.4, leader_gap_m=None), 11.6 + CFG.max_pass_s + 0.1, 10.0, LIM, CFG)
    assert (s.phase, s.aborted) == ("aborted", 2)


@pytest.mark.parametrize("change, starts", [
    ({}, True),
    ({"leader_gap_m": CFG.trigger_gap_m + 1.0}, False),  # too far to be followed
    ({"leader_speed_mps": 7.5}, False),  # not slow: above 0.7 of 10 m/s
    ({"free_ahead_m": CFG.clear_ahead_m - 1.0}, False),  # not seen free far enough
    ({"clear_behind": False}, False),  # traffic coming up in the passing lane
    ({"route_left_m": 50.0}, False),  # the route ends before the pass would
    ({"leader_gap_m": None}, False),
    ({"ego_speed_mps": 6.0}, False),  # still closing in on the leader
    ({"ego_lateral_m": 1.0}, False),  # not in its lane
    ({"leader_speed_mps": 0.0, "ego_speed_mps": 1.0}, True),  # a car stopped in the lane is passed
    ({"leader_speed_mps": -8.0}, False),  # one coming at the ego in its lane is not
])
def test_the_start_rule(change, starts):
    assert ot.may_start(lane_view(**change), 10.0, LIM, CFG) is starts


def test_the_unseen_traffic_assumption_costs_passes():
    """With a car assumed just beyond the visible 45 m at 12 m/s, a pass of a 4 m/s leader 15 m
    ahead at 10 m/s (9.7 s, 213 m of closing) does not fit in the view: no start."""
    strict = replace(CFG, unseen_speed_mps=12.0)
    v = lane_view()
    assert ot.may_start(v, 10.0, LIM, CFG)
    assert not ot.may_start(v, 10.0, LIM, strict)
    duration = ot.pass_duration_s(v.leader_gap_m, v.leader_speed_mps, 10.0, LIM, CFG)
    assert duration == pytest.approx(2 * CFG.lane_change_s + (15.0 + 2 * LIM.length_m + CFG.return_gap_m) / 6.0)
    assert (10.0 + 12.0) * duration > v.free_ahead_m
    assert ot.pass_duration_s(15.0, 10.0, 10.0, LIM, CFG) == math.inf


def test_the_pass_speed_gain_holds_while_pulling_out_and_passing_and_shortens_the_pass():
    fast = replace(CFG, pass_speed_gain_mps=3.0)
    speeds = {phase: ot.target_speed_mps(ot.PassState(phase=phase, leader_speed_mps=4.0), lane_view(), 0.0, 10.0,
                                         LIM, fast)
              for phase in ot.PHASES}
    assert speeds == {"following": 10.0, "pulling_out": 13.0, "passing": 13.0, "returning": 10.0, "aborted": 4.0}
    v = lane_view(free_ahead_m=200.0)
    # 15 m behind a 4 m/s leader: 9.7 s at 10 m/s, 8.1 s at 13 m/s. With a car assumed unseen
    # beyond the visible 200 m at 11.5 m/s, the faster pass fits and the other does not.
    assert ot.pass_duration_s(15.0, 4.0, 13.0, LIM, CFG) == pytest.approx(
        2 * CFG.lane_change_s + (15.0 + 2 * LIM.length_m + CFG.return_gap_m) / 9.0)
    unseen = 200.0 / ot.pass_duration_s(15.0, 4.0, 13.0, LIM, CFG) - 13.0 - 0.1
    assert unseen == pytest.approx(11.5, abs=0.1)
    assert ot.may_start(v, 10.0, LIM, replace(fast, unseen_speed_mps=unseen))
    assert not ot.may_start(v, 10.0, LIM, replace(CFG, unseen_speed_mps=unseen))
    with pytest.raises(ValueError, match="pass_speed_gain_mps"):
        ot.OvertakeConfig(pass_speed_gain_mps=-1.0)


def test_after_an_abort_the_ego_drops_behind_the_leader_and_a_cut_in_keeps_the_pass_speed():
    cfg = replace(CFG, pass_speed_gain_mps=3.0)
    s = ot.PassState(phase="aborted", leader_s_m=100.0, leader_speed_mps=5.0, leader_t_s=0.0)
    # the leader's rear at 105 m at t=1; the ego's front at 104 m: 1 m behind it
    v = lane_view(ego_s_m=104.0 - FRONT)
    assert ot.past_leader_m(s, v, 1.0, LIM) == pytest.approx(-1.0)
    assert ot.past_leader_m(ot.PassState(), v, 1.0, LIM) == -math.inf
    # the ego's front ``past`` m past the leader's rear (105 m at t=1); -inf: no leader tracked
    def speed(state, past):
        state = replace(state, leader_s_m=None) if past == -math.inf else state
        ego_s_m = 105.0 + (0.0 if past == -math.inf else past) - FRONT
        return ot.target_speed_mps(state, lane_view(ego_s_m=ego_s_m), 1.0, 10.0, LIM, cfg)

    # beside the leader: 2 m/s slower than it, so as to drop back; behind it: its speed
    assert speed(s, 2.0) == pytest.approx(3.0) and speed(s, -1.0) == pytest.approx(5.0)
    # a cut-in beside the leader keeps the pass speed until it is two lengths and the gap past it
    back = replace(s, phase="returning")
    assert speed(back, 2 * LIM.length_m + cfg.return_gap_m - 0.1) == pytest.approx(13.0)
    assert speed(back, 2 * LIM.length_m + cfg.return_gap_m + 0.1) == pytest.approx(10.0)
    assert speed(back, -math.inf) == pytest.approx(10.0)
    with pytest.raises(ValueError, match="fall_back_speed_mps"):
        ot.OvertakeConfig(fall_back_speed_mps=-1.0)


def test_beside_the_ego_the_leader_is_tracked_on_the_ego_s_lane_as_it_speeds_up():
    # tracked at 4 m/s when it went out of the 'ahead' sample at t=0, the leader's rear at 100 m;
    # it drives 5.5 m/s. The ego's lane shows its 4.5 m body every 0.1 s (to the station step).
    state = ot.PassState(phase="passing", leader_s_m=100.0, leader_speed_mps=4.0, leader_t_s=0.0)
    stations = np.arange(-40.0, 56.0, ot.STATION_STEP_M)
    for k in range(1, 31):
        t = 0.1 * k
        ego_s, rear = 97.0 + 9.0 * t, 100.0 + 5.5 * t
        r = stations + ego_s
        v = lane_view(ego_s_m=ego_s, ego_lateral_m=3.5, leader_gap_m=None, stations_m=stations,
                      own_lane_free=~((r >= rear - 0.2) & (r <= rear + LIM.length_m)))
        assert ot.beside_rear_m(state, v, t) == pytest.approx(rear, abs=ot.STATION_STEP_M)
        assert ot.track_leader(state, v, t, LIM) == state  # off: carried on
        state = ot.track_leader(state, v, t, LIM, beside=True)
    # carried on at 4 m/s it would be 4.5 m behind; the track is within a metre and 0.5 m/s
    assert state.leader_at(3.0) == pytest.approx(100.0 + 5.5 * 3.0, abs=1.0)
    assert state.leader_speed_mps == pytest.approx(5.5, abs=0.5)
    # nothing in the ego's lane near where the leader should be: carried on, unchanged
    empty_lane = lane_view(ego_s_m=130.0, leader_gap_m=None, stations_m=stations,
                           own_lane_free=np.ones(len(stations), bool))
    assert ot.beside_rear_m(state, empty_lane, 3.1) is None
    assert ot.track_leader(state, empty_lane, 3.1, LIM, beside=True) == state
    with pytest.raises(ValueError, match="track_beside"):
        ot.OvertakeConfig(track_beside=1)


def test_short_of_the_leader_s_rear_the_pass_is_never_committed():
    # the ego's front 1 m short of a 4 m/s leader's rear, 3 m/s faster, a car ahead. By the times
    # alone it would commit: gaining 11 m at 3 m/s^2 (1.89 s) beats braking the 3 m/s away at
    # 3 m/s^2 (2.0 s). Short of the leader's rear it aborts: falling back is only not closing in.
    s = ot.PassState(phase="passing", started_s=0.0, leader_s_m=100.0 + FRONT + 1.0, leader_speed_mps=4.0,
                     leader_t_s=1.0, leader_since_s=0.0)
    v = lane_view(ego_lateral_m=3.5, ego_speed_mps=7.0, leader_gap_m=1.0, blocked_ahead_m=30.0)
    assert not ot.committed(s, v, 1.0, LIM, CFG)
    assert ot.decide(s, v, 1.0, 10.0, LIM, CFG).phase == "aborted"


def test_a_car_crossing_the_lane_is_no_leader_to_pass():
    views = [(0.1 * i, lane_view(leader_gap_m=12.0 if i < 10 else None, leader_speed_mps=0.0)) for i in range(25)]
    assert all(s.phase == "following" for s in run_phases(views))  # seen ahead 0.9 s < min_follow_s


def test_overtake_settings_are_checked_and_named():
    assert TemporalConfig(overtake={"enabled": True}).overtake.enabled
    assert temporal_config({"overtake": {"enabled": True, "clear_ahead_m": 35.0}}).overtake.clear_ahead_m == 35.0
    with pytest.raises(EvalConfigError, match=r"temporal\.overtake.*enabld"):
        temporal_config({"overtake": {"enabld": True}})
    with pytest.raises(EvalConfigError, match=r"temporal\.overtake.*slow_ratio"):
        temporal_config({"overtake": {"slow_ratio": 1.5}})
    with pytest.raises(ValueError, match="unseen_speed_mps"):
        ot.OvertakeConfig(unseen_speed_mps=-1.0)
    with pytest.raises(ValueError, match="lane_keep_overhang_m"):
        ot.OvertakeConfig(lane_keep_overhang_m=math.nan)


def test_the_lane_keeping_kerb_holds_outside_the_two_phases_that_use_the_passing_lane():
    keep = replace(CFG, lane_keep_overhang_m=0.25)
    kerbs = {p: ot.left_kerb_m(ot.PassState(phase=p), keep) for p in ot.PHASES}
    assert kerbs == {"following": 2.0, "pulling_out": None, "passing": None, "returning": 2.0, "aborted": 2.0}
    assert all(ot.left_kerb_m(ot.PassState(phase=p), CFG) is None for p in ot.PHASES)  # off by default


# -- closed loop: the roads of the issue --------------------------------------------------------

EGO_SPEED_MPS = 10.0
LEADER_SPEED_MPS = 4.0
ONCOMING_SPEED_MPS = 10.0
LEADER_GAP_M = 20.0


def road(oncoming_at: tuple[float, float] | None = None, leader_from_mps: float = EGO_SPEED_MPS):
    """A straight two-lane road without scenery: the ego at 10 m/s and a leader 20 m ahead that
    slows from ``leader_from_mps`` to 4 m/s at 1 m/s^2, so that the ego settles behind it (the
    start rule wants the ego following, not closing in at speed); with ``oncoming_at=(t_s,
    x_m)`` an oncoming car at 10 m/s that is at road station x_m at t_s."""
    from sim_pybullet.layout import Road
    from sim_pybullet.scenarios.base import EGO_START_S_M, ScenarioBuilder
    from sim_pybullet.scenarios.encounters import oncoming
    from sim_pybullet.traffic import SpeedProfile

    b = ScenarioBuilder("overtake", 0)
    main = Road("main", (0.0, 0.0), 0.0, 420.0)
    b.layout.roads.append(main)
    b.add_agent("lead", main.lane_route(0, s0_m=EGO_START_S_M + LEADER_GAP_M),
                SpeedProfile.ramp(leader_from_mps, LEADER_SPEED_MPS, 1.0))
    if oncoming_at is not None:
        t_a, x_a = oncoming_at
        k = ONCOMING_SPEED_MPS / EGO_SPEED_MPS  # its position: meet + 5 + v (t_meet - t)
        meet = (x_a - 5.0 + ONCOMING_SPEED_MPS * t_a + EGO_START_S_M * k) / (1.0 + k)
        oncoming(b, main, 0.0, EGO_SPEED_MPS, name="oncoming", meet_s_m=meet, speed_mps=(ONCOMING_SPEED_MPS,) * 2)
    return b.build(main.lane_route(0, s1_m=300.0), EGO_SPEED_MPS, episode_s=60.0)


def drive(scenario, ticks, builder: str = "oracle_cv", cfg: ot.OvertakeConfig = CFG):
    """Closed loop with the pass on, by default with the causal oracle (what is in view, carried
    on at constant velocity): (log arrays, phases per tick, driver)."""
    from observenet.data.generate import perception_ray_region
    from observenet.drivers import const_vel_driver, oracle_driver
    from observenet.perception import PerceptionConfig
    from sim_pybullet.lidar import LidarConfig
    from sim_pybullet.runner import run_episode
    from observenet.control import NMPCConfig

    build = {"oracle_cv": lambda **kw: oracle_driver(causal=True, **kw), "const_vel": const_vel_driver}[builder]
    driver = build(temporal=TemporalConfig(overtake=cfg), nmpc=NMPCConfig(max_solve_time_s=None))
    with scenario as sc:
        log = run_episode(sc, driver, lidar_config=LidarConfig(region=perception_ray_region(PerceptionConfig())),
                          lidar_rng=np.random.default_rng(0), max_ticks=ticks)
    assert log.error is None, log.error
    phases = [ot.PHASES[i] for i in driver.stats.tick_series()["pass_phase"]]
    assert len(phases) == len(log.t_s)
    return log, log.arrays(), phases, driver


def first(phases, name) -> int:
    return phases.index(name) if name in phases else -1


@pytest.mark.slow
@pytest.mark.parametrize("builder", ["oracle_cv", "const_vel"])
def test_the_ego_passes_a_slow_leader_on_an_empty_road_and_returns_to_its_lane(builder):
    # const_vel: its extrapolation of the leader drifts into the passing lane as the ego pulls
    # out; counted at every frame it aborts every pass on this road (docs/experiments). Pulling
    # out at the leader's speed, falling back is sooner than cutting in, so a phantom left
    # there aborts the pass: 2 of them (8.8 s, 14.9 s) before the third pass completes
    log, arr, phases, driver = drive(road(), 300, builder)
    assert log.collisions == 0
    order = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    aborts = driver.stats.counters["passes_aborted"]
    assert aborts == order.count("aborted") and aborts <= (0 if builder == "oracle_cv" else 2)
    last = len(order) - 1 - order[::-1].index("pulling_out")  # the pass that completed
    assert order[last:last + 4] == ["pulling_out", "passing", "returning", "following"], order
    assert order[0] == "following" and driver.stats.counters["passes_completed"] >= 1
    ego, lead = arr["ego"][-1], arr["agents"][-1, 0]
    assert ego[0] > lead[0] + LIM.length_m  # ahead of the leader
    # back in its lane (the road's lane 0), the body inside it, when the pass ends ...
    back = phases.index("following", first(phases, "returning"))
    assert abs(arr["ego"][back, 1] - (-1.75)) < 0.6
    # ... and at the end clear of the passing lane, on its own side: the planner drifts right after
    # the pass (0.7 m at 30 s for both drivers with casadi 3.8.2, numpy 2.4.6, scipy 1.17.1)
    assert ego[1] + LIM.width_m / 2 < 0.0 and abs(ego[1] - (-1.75)) < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("builder", ["oracle_cv", "const_vel"])
def test_closing_in_on_a_slow_leader_the_ego_keeps_to_its_lane_until_the_pass_starts(builder):
    # a 4 m/s leader met at 6 m/s closing speed: the planner alone swerves around it into the
    # passing lane (the warm-up's plain DWA and the shifted paths); with lane_keep_overhang_m
    # the body's left edge stays within it of the centre line until pulling_out (without: 1.06-
    # 1.17 m beyond it)
    cfg = replace(CFG, lane_keep_overhang_m=0.0)
    log, arr, phases, _ = drive(road(leader_from_mps=LEADER_SPEED_MPS), 120, builder, cfg)
    assert log.collisions == 0
    until = first(phases, "pulling_out") if "pulling_out" in phases else len(phases)
    assert until > 40  # followed for a while: meaningful
    left_edge = arr["ego"][:until, 1] - (-1.75) + 0.5 * LIM.width_m  # from the route (lane 0's centre)
    assert left_edge.max() <= 1.75 + cfg.lane_keep_overhang_m + 0.15  # NMPC tracking error
    gap = arr["agents"][:until, 0, 0] - arr["ego"][:until, 0]
    assert gap.min() > LIM.length_m  # it slowed down behind the leader instead


@pytest.mark.slow
def test_the_ego_waits_for_an_oncoming_car_in_view_then_passes():
    # the leader is slow (< 7 m/s) from 3 s and followed from 2 s (the end of the warm-up): the
    # pass may start from 3.5 s. The oncoming car is 45 m ahead at 2 s and goes by at ~4.5 s
    log, arr, phases, driver = drive(road(oncoming_at=(2.0, 74.0)), 350)
    assert log.collisions == 0
    ego_x, onc_x = arr["ego"][:, 0], arr["agents"][:, 1, 0]
    gap_to_leader = arr["agents"][:, 0, 0] - ego_x
    # meaningful: the ego stood close behind the leader with the oncoming car in view
    waiting = [i for i, p in enumerate(phases) if p == "following" and gap_to_leader[i] < 25.0
               and 0.0 < onc_x[i] - ego_x[i] < 45.0 and arr["agents"][i, 0, 3] < 7.0]
    assert waiting, "the oncoming car was never in view behind the leader"
    pull = first(phases, "pulling_out")
    assert pull > 0 and onc_x[pull] < ego_x[pull], "pulled out with the oncoming car still ahead"
    assert driver.stats.counters["passes_completed"] >= 1


@pytest.mark.slow
def test_an_oncoming_car_appearing_mid_pass_aborts_it_behind_the_leader():
    # where and when the ego pulls out on the empty road; the oncoming car is then placed to
    # enter the lidar's 50 m half a second later (the simulation is deterministic up to then)
    _, arr0, phases0, _ = drive(road(), 200)
    pull = first(phases0, "pulling_out")
    assert pull > 0
    t_seen = arr0["t_s"][pull] + 0.5
    x_seen = arr0["ego"][pull, 0] + 0.5 * arr0["ego"][pull, 2] + 56.0
    log, arr, phases, driver = drive(road(oncoming_at=(t_seen, x_seen)), 300)
    assert phases[pull] == "pulling_out"
    assert "aborted" in phases[pull:]
    assert driver.stats.counters["passes_aborted"] >= 1
    assert log.collisions == 0
    # when the oncoming car goes by, the ego is in its lane behind the leader
    ego_x, onc_x, lead_x = arr["ego"][:, 0], arr["agents"][:, 1, 0], arr["agents"][:, 0, 0]
    by = int(np.argmax(onc_x < ego_x))
    assert by > 0
    assert ego_x[by] < lead_x[by] and abs(arr["ego"][by, 1] - (-1.75)) < 1.0


def test_the_pass_report_lists_phase_changes_and_when_oncoming_cars_came_in_range():
    from observenet.eval.report_passes import describe, oncoming_in_range, phase_changes

    t = np.arange(6) * 0.1
    phases = [0, 0, 1, 1, 4, 0]  # following, pulling out, aborted, following
    ego = np.zeros((6, 5))
    ego[:, 0] = 10.0 * t
    agents = np.zeros((6, 2, 4))
    agents[:, 0] = [[80.0 - 10 * ti, 3.5, math.pi, 10.0] for ti in t]  # oncoming, 75-80 m ahead
    agents[3:, 0, 0] = 45.0  # within 50 m from tick 3
    agents[:, 1] = [[20.0 + 4 * ti, 0.0, 0.0, 4.0] for ti in t]  # the leader, same direction
    nan = float("nan")
    series = {"t_s": t, "ego": ego, "agents": agents, "pass_phase": np.array(phases),
              "pass_free_ahead_m": np.full(6, 45.0), "pass_blocked_ahead_m": np.array([55, 55, 55, 30, 30, 30.0]),
              "pass_leader_gap_m": np.full(6, 12.0), "pass_leader_speed_mps": np.array([4.0] * 5 + [nan])}
    changes = phase_changes(series)
    assert [(c["t_s"], c["phase"]) for c in changes] == [(0.2, "pulling_out"), (0.4, "aborted"), (0.5, "following")]
    assert changes[1]["blocked_ahead_m"] == 30.0
    assert oncoming_in_range(series) == [(0, pytest.approx(0.3))]
    text = describe(series)
    assert "pulling_out" in text and "oncoming agent 0" in text and text.index("pulling_out") < text.index("oncoming")


def test_alongside_the_leader_a_car_ahead_makes_the_ego_cut_in_not_fall_back():
    # the leader's rear 2 m behind the ego's front, the ego 6 m/s faster: cutting in ahead
    # (8 m to gain: 1.06 s at 3 m/s^2) is sooner than falling back (3 m to lose from +6 m/s at
    # 3 m/s^2: 4.45 s), so the car ahead sends it back to the route at once
    s = ot.PassState(phase="passing", started_s=0.0, leader_s_m=100.0 + FRONT - 2.0, leader_speed_mps=4.0,
                     leader_t_s=1.0, leader_since_s=0.0)
    alongside = lane_view(ego_lateral_m=3.5, ego_speed_mps=10.0, leader_gap_m=None, blocked_ahead_m=30.0)
    assert ot.committed(s, alongside, 1.0, LIM, CFG)
    got = ot.decide(s, alongside, 1.0, 10.0, LIM, CFG)
    assert got.phase == "returning" and ot.path_offset_m(got, CFG) == 0.0
    assert ot.target_speed_mps(got, alongside, 1.0, 10.0, LIM, ot.OvertakeConfig()) == 10.0  # the reference speed, not the leader's
    assert ot.decide(s, replace(alongside, blocked_ahead_m=57.0), 1.0, 10.0, LIM, CFG).phase == "passing"
    # the same place at the leader's speed: falling back (3 m from standstill relative: 1.41 s)
    # is sooner than gaining 8 m (2.31 s), so it aborts
    slow = replace(alongside, ego_speed_mps=4.0)
    assert not ot.committed(s, slow, 1.0, LIM, CFG)
    assert ot.decide(s, slow, 1.0, 10.0, LIM, CFG).phase == "aborted"
    # far behind the leader, the same car ahead aborts the pass
    behind = replace(alongside, ego_s_m=80.0)
    assert not ot.committed(s, behind, 1.0, LIM, CFG)
    assert ot.decide(s, behind, 1.0, 10.0, LIM, CFG).phase == "aborted"


def test_an_evaluation_with_the_pass_on_records_its_phase_and_counts(tmp_path):
    from observenet.eval.closed_loop import EvalSpec, evaluate

    spec = EvalSpec(scenarios=("overtake",), drivers=("oracle_cv",), seeds=1, out_dir=str(tmp_path), max_ticks=25,
                    temporal={"overtake": {"enabled": True}})
    row = evaluate(spec, progress=False)["rows"][0]
    assert not row.get("error"), row
    assert (row["passes_completed"], row["passes_aborted"]) == (0, 0)
    npz = np.load(tmp_path / "series" / "overtake_oracle_cv_seed000.npz")
    phase = npz["pass_phase"]
    assert phase.shape == (25,) and set(phase.tolist()) <= set(range(len(ot.PHASES)))
    assert np.isnan(npz["pass_free_ahead_m"][:20]).all()  # the warm-up's 2 s: no view yet
    assert np.isfinite(npz["pass_free_ahead_m"][20:]).all()
