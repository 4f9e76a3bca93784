"""The temporal state trajectory planner of eqs. 7-8: DWA run frame by frame along the
predicted observations, each step starting where the previous one ended.

Everything is in the ego frame at the planning time t (the frame of the predicted grids).
Frames: the memory's grids ``I^{<t - tau_i .. t>}`` at times <= 0 and the predicted grids
``Î^{<t+1 .. t+K>}`` at ``k * frame_dt_s``, k = 1..K.

Eq. 7, ``z^{<t+k>} = f(Î^{<t-tau_i, t+k>}, z^{<t+k-1>})``: step k runs the DWA from the state
``z^{<t+k-1>}`` that step k-1 reached (step 1 from the measured state), at time
``(k-1) frame_dt_s``, over its usual ``sim_time_s``. Every candidate state at time
``t + tau`` is checked against the obstacle field for ``t + tau``, linearly interpolated
between the two nearest frames (``DWAPlanner.plan_in_time``): a candidate is rejected if it
would meet an obstacle where the obstacle will be, not where it is now. The chosen candidate
is followed for one frame, ``frame_dt_s``, which gives ``z^{<t+k>}`` and the steering there.

Eq. 8, what each sum contributes here:

- ``sum_{t=-tau_i}^{0} DWA(I^{<t>}, z^{<t>})`` (observed frames):
  * the newest observed grid (time <= 0) is the first frame of the space-time field, so the
    segment before ``t + frame_dt_s`` is checked against what is observed now, blended toward
    ``Î^{<t+1>}``; with no predicted frames at all, the planner is plain DWA on it;
  * the older frames, warped into the ego frame at t, supply a static layer: a cell occupied
    in every observed frame (``static_min_frames`` of them at least) is a static obstacle seen
    persistently (moving objects occupy different cells of the world-fixed frame from frame to
    frame), and it is OR-ed into every predicted frame, because a blurry or under-confident
    prediction must not erase a wall or a parked car;
  * the observed states give the current steering angle when the caller does not know it
    (``delta = atan(L dphi / ds)`` over the last two states).
  The history itself is not re-planned: planning again from a past state can only reproduce
  what was executed, and the NMPC needs ``z_d`` for t+1 .. t+K only.
- ``sum_{t=1}^{tau_o} DWA(Î^{<t>}, ẑ^{<t>})`` (predicted frames): the K steps above. The
  network's predicted states ẑ (the most probable future states, learned from the expert;
  EKF-smoothed by the caller unless ablated) enter step k as a soft prior:
  ``prior_weight_per_m`` times the mean distance between the candidate's positions at
  ``t + j frame_dt_s`` and ẑ^{<t+j>}, for the j >= k within the candidate's span. The
  obstacle check and the path cost stay in charge (see ``TemporalConfig``).

"Integrate into z_d": the chosen segments, ``[(k-1) dt_f, k dt_f]`` for k = 1..K, are joined
into one trajectory sampled every ``dwa.dt_s`` from t to ``t + K dt_f`` (``desired``), and
``frames`` holds z_d^{<t+1 .. t+K>}. A step with no feasible candidate contributes the DWA's
braking fallback and is counted in ``n_fallback``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from .dwa import DWAPlanner, DWAResult, ReferencePath, StatePrior, free_distance_field
from .overtake import OvertakeConfig
from .reach import reachable
from .trajectory import Trajectory


@dataclass(frozen=True)
class TemporalConfig:
    """Temporal planner parameters (the DWA's own are in its ``DWAConfig``). The measurements
    behind the defaults: docs/experiments/ and docs/planning.md."""

    # Predictions are MSE-regressed probabilities: a car with two or three equally likely
    # futures is drawn at ~0.5 or ~0.33 in each, which 0.3 keeps occupied.
    predicted_occupied_threshold: float = 0.3
    static_memory: bool = True  # OR cells occupied in every observed frame into the predictions
    static_min_frames: int = 2  # a single frame cannot tell static from moving
    # Weight of ẑ, half the path's: in free space the route wins and ẑ decides between
    # near-equal options; obstacles are never traded against it (infeasible is discarded first).
    prior_weight_per_m: float = 0.5
    # Weight of the previous tick's plan (``plan(previous_xy=)``), as a soft target of the same
    # kind: a plan re-made every 0.1 s on predictions that flicker from tick to tick swerves left,
    # then right, then brakes, and the car goes straight on between them. 0: off.
    consistency_weight_per_m: float = 0.0
    # Nothing feasible: the candidate whose first contact comes latest ("latest"); the classic
    # held-steering stop ("brake") is often the earliest contact with an oncoming car.
    fallback: str = "latest"
    # A blocked greedy chain is retried from up to this many other first steps (cheapest of each
    # kind: slower, left, right, holding); fewest blocked steps, then lowest cost, wins. 0: greedy.
    alternatives: int = 4
    # Each chained step must be free this long (it is replaced a frame later; the last step: its
    # whole sim_time_s): a constant-curvature arc cannot change lanes within 3 s. None: all of it.
    step_check_s: float | None = 1.5
    # Path shifts (m, positive left) to chain toward when the chain stays blocked and braking is
    # not clear either: greedy steps alone never leave the lane to swerve. Empty: off.
    offset_alternatives_m: tuple[float, ...] = (3.5, -1.75)
    # > 0: also try the shifted paths when the chain covers less than this fraction of the
    # target-speed distance (stuck behind a slow car). Off: passes start before oncoming cars are seen.
    offset_slow_fraction: float = 0.0
    offset_min_gain_m: float = 5.0  # a shifted chain wins over an unblocked one if this much further
    # > 0: the wide-gap rule. A chain unblocked but closer than this (m, disc clearance) to what is
    # predicted also chains the shifted paths, and an unblocked one keeping ``gap_gain_m`` more
    # clearance wins: an obstacle in the lane is passed on the side with room, not squeezed past
    # on the side nearer the route. The shift is then held (``plan(previous_offset_m=)``) while
    # its chain is unblocked, until the route's chain is unblocked and keeps this much. 0: off.
    gap_clearance_m: float = 0.0
    gap_gain_m: float = 0.3
    # Reachability gate: a predicted cell counts only within reach_speed * tau + reach_margin of
    # a moving cell or the grid's border (removes phantom cars on an empty road). None: off.
    reach_speed_mps: float | None = 17.0
    reach_margin_m: float = 2.0
    # The warm-up (the history not yet full: plain DWA on the newest grid) keeps the body's left
    # edge within this far left of the route (m; 2.34: 0.59 m past the centre line, up to the edge
    # of a 2.32 m car centred in the other lane), so that a car stopped or slow ahead is braked
    # behind, not dodged into a lane nothing has yet been seen to come along. None: road_left_m.
    warmup_left_kerb_m: float | None = None
    # The pass decision of the drivers that plan with this planner (``planning.overtake``); a
    # mapping of its fields is accepted (``+temporal.overtake.enabled=true``).
    overtake: OvertakeConfig = field(default_factory=OvertakeConfig)

    def __post_init__(self) -> None:
        if isinstance(self.overtake, Mapping):
            object.__setattr__(self, "overtake", OvertakeConfig(**self.overtake))
        if not isinstance(self.overtake, OvertakeConfig):
            raise ValueError(f"TemporalConfig.overtake must be an OvertakeConfig or a mapping of its fields, "
                             f"got {self.overtake!r}")
        if not 0.0 <= self.predicted_occupied_threshold < 1.0:
            raise ValueError("TemporalConfig.predicted_occupied_threshold must lie in [0, 1), got "
                             f"{self.predicted_occupied_threshold!r}")
        if not (isinstance(self.static_min_frames, int) and self.static_min_frames >= 1):
            raise ValueError(f"TemporalConfig.static_min_frames must be an integer >= 1, got {self.static_min_frames!r}")
        if not (math.isfinite(self.prior_weight_per_m) and self.prior_weight_per_m >= 0):
            raise ValueError(f"TemporalConfig.prior_weight_per_m must be >= 0, got {self.prior_weight_per_m!r}")
        if not (math.isfinite(self.consistency_weight_per_m) and self.consistency_weight_per_m >= 0):
            raise ValueError(f"TemporalConfig.consistency_weight_per_m must be >= 0, got "
                             f"{self.consistency_weight_per_m!r}")
        if self.fallback not in ("brake", "latest"):
            raise ValueError(f"TemporalConfig.fallback must be 'brake' or 'latest', got {self.fallback!r}")
        if self.step_check_s is not None and not (math.isfinite(self.step_check_s) and self.step_check_s > 0):
            raise ValueError(f"TemporalConfig.step_check_s must be null or > 0 s, got {self.step_check_s!r}")
        if not (isinstance(self.alternatives, int) and self.alternatives >= 0):
            raise ValueError(f"TemporalConfig.alternatives must be an integer >= 0, got {self.alternatives!r}")
        offsets = tuple(self.offset_alternatives_m)
        if not all(isinstance(o, (int, float)) and math.isfinite(o) and o != 0 for o in offsets):
            raise ValueError("TemporalConfig.offset_alternatives_m must be finite non-zero offsets (m), got "
                             f"{self.offset_alternatives_m!r}")
        object.__setattr__(self, "offset_alternatives_m", tuple(float(o) for o in offsets))
        if not 0.0 <= self.offset_slow_fraction <= 1.0:
            raise ValueError(f"TemporalConfig.offset_slow_fraction must lie in [0, 1], got {self.offset_slow_fraction!r}")
        if not (math.isfinite(self.offset_min_gain_m) and self.offset_min_gain_m >= 0):
            raise ValueError(f"TemporalConfig.offset_min_gain_m must be >= 0 m, got {self.offset_min_gain_m!r}")
        for name in ("gap_clearance_m", "gap_gain_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"TemporalConfig.{name} must be >= 0 m, got {value!r}")
        if self.reach_speed_mps is not None and not (math.isfinite(self.reach_speed_mps) and self.reach_speed_mps > 0):
            raise ValueError(f"TemporalConfig.reach_speed_mps must be null or > 0 m/s, got {self.reach_speed_mps!r}")
        if not (math.isfinite(self.reach_margin_m) and self.reach_margin_m >= 0):
            raise ValueError(f"TemporalConfig.reach_margin_m must be >= 0 m, got {self.reach_margin_m!r}")
        kerb = self.warmup_left_kerb_m
        if kerb is not None and not (isinstance(kerb, (int, float)) and math.isfinite(kerb) and kerb > 0):
            raise ValueError(f"TemporalConfig.warmup_left_kerb_m must be null or > 0 m, got {kerb!r}")


@dataclass(frozen=True)
class TemporalResult:
    """desired: z_d from t to t + K frame_dt_s every ``dwa.dt_s`` (ego frame at t, with
    steering). frames: (K, 4) z_d^{<t+1 .. t+K>}; frame_delta_rad: (K,) steering there.
    steps: the K per-step DWA results (candidates for plots). n_fallback: steps whose DWA found
    nothing feasible. frame_times_s: (F,) times of the obstacle fields used. alternatives_tried:
    other first steps and shifted paths chained because the greedy chain was blocked
    (``TemporalConfig``); path_offset_m: the lateral shift of the reference path the chosen
    chain followed (0: the route itself); clearance_m: the smallest disc clearance (m, beyond the
    disc radius) along the chosen chain's followed segments, against the obstacle fields."""

    desired: Trajectory
    frames: np.ndarray
    frame_delta_rad: np.ndarray
    steps: tuple[DWAResult, ...]
    n_fallback: int
    frame_times_s: np.ndarray
    alternatives_tried: int = 0
    path_offset_m: float = 0.0
    clearance_m: float = math.inf


def steering_from_states(states: np.ndarray, wheelbase_m: float, max_steer_rad: float) -> float:
    """Steering angle implied by the last two states (N, 4), N >= 2 (eq. 2 inverted:
    ``tan(delta) = L dphi / ds``); 0 when the ego barely moved."""
    z = np.asarray(states, dtype=np.float64)
    if len(z) < 2 or not np.all(np.isfinite(z[-2:])):
        return 0.0
    ds = float(np.hypot(*(z[-1, :2] - z[-2, :2])))
    if ds < 0.2:  # below ~ a grid cell / 4 the heading change is noise
        return 0.0
    dphi = float((z[-1, 3] - z[-2, 3] + np.pi) % (2 * np.pi) - np.pi)
    return float(np.clip(math.atan(wheelbase_m * dphi / ds), -max_steer_rad, max_steer_rad))


class TemporalPlanner:
    """Eqs. 7-8 over a ``DWAPlanner`` (see the module docstring)."""

    def __init__(self, config: TemporalConfig | None = None, dwa: DWAPlanner | None = None):
        self.config = config or TemporalConfig()
        self.dwa = dwa or DWAPlanner()

    def plan(self, predicted_grids: np.ndarray, path_xy, frame_dt_s: float, *,
             state=None, delta_rad: float | None = None, past_grids: np.ndarray | None = None,
             past_states: np.ndarray | None = None, past_times_s=None,
             predicted_states: np.ndarray | None = None, previous_xy: np.ndarray | None = None,
             target_speed_mps: float | None = None, left_kerb_m: float | None = None,
             previous_offset_m: float = 0.0) -> TemporalResult:
        """Plan z_d^{<t+1 .. t+K>}.

        predicted_grids: (K, H, W) Î^{<t+k>} (probabilities) at ``k * frame_dt_s``, k = 1..K
          (K = 0 allowed: then plain DWA on the newest observed grid).
        path_xy: (M, 2) reference path, ego frame at t (or a ``ReferencePath``).
        state: (4,) [x, y, v, phi] at t in the ego frame at t, or a speed (the ego at the
          origin); default ``past_states[-1]``.
        delta_rad: current steering; default estimated from ``past_states``, else 0.
        past_grids: (P, H, W) observed grids, oldest first, warped into the ego frame at t
          (``AugmentedMemory.frames_in``); the last is the newest (at time <= 0).
        past_states: (P, 4) the states at those frames, ego frame at t.
        past_times_s: (P,) their times (s, <= 0); default ``-(P-1-i) * frame_dt_s``.
        predicted_states: (K, 4) ẑ^{<t+k>} in the ego frame at t (NaN rows are ignored).
        previous_xy: (K, 2) where the previous tick's plan puts the ego at ``k * frame_dt_s``, in
          the ego frame at t (NaN rows: beyond that plan), a soft target weighted by
          ``consistency_weight_per_m``.
        left_kerb_m: a left kerb (m left of ``path_xy``) closer than the DWA's ``road_left_m``:
          the pass decision's lane keeping (``planning.overtake``); the shifted paths a body on
          them would cross it from are not tried.
        previous_offset_m: the shift the previous tick's plan followed (its ``path_offset_m``),
          held by the wide-gap rule (``TemporalConfig.gap_clearance_m``).
        """
        dwa, cfg = self.dwa, self.config
        spec, lim = dwa.grid_spec, dwa.limits
        pred = np.zeros((0,) + spec.shape, np.float32) if predicted_grids is None else np.asarray(predicted_grids)
        if pred.ndim != 3 or pred.shape[1:] != spec.shape:
            raise ValueError(f"predicted_grids must be (K, {spec.shape[0]}, {spec.shape[1]}), got {pred.shape}")
        n_pred = len(pred)
        dt_f = float(frame_dt_s)
        if not (math.isfinite(dt_f) and dt_f > 0):
            raise ValueError(f"frame_dt_s must be > 0, got {frame_dt_s!r}")
        if dt_f > dwa.config.sim_time_s:
            raise ValueError(f"frame_dt_s ({dt_f} s) must not exceed the DWA's sim_time_s "
                             f"({dwa.config.sim_time_s} s): each step follows its plan for one frame")

        past = None if past_grids is None else np.asarray(past_grids)
        if past is not None:
            if past.ndim == 2:
                past = past[None]
            if past.ndim != 3 or past.shape[1:] != spec.shape:
                raise ValueError(f"past_grids must be (P, {spec.shape[0]}, {spec.shape[1]}), got {past.shape}")
            if len(past) == 0:
                past = None
        if past is None and n_pred == 0:
            raise ValueError("the temporal planner needs at least one observed or predicted grid")
        if past is not None:
            p_t = (-(len(past) - 1 - np.arange(len(past))) * dt_f if past_times_s is None
                   else np.asarray(past_times_s, dtype=np.float64).reshape(-1))
            if p_t.shape != (len(past),) or np.any(p_t > 1e-9) or np.any(np.diff(p_t) <= 0):
                raise ValueError("past_times_s must be (P,) increasing times <= 0")

        # Start state and steering.
        if state is None:
            if past_states is None:
                raise ValueError("give the current state or past_states")
            state = np.asarray(past_states, dtype=np.float64)[-1]
        start = dwa._start(state)
        if delta_rad is None:
            delta_rad = (steering_from_states(past_states, lim.wheelbase_m, lim.max_steer_rad)
                         if past_states is not None else 0.0)

        # Obstacle fields: observed frames (binary at the DWA threshold), then predictions. Free
        # cells are those <= the threshold, so NaN (unknown) counts as occupied.
        thr_obs = dwa.config.occupied_threshold
        free_pred = pred.astype(np.float32, copy=False) <= cfg.predicted_occupied_threshold
        free = []
        times = []
        if past is not None:
            free_past = past.astype(np.float32, copy=False) <= thr_obs
            if cfg.reach_speed_mps is not None and len(past) >= 2 and n_pred:
                free_pred |= ~reachable(free_past[0], free_past[-1], (np.arange(n_pred) + 1) * dt_f,
                                        cfg.reach_speed_mps, cfg.reach_margin_m, spec)
            if cfg.static_memory and len(past) >= cfg.static_min_frames:
                free_pred &= free_past.any(axis=0)  # occupied in every observed frame: static
            # The newest observed frame anchors the field at its time; older ones only feed the
            # static layer (candidate times are >= 0, so they would never be interpolated).
            free.append(free_past[-1])
            times.append(float(p_t[-1]))
        free.extend(free_pred)
        times.extend((k + 1) * dt_f for k in range(n_pred))
        fields = np.empty((len(free),) + spec.shape, np.float32)
        for i, f in enumerate(free):
            if i > 0 and np.array_equal(f, free[i - 1]):
                fields[i] = fields[i - 1]  # nothing moved between the frames: same field
            else:
                fields[i] = free_distance_field(f, spec)
        times = np.asarray(times)

        path = path_xy if isinstance(path_xy, ReferencePath) else ReferencePath(path_xy, dwa.config.path_spacing_m)
        zhat = None if predicted_states is None else np.asarray(predicted_states, dtype=np.float64).reshape(-1, 4)
        if zhat is not None and len(zhat) != n_pred:
            raise ValueError(f"predicted_states must be ({n_pred}, 4), got {zhat.shape}")
        prior_t = (np.arange(n_pred) + 1) * dt_f
        prev = None
        if previous_xy is not None and cfg.consistency_weight_per_m > 0:
            prev = np.asarray(previous_xy, dtype=np.float64).reshape(-1, 2)
            if len(prev) != n_pred:
                raise ValueError(f"previous_xy must be ({n_pred}, 2), got {np.shape(previous_xy)}")

        # Eq. 7: step k from the state step k-1 reached, at time (k-1) dt_f.
        n_steps = max(n_pred, 1)

        offsets = tuple(off for off in cfg.offset_alternatives_m
                        if left_kerb_m is None or off + 0.5 * lim.width_m < left_kerb_m)
        path_offset = {id(path): 0.0}  # each chain's path -> its shift (m, left)

        def plan_steps(k: int, zs: np.ndarray, deltas: np.ndarray, paths: list) -> list[DWAResult]:
            priors = []
            if zhat is not None and cfg.prior_weight_per_m > 0:  # ẑ^{<t+k..t+K>}
                priors.append(StatePrior(prior_t[k:], zhat[k:, :2], cfg.prior_weight_per_m))
            if prev is not None:  # the previous plan's z_d^{<t+k..t+K>}
                priors.append(StatePrior(prior_t[k:], prev[k:], cfg.consistency_weight_per_m))
            prior = tuple(priors) or None
            kerbs = None if left_kerb_m is None else [left_kerb_m - path_offset[id(p)] for p in paths]
            return dwa.plan_batch(zs, fields, times, paths, delta_rad=deltas, t0_s=k * dt_f,
                                  target_speed_mps=target_speed_mps, prior=prior, fallback=cfg.fallback,
                                  check_time_s=None if k == n_steps - 1 else cfg.step_check_s,
                                  left_kerb_m=kerbs)

        chain = self._chains(plan_steps, n_steps, start, float(delta_rad), dt_f, [path])[0]
        tried = 0
        if cfg.alternatives and chain[0] > 0 and not chain[1][0].fallback:
            firsts = self._alternative_firsts(chain[1][0], start[2], float(delta_rad))
            # All alternatives step together; the first to leave no step blocked ends the search.
            for alt in self._chains(plan_steps, n_steps, start, float(delta_rad), dt_f, [path] * len(firsts),
                                    firsts=firsts):
                tried += 1
                if alt[:1] + alt[-1:] < chain[:1] + chain[-1:]:  # (blocked steps, cost)
                    chain = alt
                if chain[0] == 0:
                    break
        offset = 0.0
        s0 = path.project(start[:2]).s_m

        def progress(c) -> float:  # along the route itself, whichever path the chain followed
            return path.project(c[5][-1, :2]).s_m - s0

        v_goal = dwa.config.target_speed_mps if target_speed_mps is None else float(target_speed_mps)
        slow = (cfg.offset_slow_fraction > 0 and chain[0] == 0
                and progress(chain) < cfg.offset_slow_fraction * v_goal * n_steps * dt_f)
        cornered = (chain[0] > 0 and not chain[1][0].fallback
                    and not self._stop_is_clear(start, float(delta_rad), fields, times, n_steps * dt_f))
        shifted = None

        def shifted_chains() -> list:
            shifted_paths = [path.offset(off) for off in offsets]
            path_offset.update((id(p), off) for p, off in zip(shifted_paths, offsets))
            return self._chains(plan_steps, n_steps, start, float(delta_rad), dt_f, shifted_paths)

        if offsets and (slow or cornered):
            shifted = shifted_chains()
            for off, alt in zip(offsets, shifted):
                tried += 1
                # fewer blocked steps; or, both unblocked, clearly further: costs against
                # different paths do not compare
                if alt[0] < chain[0] or (alt[0] == chain[0] == 0 and
                                         progress(alt) > progress(chain) + cfg.offset_min_gain_m):
                    chain, offset = alt, off
                if chain[0] == 0 and not slow:
                    break
        clear = self._chain_clearance(chain, fields, times)
        if cfg.gap_clearance_m > 0 and offsets:
            # The route's chain, when it is the one chosen so far, is open: unblocked, with room.
            route_open = offset == 0.0 and chain[0] == 0 and clear >= cfg.gap_clearance_m
            held = next((off for off in offsets if abs(off - previous_offset_m) < 1e-6), None)
            squeezed = chain[0] == 0 and clear < cfg.gap_clearance_m
            if held is not None or squeezed:
                if shifted is None:
                    shifted = shifted_chains()
                    tried += len(shifted)
                for off, alt in zip(offsets, shifted):
                    if alt[0] or off == offset:
                        continue
                    alt_clear = self._chain_clearance(alt, fields, times)
                    if (off == held and not route_open) or (squeezed and alt_clear >= clear + cfg.gap_gain_m):
                        chain, offset, clear = alt, off, alt_clear
                        if off == held:
                            break
        n_fallback, steps, segments, seg_delta, seg_t, frames, frame_delta, _ = chain
        t_all = np.concatenate(seg_t + [[n_steps * dt_f]])
        desired = Trajectory(t_all, np.concatenate(segments + [frames[-1:]]),
                             np.concatenate(seg_delta + [frame_delta[-1:]]), "ego")
        return TemporalResult(desired=desired, frames=frames, frame_delta_rad=frame_delta,
                              steps=tuple(steps), n_fallback=n_fallback,
                              frame_times_s=times, alternatives_tried=tried, path_offset_m=offset,
                              clearance_m=clear)

    def _chains(self, plan_steps, n_steps: int, z: np.ndarray, delta: float, dt_f: float, paths: list,
                firsts: list[DWAResult] | None = None) -> list[tuple]:
        """Chain ``n_steps`` DWA steps, each followed for one frame, for B = len(paths) chains
        from the same start in lockstep: one ``plan_steps`` call (``DWAPlanner.plan_batch``) per
        step, chain b on ``paths[b]``; ``firsts[b]`` replaces chain b's own first step. Returns,
        per chain, (blocked steps, step results, segment states, segment steering, segment
        times, (K, 4) frame states, (K,) frame steering, summed cost of the unblocked steps)."""
        dt = self.dwa.config.dt_s
        t_seg_rel = np.arange(int(math.ceil(dt_f / dt - 1e-9))) * dt  # a segment's sample times
        n_b = len(paths)
        if n_b == 0:
            return []
        zs, deltas = np.repeat(np.asarray(z, dtype=np.float64)[None], n_b, axis=0), np.full(n_b, float(delta))
        steps, segments, seg_delta = [[] for _ in paths], [[] for _ in paths], [[] for _ in paths]
        frames, frame_delta = np.empty((n_b, n_steps, 4)), np.empty((n_b, n_steps))
        costs = np.zeros(n_b)
        seg_t = []
        for k in range(n_steps):
            t0 = k * dt_f
            results = firsts if (k == 0 and firsts is not None) else plan_steps(k, zs, deltas, paths)
            t_seg = t0 + t_seg_rel
            seg_t.append(t_seg)
            for b, res in enumerate(results):
                steps[b].append(res)
                if not res.fallback:
                    costs[b] += float(res.costs[res.best_index])
                # Follow the chosen candidate for one frame: its samples in [t0, t0 + dt_f) and
                # the end state at t0 + dt_f, in one interpolation.
                seg = res.trajectory.sample(np.append(t_seg, t0 + dt_f))
                segments[b].append(seg.states[:-1])
                seg_delta[b].append(seg.delta_rad[:-1])
                zs[b], deltas[b] = seg.states[-1], float(seg.delta_rad[-1])
                frames[b, k], frame_delta[b, k] = zs[b], deltas[b]
        return [(sum(r.fallback for r in steps[b]), steps[b], segments[b], seg_delta[b], list(seg_t), frames[b],
                 frame_delta[b], float(costs[b])) for b in range(n_b)]

    def _chain_clearance(self, chain: tuple, fields: np.ndarray, times: np.ndarray) -> float:
        """The smallest disc clearance (m) along a chain's followed segments, after the start pose."""
        seg_t = np.concatenate(chain[4])[1:]  # the start pose cannot be changed
        states = np.concatenate(chain[2])[1:]
        return float(self.dwa.clearance_at(states[None], seg_t, fields, times).min())

    def _stop_is_clear(self, start: np.ndarray, delta_rad: float, fields: np.ndarray, times: np.ndarray,
                       horizon_s: float) -> bool:
        """Whether braking at the limit, steering held, keeps the DWA's clearance margin (or,
        from a start already inside it, gets no closer: ``escape_tolerance_m``) until
        ``horizon_s``: over the DWA's ``sim_time_s``, then standing still."""
        dwa = self.dwa
        dc = dwa.config
        states, _ = dwa._simulate(start, delta_rad, np.array([[0.0, delta_rad]]))
        if states[0, -1, 2] > 1e-6:  # still moving after sim_time_s
            return False
        clear = float(dwa._clearance(states, fields, times, 0.0).min())
        held = np.repeat(states[:, -1:], states.shape[1], axis=1)
        t = dc.sim_time_s
        while t < horizon_s - 1e-9:  # the stopped pose against the later frames
            clear = min(clear, float(dwa._clearance(held, fields, times, t).min()))
            t += dc.sim_time_s
        return clear >= dwa.feasible_margin(start, fields, times, 0.0)

    def _alternative_firsts(self, res: DWAResult, v0_mps: float, delta0_rad: float):
        """Other first steps than ``res``'s choice, cheapest first: the cheapest feasible
        candidate of each kind (slower by > 1 m/s or not) x (steering left, right, holding,
        0.02 rad apart), the chosen one's kind left out; at most ``alternatives``."""
        ok = np.flatnonzero(res.feasible)
        ok = ok[np.argsort(res.costs[ok], kind="stable")]
        v_t, d_t = res.samples[ok, 0], res.samples[ok, 1]
        kind = (v_t < v0_mps - 1.0) * 3 + np.sign(np.round((d_t - delta0_rad) / 0.02)).astype(int) + 1
        seen = set(kind[ok == res.best_index].tolist())
        out = []
        for i, j in enumerate(ok):  # cost order: the first of each kind is its cheapest
            if kind[i] in seen:
                continue
            seen.add(kind[i])
            traj = Trajectory(self.dwa._t_rel.copy(), res.candidates[j], res.candidate_delta[j], "ego")
            out.append(replace(res, trajectory=traj, v_target_mps=float(res.samples[j, 0]),
                               delta_target_rad=float(res.samples[j, 1]), best_index=int(j)))
            if len(out) == self.config.alternatives:
                break
        return out
