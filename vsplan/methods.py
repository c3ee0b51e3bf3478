"""The method registry: a method's name -> how it plans (if it does) and how its controller is built.

Every way of running a method goes through here: the pipeline (``vsplan plan`` / ``vsplan servo``), the
sweeps (both backends, :mod:`vsplan.sweep.backends`) and the benchmarks. A method is one
:class:`MethodSpec`; adding one is one entry. The built-in ones:

==================  ===========================================  ===================================================
name                plans                                        controller
==================  ===========================================  ===================================================
``planned_known``   :func:`~vsplan.planning.plan_known_target`   :class:`~vsplan.control.TrajectoryTrackingIBVS`
``planned_planar``  :func:`~vsplan.planning.plan_planar_target`  :class:`~vsplan.control.TrajectoryTrackingIBVS` (*)
``ibvs_current``    --                                           :class:`~vsplan.control.ClassicalIBVS`, L(s, Z)
``ibvs_desired``    --                                           :class:`~vsplan.control.ClassicalIBVS`, L(s*, Z*)
``ibvs_mean``       --                                           :class:`~vsplan.control.ClassicalIBVS`, mean
``pbvs``            --                                           :class:`~vsplan.control.PBVS` (PnP, model)
``vs25d``           --                                           :class:`~vsplan.control.Servo25D` (homography)
==================  ===========================================  ===================================================

(*) :class:`~vsplan.control.plane_normal.PlaneNormalCheck`: the decomposition of Eq. (7) leaves two plane
normals; the tracking's first frames tell which one the target has, and a plan made with the other is
replanned (the cause of the planar method's failures on tilted targets).

A controller is built only from what a real system knows (:class:`Knowledge`): the estimated intrinsics
``K_hat``, the estimated ``d*-hat``, the target model, the measured desired image, the plan -- never the
simulator's truth, except the current depths of ``ibvs_current`` / ``ibvs_mean`` with
``servo.ibvs_depth = "true_depth"`` (a perfect depth sensor, given as a callback by the plant).

A user's package registers its own method without editing vsplan through the entry point group
``vsplan.methods``: each entry point names a :class:`MethodSpec` (or a callable returning one), e.g. in its
``pyproject.toml``::

    [project.entry-points."vsplan.methods"]
    my_ibvs = "my_package.methods:MY_IBVS"

The name then works in a sweep's ``methods = [...]``. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.control import PBVS, ClassicalIBVS, Servo25D, TrajectoryTrackingIBVS
from vsplan.control.base import Controller
from vsplan.control.model_depths import is_planar
from vsplan.control.plane_normal import PlaneNormalCheck
from vsplan.control.replanning import ReplanningTracker
from vsplan.control.trajectory_tracking import feedback_damping
from vsplan.errors import InvalidInputError, PointBehindCameraError
from vsplan.planning import PlanResult, plan_known_target, plan_planar_target
from vsplan.planning.joint_limits import JointLimitSettings

#: Entry point group through which other packages register methods.
ENTRY_POINT_GROUP = "vsplan.methods"


@dataclass(frozen=True)
class Knowledge:
    """What the system knows about the world when it plans and builds a controller (estimates only).

    Attributes
    ----------
    K_hat : ndarray, shape (3, 3)
        Estimated intrinsics (px).
    d_star_hat : float
        Estimated distance of the target plane to the desired camera (m).
    model_points : ndarray, shape (N, 3)
        The target model ``oP`` (m) (the known-target planner, PBVS).
    image_size : tuple of int
        ``(width, height)`` (px).
    occluders : tuple of ndarray, each (V, 3)
        Vertices of the scene's occluders in the target frame (m) (the known-target planner).
    occluders_goal : tuple of ndarray, each (V, 3)
        The same in the goal camera frame (m) (the planar planner scales them by ``d*-hat``).
    joints : JointLimitSettings or None
        The robot as the planner may know it (T-RA 2002: joints at the initial image, kinematics, hand-eye
        estimate, joint-limit gain); ``None``: the paper's planner, which knows nothing of the robot.
    mark_radius_m : float
        Radius (m) of the disk marks the features are the centres of; the planners keep their image radius
        off the border (``PlannerOptions.mark_radius_m``, :func:`vsplan.planning.core.border_clearance`).
        0: point features (exact projections, the projection mode).
    plan_seed : numpy.random.SeedSequence or None
        Seed of the global planner's generator (``plan.strategy``, :mod:`vsplan.planning.strategy`); None: the
        planner seeds it from the scene's initial pose.
    """

    K_hat: Array
    d_star_hat: float
    model_points: Array
    image_size: tuple[int, int]
    occluders: tuple = ()
    occluders_goal: tuple = ()
    joints: JointLimitSettings | None = None
    mark_radius_m: float = 0.0
    plan_seed: np.random.SeedSequence | None = None


@dataclass(frozen=True)
class ControllerInputs:
    """Everything a controller builder may use.

    Attributes
    ----------
    knowledge : Knowledge
    s_goal : ndarray, shape (N, 2)
        The measured desired image (px).
    plan : PlanResult or None
        The plan of a planned method (converged), None for the others.
    servo : ServoConfig
        Gains, timing, ``ibvs_depth``.
    current_depth : callable or None
        ``() -> (N,)`` true depths (m) of the marks at the current pose, when the plant can give them
        (used only with ``servo.ibvs_depth = "true_depth"``).
    noise_px : float
        The measured features' pixel noise (px, standard deviation per coordinate), as measured while the
        desired image was taught (:class:`vsplan.teach.TaughtView`); 0 for exact measurements.
    planner : PlannerConfig
        The planner's settings the plan was made with (``[plan]``): an online replan
        (``servo.replan_px``) plans around the same occluders with the same occlusion potential and strategy.
    """

    knowledge: Knowledge
    s_goal: Array
    plan: PlanResult | None
    servo: ServoConfig
    current_depth: Callable[[], ArrayLike] | None = None
    noise_px: float = 0.0
    planner: PlannerConfig = field(default_factory=PlannerConfig)


PlanFunction = Callable[[Knowledge, Array, Array, PlannerConfig], PlanResult]
BuildFunction = Callable[[ControllerInputs], Controller]


@dataclass(frozen=True)
class MethodSpec:
    """One method of the registry.

    Attributes
    ----------
    name : str
        The name used in configs (``methods = [...]``) and results rows.
    build : callable
        ``ControllerInputs -> Controller``.
    plan : callable or None
        ``(Knowledge, s_init, s_goal, PlannerConfig) -> PlanResult`` for a planned method; None otherwise.
    gain : {"gain", "tracking_gain"}
        The :class:`~vsplan.config.ServoConfig` field that is this method's gain lambda.
    description : str
        One line for reports and ``docs/``.
    """

    name: str
    build: BuildFunction
    plan: PlanFunction | None = None
    gain: Literal["gain", "tracking_gain"] = "gain"
    description: str = ""

    @property
    def planned(self) -> bool:
        """Whether the method plans image trajectories first (a planning failure is its outcome)."""
        return self.plan is not None

    def gain_value(self, servo: ServoConfig) -> float:
        """The gain lambda (1/s) this method uses under ``servo``."""
        return float(getattr(servo, self.gain))


# --------------------------------------------------------------------------------------- knowledge
def goal_depths(s_goal: Array, K_hat: Array, d_star_hat: float, n_star: ArrayLike = (0.0, 0.0, 1.0)) -> Array:
    r"""Desired depths the regulators are given, shape (N,) (m).

    .. math:: \hat Z^*_j = \hat d^* / (n^{*T} m^*_j)

    with ``m*_j`` the desired points normalized with ``K_hat`` (homogeneous) and ``n*`` the plane normal in
    the goal frame; with the planar planner's prior ``n* = (0, 0, 1)`` (the goal optical axis, the
    fronto-parallel paper case) every mark gets ``d*-hat``. Every method then knows the same about depth as
    the planar planned method: ``d*-hat``.

    Raises
    ------
    PointBehindCameraError
        A desired point is not in front of the plane's normal.
    """
    n = np.asarray(n_star, dtype=float).reshape(3)
    m = np.column_stack(((s_goal - K_hat[:2, 2]) / np.diag(K_hat)[:2], np.ones(len(s_goal))))
    den = m @ n
    if np.any(den <= 0):
        raise PointBehindCameraError("goal_depths: a desired point is not in front of the plane's normal")
    return float(d_star_hat) / den


# ----------------------------------------------------------------------------------- the built-ins
def _plan_known(kn: Knowledge, s_init: Array, s_goal: Array, planner: PlannerConfig) -> PlanResult:
    opts = {**planner.options(kn.image_size[0]), "mark_radius_m": kn.mark_radius_m}
    return plan_known_target(kn.model_points, s_init, s_goal, kn.K_hat, kn.image_size, joints=kn.joints,
                             **_occlusion(planner, kn, kn.occluders), **_strategy(planner, kn), **opts)  # fmt: skip


def _plan_planar(kn: Knowledge, s_init: Array, s_goal: Array, planner: PlannerConfig) -> PlanResult:
    opts = {**planner.options(kn.image_size[0]), "mark_radius_m": kn.mark_radius_m}
    return plan_planar_target(s_init, s_goal, kn.K_hat, kn.image_size, kn.d_star_hat, joints=kn.joints,
                              **_occlusion(planner, kn, kn.occluders_goal), **_strategy(planner, kn),
                              **opts)  # fmt: skip


def _strategy(planner: PlannerConfig, kn: Knowledge) -> dict:
    """The planners' strategy keywords (``plan.strategy``, the global planner's budget) and its generator, from
    ``kn.plan_seed`` (None: the planners seed it from the scene)."""
    rng = None if kn.plan_seed is None else np.random.default_rng(kn.plan_seed)
    return {**planner.search_options(), "rng": rng}


def _occlusion(planner: PlannerConfig, kn: Knowledge, occluders: tuple) -> dict:
    """The planners' occlusion keywords: the occluders if ``planner.occlusion_avoidance``, margin, clearance, gain."""
    if not (planner.occlusion_avoidance and occluders):
        return {}
    return {"occluders": list(occluders), **planner.occlusion_options()}


def _tracking(x: ControllerInputs) -> Controller:
    """Sec. 4, Eq. (14)-(16): track the planned image trajectories; with ``servo.replan_px``, replan online.

    A planar plan whose homography decomposition left another candidate normal (the two-fold ambiguity of
    Eq. 7) is wrapped in :class:`~vsplan.control.plane_normal.PlaneNormalCheck`: the tracking's first frames
    tell which normal the target has, and a rejected plan is replanned once with the other normal. A planar
    plan's tracker observes its depths online (``servo.tracking_depth = "observer"``,
    :mod:`vsplan.control.depth_observer`: the plan's depth ratios come from the normal a wrong ``K_hat``
    biases); a known-target plan on a planar model measures its marks' depths in every image from the
    model-to-image homography instead (:mod:`vsplan.control.model_depths`: ratios independent of ``K_hat``, no
    memory, so a push is not read as a depth change as the observer did, ``tests/test_occlusion_replanning.py``;
    the plan's where the taught noise ``x.noise_px`` leaves them undetermined);
    a non-planar model keeps the plan's depths (no measurement of that kind is built for it).
    """
    if x.plan is None:
        raise InvalidInputError("a planned method needs a plan (PlanResult); got None")
    sv, kn = x.servo, x.knowledge
    plan0, s_goal = x.plan, np.array(x.plan.features[-1], dtype=float)

    tol_m, tol_rad = 1e-3 * sv.convergence_translation_mm, math.radians(sv.convergence_rotation_deg)
    damping = feedback_damping(x.noise_px, float(kn.K_hat[0, 0]), sv.dt, sv.final_gain, tol_m, tol_rad)

    def build(plan: PlanResult) -> TrajectoryTrackingIBVS:
        online = sv.tracking_depth == "observer"
        measured = online and plan.method == "known_target" and is_planar(kn.model_points)
        return TrajectoryTrackingIBVS.from_plan(
            plan, kn.K_hat, sv.dt, d_star_hat=kn.d_star_hat, lam=sv.tracking_gain, lam_final=sv.final_gain,
            feedforward=sv.feedforward, integral_gain=sv.integral,
            integral_follows_feedforward=sv.integral_follows_feedforward,
            depth_observer=online and plan.n_star is not None, model_points=kn.model_points if measured else None,
            noise_px=x.noise_px, damping=damping, **sv.reference_timing(kn.image_size[0]),
        )  # fmt: skip

    def replan_from(s_now: Array, n_prior: ArrayLike | None = None) -> PlanResult:
        """A plan from the current image around the scene's occluders (as the first plan); a planar one with the
        decomposition prior ``n_prior`` if given."""
        # The first plan's options, with the configured iteration cap (None: derived from the replan's problem)
        # instead of the budget the first plan used.
        opts = {**plan0.options, "max_iterations": x.planner.max_iterations, **_strategy(x.planner, kn)}
        if plan0.method == "known_target":
            return plan_known_target(kn.model_points, s_now, s_goal, kn.K_hat, kn.image_size,
                                     **_occlusion(x.planner, kn, kn.occluders), **opts)  # fmt: skip
        extra = {} if n_prior is None else {"n_prior": np.asarray(n_prior, dtype=float)}
        return plan_planar_target(s_now, s_goal, kn.K_hat, kn.image_size, kn.d_star_hat, **extra,
                                  **_occlusion(x.planner, kn, kn.occluders_goal), **opts)  # fmt: skip

    def controller(plan: PlanResult, n_prior: ArrayLike | None = None) -> Controller:
        first = build(plan)
        if sv.replan_px is None:
            return first
        return ReplanningTracker(first, lambda s_now: replan_from(s_now, n_prior), build, sv.replan_px)

    def switched(plan: PlanResult) -> Controller:  # after a rejected normal: later replans keep the new one
        return controller(plan, plan.n_star)

    if plan0.method == "known_target" or plan0.n_star is None:
        return controller(plan0)
    return PlaneNormalCheck(
        plan0,
        switched,
        replan_from,
        kn.K_hat,
        first=controller(plan0),
        noise_px=x.noise_px,
        view_frames=(sv.initial_frames, sv.teach_frames),
    )


def _ibvs(interaction: str) -> BuildFunction:
    def build(x: ControllerInputs) -> Controller:
        kn = x.knowledge
        depth = None
        if interaction != "desired" and x.servo.ibvs_depth == "true_depth":
            if x.current_depth is None:
                raise InvalidInputError("servo.ibvs_depth = 'true_depth' needs a plant that measures the true depths")
            depth = x.current_depth
        Z_hat = goal_depths(x.s_goal, kn.K_hat, kn.d_star_hat)
        return ClassicalIBVS(x.s_goal, Z_hat, kn.K_hat, lam=x.servo.gain, interaction=interaction, current_depth=depth)

    build.__doc__ = f"Classical IBVS with L-hat at the {interaction} features (Eq. 4)."
    return build


def _pbvs(x: ControllerInputs) -> Controller:
    return PBVS(x.knowledge.model_points, x.s_goal, x.knowledge.K_hat, lam=x.servo.gain)


def _vs25d(x: ControllerInputs) -> Controller:
    kn = x.knowledge
    return Servo25D(x.s_goal, kn.K_hat, d_star_hat=kn.d_star_hat, lam=x.servo.gain, noise_px=x.noise_px)


BUILTIN_METHODS: tuple[MethodSpec, ...] = (
    MethodSpec("planned_known", _tracking, _plan_known, "tracking_gain", "planned path, known target (sec. 2)"),
    MethodSpec("planned_planar", _tracking, _plan_planar, "tracking_gain", "planned path, planar target (sec. 3)"),
    MethodSpec("ibvs_current", _ibvs("current"), description="IBVS, L at the current features"),
    MethodSpec("ibvs_desired", _ibvs("desired"), description="IBVS, L at the desired features"),
    MethodSpec("ibvs_mean", _ibvs("mean"), description="IBVS, mean of the two interaction matrices"),
    MethodSpec("pbvs", _pbvs, description="PBVS, pose by PnP with the target model"),
    MethodSpec("vs25d", _vs25d, description="2 1/2 D visual servoing (homography, d*-hat)"),
)

_REGISTRY: dict[str, MethodSpec] = {m.name: m for m in BUILTIN_METHODS}
_ENTRY_POINTS_LOADED = False


def register(spec: MethodSpec, *, replace: bool = False) -> MethodSpec:
    """Add ``spec`` to the registry (an entry point does this for a user's package).

    Raises
    ------
    InvalidInputError
        A method of that name exists (and ``replace`` is False), or ``spec`` is not a MethodSpec.
    """
    if not isinstance(spec, MethodSpec):
        raise InvalidInputError(f"a method must be a vsplan.methods.MethodSpec, got {type(spec).__name__}")
    if spec.name in _REGISTRY and not replace and _REGISTRY[spec.name] is not spec:
        raise InvalidInputError(f"method {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def load_entry_points(force: bool = False) -> None:
    """Register the methods of the ``vsplan.methods`` entry point group (once per process)."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED and not force:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        obj = ep.load()
        spec = obj() if callable(obj) and not isinstance(obj, MethodSpec) else obj
        if not isinstance(spec, MethodSpec):
            raise InvalidInputError(f"entry point {ep.name!r} ({ep.value}) is not a vsplan.methods.MethodSpec")
        if spec.name != ep.name:
            raise InvalidInputError(f"entry point {ep.name!r} names a method called {spec.name!r}")
        register(spec, replace=True)


def method_names() -> tuple[str, ...]:
    """Every registered method: the built-ins in report order, then the entry points'."""
    load_entry_points()
    return tuple(_REGISTRY)


def get_method(name: str) -> MethodSpec:
    """The :class:`MethodSpec` of ``name``.

    Raises
    ------
    InvalidInputError
        Unknown method (the message lists the registered ones).
    """
    if name not in _REGISTRY:
        load_entry_points()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise InvalidInputError(f"unknown method {name!r}; expected one of {method_names()}") from None


def planned_methods() -> tuple[str, ...]:
    """The registered methods that plan first."""
    return tuple(n for n in method_names() if _REGISTRY[n].planned)


def experiment_method(plan_method: str, servo_method: str) -> str:
    """The registry name of an experiment's ``(plan.method, servo.method)``.

    ``("known_target", "tracking")`` -> ``planned_known``, ``("planar_target", "tracking")`` ->
    ``planned_planar``, ``("none", m)`` -> ``m``.
    """
    if servo_method == "tracking":
        planned = {"known_target": "planned_known", "planar_target": "planned_planar"}
        if plan_method not in planned:
            raise InvalidInputError(f"servo.method = 'tracking' needs plan.method known_target or planar_target, "
                                    f"got {plan_method!r}")  # fmt: skip
        return planned[plan_method]
    return get_method(servo_method).name


def plan(name: str, knowledge: Knowledge, s_init: Array, s_goal: Array, planner: PlannerConfig) -> PlanResult:
    """Run the planner of the planned method ``name`` on measured views.

    Raises
    ------
    InvalidInputError
        ``name`` is not a planned method (or the planner refuses its inputs).
    """
    spec = get_method(name)
    if spec.plan is None:
        raise InvalidInputError(f"method {name!r} does not plan")
    return spec.plan(knowledge, s_init, s_goal, planner)


def make_controller(name: str, inputs: ControllerInputs) -> tuple[Controller, float]:
    """The controller of method ``name`` and the gain lambda it uses (1/s).

    Raises
    ------
    InvalidInputError
        Unknown method; a planned method without a plan.
    """
    spec = get_method(name)
    return spec.build(inputs), spec.gain_value(inputs.servo)


__all__ = [
    "BUILTIN_METHODS",
    "ENTRY_POINT_GROUP",
    "ControllerInputs",
    "Knowledge",
    "MethodSpec",
    "experiment_method",
    "get_method",
    "goal_depths",
    "load_entry_points",
    "make_controller",
    "method_names",
    "plan",
    "planned_methods",
    "register",
]
