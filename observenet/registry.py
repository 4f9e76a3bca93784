"""The closed-loop drivers by name: one registration each.

An entry is a factory ``(module, options) -> Driver`` and the facts the evaluation needs before
it builds one: ``needs_model`` (a trained ObserveNet checkpoint, ``ckpt=``), ``takes_model_spec``
(no weights of its own, but a given checkpoint's horizon, history and grid), and ``ablation``
(the training ablation, ``conf/ablation``, whose closed-loop driver it is). ``module`` is the
trained ``ObserveNetModule``, or None; ``options`` are the evaluation's ``DriverOptions``.

The evaluation's driver names (``observenet.eval.closed_loop.DRIVERS``, its CLI's and
``EvalSpec.check``'s choices), training's ablation -> driver mapping and ``markdown_table()``
(``python -m observenet.registry``) all read ``DRIVERS`` here. Adding a driver::

    @register("lbc", summary="Learning by Cheating ...")
    def _lbc(module, options: DriverOptions):
        from .lbc import LBCDriver
        return LBCDriver(...)

Factories import their driver on call, so this module stays importable by config checks
without torch, PyBullet or toppra.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim_pybullet.runner import Driver

    from .control import NMPCConfig
    from .planning import TemporalConfig

DEFAULT_HORIZON_S = 5.0  # the weightless predictors' horizon without a checkpoint to take it from


class DriverError(ValueError):
    """A driver that cannot be built: an unknown name, or a missing trained model."""


@dataclass(frozen=True)
class DriverOptions:
    """The evaluation's settings a factory reads (``EvalSpec`` documents each).

    real_time: False bounds NMPC solves by their iteration count only; True also by
    ``NMPCConfig.max_solve_time_s``. horizon_s: the weightless predictors' horizon (None: the
    module's, else ``DEFAULT_HORIZON_S``). predict_precision, predict_prior_flow,
    predict_prior_gap_s, predict_backend: ``NetworkPredictor``'s (``predict_prior_flow`` and
    ``predict_prior_gap_s`` also set ``const_vel``'s flow and gap). temporal: the temporal planner's settings (None: ``TemporalConfig()``).
    nmpc: every driver's NMPC settings (None: ``NMPCConfig()``; its time bound per ``real_time``).
    """

    real_time: bool = False
    horizon_s: float | None = None
    predict_precision: str = "32"
    predict_prior_flow: str | None = None
    predict_prior_gap_s: float | None = None
    predict_backend: str = "torch"
    temporal: TemporalConfig | None = None
    nmpc: NMPCConfig | None = None
    ckpt_lbc: str | None = None  # LBC's student (lbc, lbc_pid); None: the shipped LBC_STUDENT
    ckpt_lbc_teacher: str | None = None  # LBC's teacher (lbc_teacher); None: the shipped LBC_TEACHER
    wor_ego_params: str | None = None  # World on Rails' fitted ego_params.json (wor_values); None: nominal eq. 2
    ckpt_wor: str | None = None  # World on Rails' distilled policy (wor); None: the shipped WOR_POLICY


Factory = Callable[[Any, DriverOptions], "Driver"]


@dataclass(frozen=True)
class DriverEntry:
    name: str
    build: Factory
    summary: str  # one line for the docs
    needs_model: bool = False  # a trained ObserveNet checkpoint
    takes_model_spec: bool = False  # a given checkpoint's horizon, history and grid, without its weights
    ablation: str | None = None  # the training ablation whose closed-loop driver this is
    plans_on_network_grids: bool = False  # plans on the network's predicted grids (not a next-state-only net's)
    own_model: str | None = None  # a model of another system: the DriverOptions key naming it (ckpt_lbc, ...)
    # reads the traffic's scripted future (``TrafficAgent.planned_xy``), which the town's cars
    # lack: such a driver cannot run in the town suite (``EvalSpec.check`` refuses it)
    reads_traffic_plans: bool = False


DRIVERS: dict[str, DriverEntry] = {}  # in registration order: the order of the CLI's choices and reports


def register(name: str, *, summary: str, needs_model: bool = False, takes_model_spec: bool = False,
             ablation: str | None = None, plans_on_network_grids: bool = False,
             own_model: str | None = None, reads_traffic_plans: bool = False) -> Callable[[Factory], Factory]:
    """Decorator: ``factory`` builds the driver ``name``."""
    def add(factory: Factory) -> Factory:
        if name in DRIVERS:
            raise ValueError(f"driver {name!r} is registered already")
        if needs_model and takes_model_spec:
            raise ValueError(f"driver {name!r}: needs_model and takes_model_spec exclude each other")
        if ablation is not None and ablation in {e.ablation for e in DRIVERS.values()}:
            raise ValueError(f"driver {name!r}: ablation {ablation!r} has a driver already")
        if own_model is not None and (needs_model or takes_model_spec):
            raise ValueError(f"driver {name!r}: a model of its own excludes ObserveNet's")
        DRIVERS[name] = DriverEntry(name, factory, summary, needs_model, takes_model_spec, ablation,
                                    plans_on_network_grids, own_model, reads_traffic_plans)
        return factory
    return add


def names() -> tuple[str, ...]:
    return tuple(DRIVERS)


def needing_model() -> tuple[str, ...]:
    """The drivers that need a trained ObserveNet."""
    return tuple(n for n, e in DRIVERS.items() if e.needs_model)


def taking_model_spec() -> tuple[str, ...]:
    """The drivers without weights of their own that take a checkpoint's horizon, history and grid."""
    return tuple(n for n, e in DRIVERS.items() if e.takes_model_spec)


def reading_traffic_plans() -> tuple[str, ...]:
    """The drivers that read the traffic's scripted future (not runnable in the town)."""
    return tuple(n for n, e in DRIVERS.items() if e.reads_traffic_plans)


def ablation_drivers() -> dict[str, str]:
    """Training ablation -> the closed-loop driver that stands for ``observenet`` under it."""
    return {e.ablation: n for n, e in DRIVERS.items() if e.ablation is not None}


def get(name: str) -> DriverEntry:
    try:
        return DRIVERS[name]
    except KeyError:
        raise DriverError(f"driver={name!r} is unknown; valid drivers: {', '.join(DRIVERS)}") from None


def build(name: str, module=None, options: DriverOptions = DriverOptions()) -> Driver:
    """A fresh driver ``name``; ``module`` the trained ObserveNetModule (or None)."""
    entry = get(name)
    if entry.needs_model and module is None:
        raise DriverError(f"driver {name!r} needs a trained ObserveNet checkpoint (ckpt=)")
    return entry.build(module, options)


def markdown_table() -> str:
    """The drivers as a Markdown table, for the docs."""
    rows = ["| driver | needs a checkpoint | takes a checkpoint's horizon and grid | ablation | what it is |",
            "|---|---|---|---|---|"]
    for n, e in DRIVERS.items():
        rows.append(f"| `{n}` | {'yes' if e.needs_model else 'no'} | {'yes' if e.takes_model_spec else 'no'} | "
                    f"{e.ablation or ''} | {e.summary} |")
    return "\n".join(rows)


# -- what the factories share ----------------------------------------------------------------------

def _back_end(options: DriverOptions) -> dict[str, Any]:
    """The NMPC (``options.nmpc`` or the defaults): bounded by iterations only unless ``real_time``."""
    from dataclasses import replace

    from .control import NMPCConfig
    config = options.nmpc or NMPCConfig()
    return {"nmpc": config if options.real_time else replace(config, max_solve_time_s=None)}


def _temporal(options: DriverOptions) -> dict[str, Any]:
    return {} if options.temporal is None else {"temporal": options.temporal}


def _network(options: DriverOptions) -> dict[str, Any]:
    return {"predict_precision": options.predict_precision, "predict_prior_flow": options.predict_prior_flow,
            "predict_prior_gap_s": options.predict_prior_gap_s, "predict_backend": options.predict_backend}


def _weightless_frames(module, options: DriverOptions) -> dict[str, Any]:
    """A weightless predictor's history, frame spacing, horizon and grid: the module's when one
    is given (the horizon: ``options.horizon_s`` first; a next-state-only module's is not a
    grid horizon), else the defaults."""
    hp = module.hparams if module is not None else None
    horizon = options.horizon_s or (float(hp.horizon_s) if hp is not None and not hp.next_state_only
                                    else DEFAULT_HORIZON_S)
    out: dict[str, Any] = {"horizon_s": horizon}
    if module is not None:
        out.update(tau_i=int(hp.tau_i), frame_dt_s=float(hp.frame_dt_s), grid=module.grid)
    return out


# -- the drivers -----------------------------------------------------------------------------------

@register("dwa", summary="DWA on the current grid, then the NMPC (the paper's baseline)")
def _dwa(module, options: DriverOptions):
    from .drivers import DWADriver
    return DWADriver(**({} if module is None else {"grid": module.grid}), **_back_end(options))


@register("observenet", needs_model=True, ablation="none", plans_on_network_grids=True,
          summary="ObserveNet Control: the temporal planner on the network's predictions, EKF on its states")
def _observenet(module, options: DriverOptions):
    from .drivers import observenet_driver
    return observenet_driver(module, kalman=True, **_network(options), **_temporal(options), **_back_end(options))


@register("no_kalman", needs_model=True, ablation="no_kalman", plans_on_network_grids=True,
          summary="ObserveNet Control without the EKF over the predicted states")
def _no_kalman(module, options: DriverOptions):
    from .drivers import observenet_driver
    return observenet_driver(module, kalman=False, **_network(options), **_temporal(options), **_back_end(options))


@register("observenet_union", needs_model=True, plans_on_network_grids=True,
          summary="ObserveNet Control on the cell-wise maximum of the network's and the constant-velocity grids")
def _observenet_union(module, options: DriverOptions):
    from .drivers import union_driver
    return union_driver(module, **_network(options), **_temporal(options), **_back_end(options))


@register("observenet_tracked", needs_model=True, plans_on_network_grids=True,
          summary="ObserveNet Control on the cell-wise maximum of the network's grids and the tracked objects' (tracked_cv)")
def _observenet_tracked(module, options: DriverOptions):
    from .drivers import union_driver
    return union_driver(module, tracked=True, name="observenet_tracked", **_network(options), **_temporal(options),
                        **_back_end(options))


@register("next_state_only", needs_model=True, ablation="next_state_only",
          summary="the network's predicted next state as the NMPC's reference (a next-state-only network)")
def _next_state_only(module, options: DriverOptions):
    from .drivers import observenet_driver
    return observenet_driver(module, next_state_only=True, **_network(options), **_back_end(options))


@register("const_vel", takes_model_spec=True,
          summary="the temporal planner on constant-velocity (optical flow) predictions of the grid")
def _const_vel(module, options: DriverOptions):
    from .drivers import const_vel_driver
    flow = options.predict_prior_flow or (str(module.net_config.prior_flow) if hasattr(module, "net_config")
                                          else "farneback")
    gap = options.predict_prior_gap_s or getattr(getattr(module, "net_config", None), "prior_gap_s", None)
    return const_vel_driver(flow=flow, prior_gap_s=gap, **_weightless_frames(module, options), name="const_vel",
                            **_temporal(options), **_back_end(options))


@register("tracked_cv", takes_model_spec=True,
          summary="the temporal planner on the lidar grid's objects, tracked tick to tick, carried on at constant velocity")
def _tracked_cv(module, options: DriverOptions):
    from .drivers import tracked_cv_driver
    return tracked_cv_driver(**_weightless_frames(module, options), name="tracked_cv", **_temporal(options),
                             **_back_end(options))


def _oracle(causal: bool) -> Factory:
    """The temporal planner on ``GroundTruthFuture(causal=)``: ``oracle_cv`` or ``oracle``."""
    def build(module, options: DriverOptions):
        from .drivers import oracle_driver
        return oracle_driver(causal=causal, **_weightless_frames(module, options),
                             name="oracle_cv" if causal else "oracle", **_temporal(options), **_back_end(options))
    return build


register("oracle_cv", takes_model_spec=True, summary="the temporal planner on the traffic in view now (true "
         "bodies) carried on at constant velocity")(_oracle(causal=True))
register("oracle", takes_model_spec=True, reads_traffic_plans=True, summary="the temporal planner on the "
         "scripted traffic's true future grids (an upper bound)")(_oracle(causal=False))


LBC_STUDENT, LBC_TEACHER = "lbc_student", "lbc_teacher"  # the shipped names the LBC drivers default to
WOR_POLICY = "wor"  # the shipped name the wor driver defaults to
OWN_MODEL_DEFAULTS = {"ckpt_lbc": LBC_STUDENT, "ckpt_lbc_teacher": LBC_TEACHER, "ckpt_wor": WOR_POLICY}
# how to train each own model, for the error that finds none
OWN_MODEL_TRAINING = {"ckpt_lbc": "python -m observenet.lbc.train lbc.role=student",
                      "ckpt_lbc_teacher": "python -m observenet.lbc.train",
                      "ckpt_wor": "python -m observenet.wor.train stage=ego_model, then stage=values and "
                                  "stage=policy ego_params=<its out_dir> (docs/wor.md)"}


def own_model_ckpt(key: str, given: str | None) -> str:
    """The model a driver with ``own_model=key`` uses: ``given``, else the shipped default."""
    return given or OWN_MODEL_DEFAULTS[key]


def _lbc(role: str, control: str) -> Factory:
    """Learning by Cheating's student or teacher (observenet/lbc/driver.py), ``control`` its tracking."""
    def build(module, options: DriverOptions):
        from .lbc.driver import lbc_driver
        key = "ckpt_lbc_teacher" if role == "teacher" else "ckpt_lbc"
        ckpt = own_model_ckpt(key, getattr(options, key))
        try:
            return lbc_driver(ckpt, role=role, control=control, **_back_end(options))
        except (FileNotFoundError, ValueError) as exc:
            raise DriverError(f"{key}={ckpt!r}: {exc}") from exc
    return build


register("lbc", own_model="ckpt_lbc", summary="Learning by Cheating's student: waypoints from the lidar grid "
         "history and the route, timed by TOPP-RA and tracked by the NMPC")(_lbc("student", "nmpc"))
register("lbc_pid", own_model="ckpt_lbc", summary="the LBC student with LBC's own controller: the circle "
         "fit's steering and the waypoints' speed")(_lbc("student", "pid"))
register("lbc_teacher", own_model="ckpt_lbc_teacher", summary="LBC's privileged teacher: waypoints from the "
         "true road and traffic (an upper bound, as the oracle)")(_lbc("teacher", "nmpc"))


@register("wor_values", reads_traffic_plans=True,
          summary="World on Rails' action values, the backup on the true road, route and the "
          "traffic's scripted future each tick (the world on rails), acted on greedily (an upper bound)")
def _wor_values(module, options: DriverOptions):
    from .wor.driver import wor_values_driver
    try:
        return wor_values_driver(options.wor_ego_params)
    except (FileNotFoundError, ValueError) as exc:
        raise DriverError(f"wor_ego_params={options.wor_ego_params!r}: {exc}") from exc


@register("wor", own_model="ckpt_wor", summary="World on Rails' distilled policy: a distribution over the "
          "backup's actions from the lidar grid history and the route, driven by its expected steering and speed")
def _wor(module, options: DriverOptions):
    from .wor.driver import wor_driver
    ckpt = own_model_ckpt("ckpt_wor", options.ckpt_wor)
    try:
        return wor_driver(ckpt, **_back_end(options))  # the NMPC tracks the warm-up's DWA
    except (FileNotFoundError, ValueError) as exc:
        raise DriverError(f"ckpt_wor={ckpt!r}: {exc}; train one with {OWN_MODEL_TRAINING['ckpt_wor']}") from exc


@register("reference", summary="tracks the reference route at the reference speed, blind to the traffic")
def _reference(module, options: DriverOptions):
    from sim_pybullet.runner import ReferenceDriver
    return ReferenceDriver()


__all__ = ["DRIVERS", "DriverEntry", "DriverError", "DriverOptions", "LBC_STUDENT", "LBC_TEACHER", "OWN_MODEL_TRAINING",
           "WOR_POLICY", "own_model_ckpt",
           "ablation_drivers", "build", "get",
           "markdown_table", "names", "needing_model", "reading_traffic_plans", "register", "taking_model_spec"]


if __name__ == "__main__":
    print(markdown_table())
