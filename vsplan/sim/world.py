"""The PyBullet world: one ``BulletClient`` in DIRECT mode, owned by :class:`SimWorld`.

Nothing in :mod:`vsplan.sim` uses PyBullet's module-level client: every function that touches the
simulation receives the :class:`SimWorld` (or its ``client``) explicitly.
"""

from __future__ import annotations

from types import TracebackType

import numpy as np
import pybullet
import pybullet_data
from numpy.typing import ArrayLike
from pybullet_utils.bullet_client import BulletClient

from vsplan.errors import InvalidInputError
from vsplan.sim.pbutil import quiet_native_output

#: Standard gravity in the world frame (z up), m/s^2: what a world with dynamic actuation uses.
EARTH_GRAVITY = (0.0, 0.0, -9.81)


class SimWorld:
    """A headless PyBullet simulation (``pybullet.DIRECT``), gravity off by default.

    With kinematic actuation (:mod:`vsplan.sim.robots`) nothing is simulated, so gravity is irrelevant; with
    dynamic actuation the scene passes :data:`EARTH_GRAVITY` and the robots' motors hold the arm against it.

    Parameters
    ----------
    time_step : float
        Physics time step (s), > 0.
    gravity : array_like, shape (3,)
        Gravity in the world frame (m/s^2); zero by default.

    Attributes
    ----------
    client : BulletClient
        The one client of this world; ``None`` after :meth:`close`.
    time_step : float
    """

    def __init__(self, time_step: float = 1.0 / 240.0, gravity: ArrayLike = (0.0, 0.0, 0.0)) -> None:
        if not (np.isfinite(time_step) and time_step > 0):
            raise InvalidInputError(f"time_step must be > 0 s, got {time_step}")
        g = np.asarray(gravity, dtype=float).reshape(3)
        self.time_step = float(time_step)
        with quiet_native_output():  # PyBullet prints 'argv[0]=' on stdout when connecting
            self._client: BulletClient | None = BulletClient(connection_mode=pybullet.DIRECT)
        self._client.setAdditionalSearchPath(pybullet_data.getDataPath())
        self._client.setGravity(*g.tolist())
        self._client.setTimeStep(self.time_step)

    @property
    def client(self) -> BulletClient:
        """The PyBullet client; raises ``RuntimeError`` once the world is closed."""
        if self._client is None:
            raise RuntimeError("SimWorld is closed")
        return self._client

    @property
    def is_open(self) -> bool:
        """Whether :meth:`close` has not been called yet."""
        return self._client is not None

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` time steps (``n * time_step`` seconds)."""
        for _ in range(int(n)):
            self.client.stepSimulation()

    def physics_steps(self, duration: float, min_rate_hz: float = 240.0) -> int:
        """Set the time step so that ``duration`` seconds are ``n = ceil(duration * min_rate_hz)`` steps; return n.

        The time step becomes ``duration / n`` (a rate >= ``min_rate_hz``); it is set only when it changes, so
        a fixed control period keeps one time step. The caller then runs :meth:`step` ``n`` times.
        """
        if not (np.isfinite(duration) and duration > 0) or not (np.isfinite(min_rate_hz) and min_rate_hz > 0):
            raise InvalidInputError(f"duration and min_rate_hz must be > 0, got {duration}, {min_rate_hz}")
        n = max(1, int(np.ceil(duration * min_rate_hz - 1e-9)))
        h = duration / n
        if abs(h - self.time_step) > 1e-15:
            self.time_step = h
            self.client.setTimeStep(h)
        return n

    def add_table(
        self,
        top_z: float = 0.0,
        half_size: float = 20.0,
        rgba: tuple[float, float, float, float] = (0.25, 0.25, 0.25, 1.0),
    ) -> int:
        """Add a large visual-only table top: the square ``|x|, |y| <= half_size`` of the plane ``z = top_z``.

        It is a single upward-facing quad (two triangles): TinyRenderer's cost grows with the screen area
        of every triangle, and a 12-triangle box this large costs ~5x more per frame (measured). The table
        is large (default 40 m x 40 m) so that tilted cameras see table, not the renderer's white
        background, down to a few degrees below the horizon. Returns the PyBullet body id.
        """
        c = self.client
        h = float(half_size)
        vis = c.createVisualShape(
            pybullet.GEOM_MESH,
            vertices=[[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]],
            indices=[0, 1, 2, 0, 2, 3],
            normals=[[0.0, 0.0, 1.0]] * 4,
            rgbaColor=list(rgba),
        )
        return int(c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis, basePosition=[0.0, 0.0, top_z]))

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if self._client is not None:
            try:
                self._client.disconnect()
            finally:
                self._client = None

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
