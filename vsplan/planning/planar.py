"""Unknown planar target planner (sec. 3): homography, ``Upsilon = [gtc / d*, u theta]``, Eq. (9)-(11)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import interaction_matrix_pixels, pixel_to_normalized
from vsplan.errors import InvalidInputError
from vsplan.geometry import M_upsilon, matrix_to_rotvec, rotvec_to_matrix, seq_matmul
from vsplan.homography import homography_from_motion, planar_motion_from_images, rho, transfer_points
from vsplan.planning.core import PlannerOptions, build_result, stack_poses
from vsplan.planning.fast import Implementation, check_implementation
from vsplan.planning.global_search import SearchOptions
from vsplan.planning.inputs import validate_views
from vsplan.planning.joint_limits import JointLimitSettings
from vsplan.planning.kinds import PLANAR
from vsplan.planning.occlusion import occlusion_potential
from vsplan.planning.result import PlanResult
from vsplan.planning.strategy import Strategy, check_strategy, plan_path


class PlanarTargetModel:
    """``s(Upsilon)`` by Eq. (11) and ``ds/dUpsilon`` by Eq. (9)-(10) for a planar target.

    ``H_k = gRk^T - gRk^T t_{d*,k} n*^T`` (Eq. 7), ``mu_j p_jk = A H_k A^-1 p*_j`` (Eq. 11),
    ``rho_jk`` by Eq. (8), and ``ds/dUpsilon = L(s, d*) M_Upsilon(d*) = J^T`` with
    ``L(s, d*) = [S / d*, Q]`` (Eq. 9) and ``M_Upsilon(d*) = diag(d* gRc^T, Lw^-1)`` (Eq. 10). ``d*`` enters
    only through that product, where it cancels: ``J = [gRc S^T ; Lw^-T Q^T]`` (sec. 3.2).
    """

    def __init__(self, p_star: Array, n_star: Array, K: Array, d_star: float) -> None:
        self.K = np.asarray(K, dtype=float)
        self.fx, self.fy = self.K[0, 0], self.K[1, 1]
        self.u0, self.v0 = self.K[0, 2], self.K[1, 2]
        m = pixel_to_normalized(p_star, self.K)
        self.m_star = np.column_stack((m, np.ones(len(m))))
        self.n_star = np.asarray(n_star, dtype=float)
        self.d_star = float(d_star)

    def homography(self, upsilon: Array) -> tuple[Array, Array]:
        """Euclidean homography ``H_k`` (Eq. 7 from ``Upsilon_k``) and ``gRk``."""
        R = rotvec_to_matrix(upsilon[3:])
        return homography_from_motion(R, upsilon[:3], self.n_star), R

    def features(self, upsilon: Array) -> tuple[Array, Array, Array]:
        """Planned pixels (N, 2) by Eq. (11), ``rho`` (N,) by Eq. (8), ``gRc``."""
        H, R = self.homography(upsilon)
        m = transfer_points(H, self.m_star)
        r = rho(R, upsilon[:3], self.n_star, m)
        p = np.column_stack((self.fx * m[:, 0] + self.u0, self.fy * m[:, 1] + self.v0))
        return p, r, R

    def jacobian(self, upsilon: Array, p: Array, depth: Array, gRc: Array) -> Array:
        """``J^T = L(s, d*) M_Upsilon(d*)`` (2N, 6), px per Upsilon unit: :func:`planar_target_jacobian`."""
        return planar_target_jacobian(p, depth, self.K, upsilon[3:], gRc, self.d_star)

    def kernel_data(self) -> tuple[int, Array, Array, float]:
        """``(PLANAR, m*, n*, d*)`` for the compiled kernel (:mod:`vsplan.planning._kernels`)."""
        return (
            PLANAR,
            np.ascontiguousarray(self.m_star, dtype=float),
            np.ascontiguousarray(self.n_star, dtype=float),
            float(self.d_star),
        )

    def depths_m(self, depth: Array) -> Array:
        """Depths ``Z = rho d*`` (m), (N,), from :meth:`features`' ``rho`` (Eq. 8) and the model's ``d*`` (the
        estimate ``d*-hat`` the plan is given)."""
        return np.asarray(depth, dtype=float) * self.d_star


def planar_target_jacobian(p: Array, rho_: Array, K: Array, thetau: Array, gRc: Array, d_star: float) -> Array:
    r"""Image Jacobian of the planar parameterization ``[t/d*, u theta]``, Eq. (9)-(10), (2N, 6) px per unit.

    .. math:: \mathbf{J}^T = \mathbf{L}(\mathbf{s}, d^*) \mathbf{M}_\Upsilon(d^*), \quad
              \mathbf{L}(\mathbf{s}, d^*) = \left[\tfrac{1}{d^*}\mathbf{S} \ \ \mathbf{Q}\right] \ (9), \quad
              \mathbf{M}_\Upsilon(d^*) = \begin{bmatrix} d^* {}^g\mathbf{R}_c^T & 0 \\ 0 & L_w^{-1}
              \end{bmatrix} \ (10)

    ``L(s, d*)`` is Eq. (4)'s interaction matrix with ``Z_j = rho_j d*`` (its translation block is ``S / d*``,
    its rotation block ``Q``), in pixels. ``d*`` cancels in the product (sec. 3.2, "Influence of d*"):
    ``J = [gRc S^T ; Lw^-T Q^T]``, so the image trajectories do not depend on it.
    """
    return seq_matmul(interaction_matrix_pixels(p, rho_ * d_star, K), M_upsilon(thetau, gRc, d_star))


def plan_planar_target(
    s_init: ArrayLike,
    s_goal: ArrayLike,
    K: ArrayLike,
    image_size: tuple[int, int],
    d_star: float,
    *,
    n_prior: ArrayLike = (0.0, 0.0, 1.0),
    implementation: Implementation = "fast",
    occluders: list | None = None,
    occlusion_margin_px: float | None = None,
    occlusion_gain: float = 1.0,
    occlusion_clearance_px: float | None = None,
    joints: JointLimitSettings | None = None,
    strategy: Strategy = "auto",
    search: SearchOptions | None = None,
    rng: np.random.Generator | None = None,
    **options,
) -> PlanResult:
    """Plan image trajectories for an unknown planar target (sec. 3).

    Parameters
    ----------
    s_init, s_goal : array_like, shape (N, 2)
        Initial and desired image points (px), N >= 4 coplanar points, same order.
    K : array_like, shape (3, 3)
        Intrinsics ``A`` the planner uses (an estimate; sec. 3.2 shows the trajectories hardly depend on it).
    image_size : (int, int)
        ``(width, height)`` in pixels.
    d_star : float
        Estimate of ``d*`` (m), the distance of the plane to the goal camera. The image trajectories do not
        depend on it (sec. 3.2); it only scales the planned camera translations ``gMk``.
    n_prior : array_like, shape (3,)
        Prior plane normal in the goal frame for the decomposition choice
        (:func:`vsplan.homography.choose_decomposition`).
    implementation : {"fast", "reference"}
        ``"fast"`` (default) runs Eq. (1) in the compiled kernel of :mod:`vsplan.planning.fast`;
        ``"reference"`` runs the readable :func:`~vsplan.planning.core.generate_path` with
        :class:`PlanarTargetModel`. Both give the same path (to rounding).
    occluders : list of array_like, each (V, 3), optional
        Vertices of convex occluders in the **goal camera frame** (m). They are scaled like the translation,
        ``gX / d*`` with the ``d_star`` estimate, so the planner works in ``t / d*`` only
        (:mod:`vsplan.planning.occlusion`, in both implementations).
    occlusion_margin_px, occlusion_gain, occlusion_clearance_px : float or None
        Margin ``m`` (px), gain ``b_o`` and clearance ``c`` (px) of the occlusion potential; None: their
        defaults for the image width (:func:`~vsplan.planning.occlusion.default_margin`, ``default_clearance``).
    joints, strategy, search, rng
        The robot (T-RA 2002), which planner makes the plan (``"auto"``: the field, then the global search when
        it stalls), the global planner's settings and its generator: as for
        :func:`~vsplan.planning.known.plan_known_target`.
    **options
        Fields of :class:`~vsplan.planning.core.PlannerOptions`.

    Returns
    -------
    PlanResult
        ``method="planar_target"``, with ``rho`` (Eq. 8) for the servo's ``L(s*_k, d*-hat)``.
    """
    opts = PlannerOptions(**options)
    check_implementation(implementation)
    check_strategy(strategy)
    si, sg, K, size = validate_views(s_init, s_goal, K, image_size)
    opts = opts.for_image(size[0])
    if not (np.isfinite(d_star) and d_star > 0):
        raise InvalidInputError(f"d_star must be a positive distance in metres, got {d_star}")
    motion, G, H = planar_motion_from_images(sg, si, K, n_prior)
    ups0 = np.concatenate((motion.gtc_over_d, matrix_to_rotvec(motion.gRc)))
    model = PlanarTargetModel(sg, motion.n_star, K, d_star)
    arm = None if joints is None else joints.model(ups0, float(d_star))
    gX = [np.asarray(X, dtype=float) / d_star for X in occluders or ()]
    occlusion = occlusion_potential(gX, K, size[0], occlusion_margin_px, occlusion_gain,
                                    occlusion_clearance_px) if gX else None  # fmt: skip
    path = plan_path(model, ups0, K, size, opts, implementation, occlusion=occlusion, joints=arm, strategy=strategy,
                     search=search, rng=rng)  # fmt: skip
    gMk = stack_poses(path["gRc"], d_star * path["upsilon"][:, :3])
    return build_result(
        "planar_target",
        path,
        si,
        sg,
        K,
        size,
        opts,
        gMk=gMk,
        rho=path["depth"],
        d_star=float(d_star),
        n_star=motion.n_star,
    )
