"""The fast planner (compiled kernel, vsplan.planning.fast) gives the reference planner's path.

The reference is the readable ``core.generate_path`` with ``KnownTargetModel`` / ``PlanarTargetModel``
(checked by finite differences in test_planning_forces.py). Both implementations run the same equations
(Eq. 1-3, 9-11), both barriers, step policy and stall detection; they may differ only by floating-point
rounding, so here they must agree on the status, the number of steps and the message, on the features to
1e-9 px and on Upsilon to 1e-12, on the paper case, on every status, and on random cases.
No timing is asserted (experiments/benchmarks/plan_speed.py measures the speed).
"""

import subprocess
import sys

import numpy as np
import pytest

from vsplan.camera import image_margin
from vsplan.cases import make_case, paper_case
from vsplan.geometry import Lw_inverse, make_pose, rotvec_to_matrix
from vsplan.homography import planar_motion_from_images
from vsplan.planning import PlanStatus, fast, plan_known_target, plan_planar_target
from vsplan.planning.core import PlannerOptions, generate_path, image_rate, repulsive_force
from vsplan.planning.known import KnownTargetModel
from vsplan.planning.planar import PlanarTargetModel
from vsplan.planning.potentials import ImageLimits, influence_distances

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size


def plan(kind, case, implementation, **opts):
    if kind == "known":
        return plan_known_target(
            case.model_points, case.s_init, case.s_goal, K, SIZE, implementation=implementation, **opts
        )
    return plan_planar_target(case.s_init, case.s_goal, K, SIZE, case.d_star, implementation=implementation, **opts)


def assert_same_plan(f, r):
    """Fast ``f`` and reference ``r`` PlanResults agree (to rounding) field by field."""
    assert (f.status, f.steps, f.message) == (r.status, r.steps, r.message)
    assert f.method == r.method and f.options == r.options and f.image_size == r.image_size
    np.testing.assert_array_equal(f.K, r.K)
    np.testing.assert_allclose(f.upsilon, r.upsilon, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f.features, r.features, rtol=1e-13, atol=1e-9)  # rtol: points far off-image
    np.testing.assert_allclose(f.margin_px, r.margin_px, rtol=1e-13, atol=1e-9)
    np.testing.assert_allclose(f.step_length, r.step_length, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f.force_attractive, r.force_attractive, rtol=0, atol=1e-12)
    scale = max(1.0, float(np.abs(r.force_repulsive).max()))
    np.testing.assert_allclose(f.force_repulsive, r.force_repulsive, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(f.gMk, r.gMk, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f.endpoint_residual_px, r.endpoint_residual_px, rtol=0, atol=1e-9)
    for name in ("depths", "rho", "n_star"):
        a, b = getattr(f, name), getattr(r, name)
        assert (a is None) == (b is None), name
        if a is not None:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=name)
    assert f.d_star == r.d_star


def check(kind, case, **opts):
    """The field's plan both ways (``strategy="field"``: the compiled kernel against the reference generator)."""
    opts.setdefault("strategy", "field")
    f = plan(kind, case, "fast", **opts)
    r = plan(kind, case, "reference", **opts)
    assert_same_plan(f, r)
    return f


# --- the paper case and its variants -------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["known", "planar"])
@pytest.mark.parametrize("barrier", ["smooth", "paper"])
@pytest.mark.parametrize("repulsion", [True, False])
@pytest.mark.parametrize("alpha", [20.0, 50.0])
def test_paper_case(kind, alpha, repulsion, barrier):
    f = check(kind, CASE, alpha=alpha, repulsion=repulsion, barrier=barrier)
    assert f.status == PlanStatus.CONVERGED


@pytest.mark.parametrize("kind", ["known", "planar"])
@pytest.mark.parametrize(
    ("opts", "status"),
    [
        ({"max_iterations": 50}, PlanStatus.ITERATION_CAP),
        ({"alpha": 20.0, "step_px": 8.0, "min_step_px": 8.0}, PlanStatus.STEP_COLLAPSE),
        ({"alpha": 20.0, "step_px": 8.0}, PlanStatus.CONVERGED),
        ({"alpha": 200.0, "stall_window": 10, "stall_fraction": 0.99}, PlanStatus.LOCAL_MINIMUM),
        ({"alpha": 40.0, "a": 0.3, "b": 2.5, "displacement_fraction": 0.2}, None),
        ({"alpha": 120.0, "barrier": "paper", "goal_fraction": 0.9}, None),
    ],
)
def test_statuses_and_options(kind, opts, status):
    f = check(kind, CASE, **opts)
    if status is not None:
        assert f.status == status, f.message


def behind_case():
    """Initial camera beyond the target, turned by 170 deg about y: a symmetric case."""
    pose = make_pose(rotvec_to_matrix([0, np.deg2rad(170), 0]), [0, 0, 0.8])
    return make_case(CASE.intrinsics, CASE.model_points, CASE.gMo, pose)


def test_point_behind_camera_case():
    """Without the barrier, the straight line in Upsilon takes a point behind the camera: DEGENERATE."""
    f = check("known", behind_case(), repulsion=False)
    assert f.status == PlanStatus.DEGENERATE


def test_ill_conditioned_symmetric_case():
    """With the barrier, ``behind_case`` follows a symmetric path that is unstable in its symmetric components.

    Rounding-level differences grow along it: the reference moves by more than 1e-9 (here it even takes one
    step more or less) when ``s_init`` is changed by 1e-15 relative. Fast and reference sum every product in
    the same order (``geometry.seq_matmul``), so they still agree to the tolerances of ``assert_same_plan``.
    """
    case = behind_case()
    f = plan("known", case, "fast")
    r = plan("known", case, "reference")
    assert_same_plan(f, r)
    assert f.status == PlanStatus.CONVERGED
    g = plan_known_target(
        case.model_points, case.s_init * (1 + 1e-15), case.s_goal, K, SIZE, implementation="reference"
    )
    assert g.status == PlanStatus.CONVERGED
    assert g.steps != r.steps or np.abs(g.upsilon - r.upsilon).max() > 1e-9


# --- random cases ------------------------------------------------------------------------------------------


def random_case(rng, planar):
    """A target of 4-8 random points seen by a random camera aimed near it, both views well inside the image."""
    while True:
        n = int(rng.integers(4, 9))
        z = np.zeros(n) if planar else rng.uniform(-0.05, 0.05, n)
        pts = np.column_stack((rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), z))
        phi, psi, dist = np.deg2rad(rng.uniform(0, 60)), rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 0.8)
        c = -dist * np.array([np.sin(phi) * np.cos(psi), np.sin(phi) * np.sin(psi), np.cos(phi)])
        aim = np.append(rng.uniform(-0.05, 0.05, 2), 0.0)
        ez = (aim - c) / np.linalg.norm(aim - c)
        ex = rng.normal(size=3)
        ex -= (ex @ ez) * ez
        ex /= np.linalg.norm(ex)
        case = make_case(
            CASE.intrinsics, pts, CASE.gMo, CASE.gMo @ make_pose(np.column_stack((ex, np.cross(ez, ex), ez)), c)
        )
        ok = min(image_margin(case.s_init, SIZE).min(), image_margin(case.s_goal, SIZE).min()) > 5
        if ok and np.linalg.svd(case.s_init - case.s_init.mean(0), compute_uv=False)[1] > 20:
            return case


def random_options(rng):
    return {
        "alpha": float(rng.uniform(15, 120)),
        "barrier": str(rng.choice(["smooth", "paper"])),
        "repulsion": bool(rng.random() < 0.8),
        "step_px": float(rng.choice([2.5, 5.0, 10.0])),  # coarse steps keep the reference runs short
        "a": float(rng.uniform(0.5, 2.0)),
        "b": float(rng.uniform(0.5, 2.0)),
        "displacement_fraction": float(rng.uniform(0.2, 0.8)),
    }


def _random_cases(n=32, seed=2):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        planar = i % 4 != 3  # every 4th target is not coplanar (known target only)
        out.append((random_case(rng, planar), random_options(rng), planar))
    return out


RANDOM = _random_cases()


def perturbed(case):
    """The same case with 1e-12 px added to the initial image: probes the reference's own conditioning."""
    return case.__class__(case.intrinsics, case.model_points, case.gMo, case.gMi, case.s_init + 1e-12, case.s_goal)


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_random_cases(kind):
    """>= 20 random cases per planner agree to the tolerances of ``assert_same_plan``.

    A mismatch is excused only where the reference itself is shown to be ill-conditioned: moving the initial
    image by 1e-12 px moves the reference path by more than 1e-6 (zig-zag near a local minimum doubles a
    perturbation every step). There the fast path must still end with the same status.
    """
    strict, excused = [], []
    for i, (case, opts, planar) in enumerate(RANDOM):
        if kind == "planar" and not planar:
            continue
        f = plan(kind, case, "fast", **opts)
        r = plan(kind, case, "reference", **opts)
        try:
            assert_same_plan(f, r)
            strict.append(i)
        except AssertionError:
            g = plan(kind, perturbed(case), "reference", **opts)
            spread = np.abs(g.upsilon - r.upsilon).max() if g.steps == r.steps else np.inf
            if spread < 1e-6:
                raise AssertionError(
                    f"random case {i} ({opts}): fast and reference differ on a well-conditioned path"
                ) from None
            assert f.status == r.status, f"random case {i}: {f.status} != {r.status}"
            excused.append(i)
    print(f"{kind}: {len(strict)} random cases agree to 1e-12 / 1e-9 px; ill-conditioned (status only): {excused}")
    assert len(strict) >= 20
    assert len(excused) <= 2


def test_random_cases_cover_several_outcomes():
    """The random set is not trivial: both barriers, with and without repulsion, and plans that convergence."""
    seen = set()
    for case, opts, _ in RANDOM:
        seen.add((plan("known", case, "fast", **opts).status, opts["repulsion"], opts["barrier"]))
    assert {
        (PlanStatus.CONVERGED, True, "smooth"),
        (PlanStatus.CONVERGED, True, "paper"),
        (PlanStatus.CONVERGED, False, "smooth"),
    } <= seen


# --- the raw path and the kernel's pieces -----------------------------------------------------------------


def models():
    gP = CASE.model_points @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    motion, _, _ = planar_motion_from_images(CASE.s_goal, CASE.s_init, K)
    return {"known": KnownTargetModel(gP, K), "planar": PlanarTargetModel(CASE.s_goal, motion.n_star, K, d_star=0.37)}


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_path_dicts_agree(kind):
    """generate_path_fast returns generate_path's dictionary, including depth, gRc and margin_px."""
    model = models()[kind]
    ups0 = np.array([0.01, 0.01, 0.0, 0.05, -0.05, 0.2])  # image inside, barrier active on the way
    if kind == "planar":
        ups0[:3] /= 0.37
    opts = PlannerOptions(alpha=150.0)
    f = fast.generate_path_fast(model, ups0, K, SIZE, opts)
    r = generate_path(model, ups0, K, SIZE, opts)
    assert f.keys() == r.keys()
    assert (f["status"], f["message"]) == (r["status"], r["message"])
    assert f["max_iterations"] == r["max_iterations"]
    for key in (
        "upsilon",
        "features",
        "depth",
        "gRc",
        "force_attractive",
        "force_repulsive",
        "margin_px",
        "step_length",
    ):
        assert f[key].shape == r[key].shape, key
        np.testing.assert_allclose(f[key], r[key], rtol=1e-10, atol=1e-10, err_msg=key)


def test_rotation_and_lw_inverse_match_geometry():
    kn = fast.kernels()
    rng = np.random.default_rng(5)
    vecs = [np.zeros(3), [1e-13, 0, 0], [2e-4, -1e-4, 5e-4], [0, 0, np.pi], [0, np.pi - 1e-9, 0]]
    vecs += [rng.normal(size=3) * s for s in (1e-3, 0.1, 1.0, 2.0) for _ in range(10)]
    R = np.empty((3, 3))
    Li = np.empty((3, 3))
    for w in vecs:
        w = np.asarray(w, dtype=float)
        kn.rotvec_to_matrix(w[0], w[1], w[2], R)
        np.testing.assert_allclose(R, rotvec_to_matrix(w), rtol=0, atol=1e-15)
        kn.lw_inverse(w[0], w[1], w[2], Li)
        np.testing.assert_allclose(Li, Lw_inverse(w), rtol=0, atol=1e-14)


@pytest.mark.parametrize("barrier", ["smooth", "paper"])
@pytest.mark.parametrize("kind", ["known", "planar"])
def test_kernel_features_jacobian_and_repulsive_force_match_models(kind, barrier):
    model = models()[kind]
    kn = fast.kernels()
    code, pts, nvec, d_star = fast._model_data(model, K)
    lim = ImageLimits.from_intrinsics(K, SIZE, 150.0)
    pg = model.features(np.zeros(6))[0]
    alpha_je = influence_distances(pg[:, 0] - K[0, 2], pg[:, 1] - K[1, 2], lim, 0.5)
    rng = np.random.default_rng(9)
    n = pts.shape[0]
    p, depth, R, Li, g, fr = (
        np.empty((n, 2)),
        np.empty(n),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty(2 * n),
        np.empty(6),
    )
    J = np.empty((2 * n, 6))
    tscale = 1.0 if kind == "known" else CASE.d_star
    active = 0
    for _ in range(3000):
        if active == 30:
            break
        ups = np.concatenate((rng.normal(scale=0.12, size=3) / tscale, rng.normal(scale=0.4, size=3)))
        kn.features(code, pts, nvec, K[0, 0], K[1, 1], K[0, 2], K[1, 2], ups, p, depth, R)
        p_ref, depth_ref, R_ref = model.features(ups)
        np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(depth, depth_ref, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(R, R_ref, rtol=0, atol=1e-15)
        if np.any(depth <= 0) or image_margin(p, SIZE).min() <= 0:
            continue
        kn.jacobian(code, d_star, K[0, 0], K[1, 1], K[0, 2], K[1, 2], ups, p, depth, R, Li, J)
        J_ref = model.jacobian(ups, p_ref, depth_ref, R_ref)
        np.testing.assert_allclose(J, J_ref, rtol=1e-12, atol=1e-12 * np.abs(J_ref).max())
        direc = rng.normal(size=6)
        assert kn.image_rate(J, direc) == pytest.approx(image_rate(J_ref, direc), rel=1e-12)
        nz = kn.barrier_gradient(
            kn.SMOOTH if barrier == "smooth" else kn.PAPER,
            K[0, 2],
            K[1, 2],
            lim.u_m,
            lim.u_M,
            lim.v_m,
            lim.v_M,
            alpha_je,
            p,
            g,
        )
        kn.repulsive_force(J, g, 1.0, nz, fr)
        fr_ref = repulsive_force(model, ups, p_ref, depth_ref, R_ref, K, lim, alpha_je, barrier)
        np.testing.assert_allclose(fr, fr_ref, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(fr_ref).max()))
        active += bool(np.any(fr_ref))
    assert active == 30


# --- entry points -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_entry_points_use_the_fast_path_by_default(kind, monkeypatch):
    calls = []
    original = fast.generate_path_fast

    def spy(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(fast, "generate_path_fast", spy)
    if kind == "known":
        plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE)
    else:
        plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star)
    assert calls == [1]
    plan(kind, CASE, "reference")
    assert calls == [1]


def test_unknown_implementation_is_refused():
    with pytest.raises(ValueError, match="implementation"):
        plan("known", CASE, "cuda")
    with pytest.raises(ValueError, match="implementation"):
        plan("planar", CASE, "numpy")


def test_warmup_and_lazy_numba_import():
    """warmup() compiles (or loads) the kernel's one specialization, which both planners then use."""
    seconds = fast.warmup()
    assert isinstance(seconds, float) and np.isfinite(seconds)
    dispatcher = fast.kernels().generate_path
    compiled = list(dispatcher.signatures)
    assert len(compiled) == 1, compiled  # ready after warmup: no compilation left for the first plan
    plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE)
    plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star)
    assert list(dispatcher.signatures) == compiled  # "both planners share one compiled specialization"
    code = "import sys, vsplan.planning; print('numba' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False", "import vsplan.planning must not import numba (it is loaded on the first fast plan)"
