"""The rendered camera's image sensor: optics blur, photon (shot) noise, read noise, quantization, illumination.

TinyRenderer gives a noise-free image; a real camera counts photo-electrons. :class:`SensorModel` turns the
rendered grey level ``I`` (0-255, box-filtered over the pixel by the renderer) into what a monochrome
machine-vision camera delivers:

1. optics: an optional Gaussian defocus blur (``defocus_sigma_px``); motion blur is the plant's (it
   averages renders along the camera's motion over the exposure, :class:`~vsplan.sim.bullet_plant.BulletPlant`);
2. exposure: the mean number of electrons ``mu = e(t) x_w (I / 255)``, with ``x_w = exposure * full_well``
   the electrons of a rendered white pixel and ``e(t) = 1 + a sin(2 pi t / T)`` an illumination change;
3. noise: ``n_e ~ Poisson(mu) + N(0, sigma_r^2)`` (photon noise, read noise), clipped to the full well
   (above :data:`POISSON_EXACT_BELOW_E` electrons the Poisson law's normal approximation);
4. quantization: ``DN = round(g n_e)`` clipped to ``[0, 2^b - 1]`` (``g`` DN per electron, ``b`` bits),
   delivered as 8-bit grey levels ``round(DN 255 / (2^b - 1))``.

The default is a global-shutter machine-vision camera on the Sony IMX273 sensor (e.g. Basler ace
acA1440-220um): EMVA 1288 saturation capacity about 10.7 ke-, temporal dark noise about 2.2 e-, streamed as
Mono8 with the full well at full scale; exposed so that the white marks reach 80 % of the full well
(headroom below saturation, as an operator sets a camera's exposure).

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan._types import Array
from vsplan.config import SensorConfig
from vsplan.errors import InvalidInputError

#: Mean electrons below which the photon noise is drawn from the Poisson law itself (above: its normal
#: approximation with the same mean and variance).
POISSON_EXACT_BELOW_E = 30.0


@dataclass(frozen=True)
class SensorModel:
    """A monochrome camera's sensor (see the module docstring for the model).

    Attributes
    ----------
    full_well_e : float
        Saturation capacity (electrons).
    read_noise_e : float
        Temporal dark (read) noise, standard deviation (electrons).
    bit_depth : int
        Bits of the delivered pixel values, 1-8.
    exposure : float
        Electrons of a rendered white pixel as a fraction of the full well (> 0; 1 puts white at saturation).
    gain_dn_per_e : float or None
        Conversion gain (DN per electron); None: the full well maps to full scale, ``(2^b - 1) / full_well``.
    defocus_sigma_px : float
        Standard deviation of the Gaussian defocus blur (px); 0 = in focus.
    exposure_time_s : float
        Exposure time (s): the motion blur's extent.
    motion_blur_samples : int
        Renders averaged over the exposure (0 = no motion blur).
    illumination_amplitude : float
        ``a`` of ``e(t) = 1 + a sin(2 pi t / T)``, in [0, 1).
    illumination_period_s : float
        ``T`` (s).
    """

    full_well_e: float = 10700.0
    read_noise_e: float = 2.2
    bit_depth: int = 8
    exposure: float = 0.8
    gain_dn_per_e: float | None = None
    defocus_sigma_px: float = 0.0
    exposure_time_s: float = 0.005
    motion_blur_samples: int = 0
    illumination_amplitude: float = 0.0
    illumination_period_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("full_well_e", "exposure", "exposure_time_s", "illumination_period_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"sensor.{name} must be > 0, got {v}")
        for name in ("read_noise_e", "defocus_sigma_px"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InvalidInputError(f"sensor.{name} must be >= 0, got {v}")
        if not (1 <= int(self.bit_depth) <= 8):
            raise InvalidInputError(f"sensor.bit_depth must be 1-8, got {self.bit_depth}")
        if self.gain_dn_per_e is not None and not (math.isfinite(self.gain_dn_per_e) and self.gain_dn_per_e > 0):
            raise InvalidInputError(f"sensor.gain_dn_per_e must be > 0, got {self.gain_dn_per_e}")
        if not (0 <= self.illumination_amplitude < 1):
            a = self.illumination_amplitude
            raise InvalidInputError(f"sensor.illumination_amplitude must be in [0, 1), got {a}")
        if self.motion_blur_samples < 0:
            raise InvalidInputError(f"sensor.motion_blur_samples must be >= 0, got {self.motion_blur_samples}")

    @classmethod
    def from_config(cls, cfg: SensorConfig) -> SensorModel | None:
        """The model of a ``[sensor]`` section, or None when ``enabled = false`` (the renderer's ideal image)."""
        if not cfg.enabled:
            return None
        return cls(full_well_e=cfg.full_well_e, read_noise_e=cfg.read_noise_e, bit_depth=cfg.bit_depth,
                   exposure=cfg.exposure, gain_dn_per_e=cfg.gain_dn_per_e, defocus_sigma_px=cfg.defocus_sigma_px,
                   exposure_time_s=cfg.exposure_time_s, motion_blur_samples=cfg.motion_blur_samples,
                   illumination_amplitude=cfg.illumination_amplitude,
                   illumination_period_s=cfg.illumination_period_s)  # fmt: skip

    @property
    def max_dn(self) -> int:
        """Largest pixel value ``2^b - 1`` (DN)."""
        return (1 << int(self.bit_depth)) - 1

    @property
    def gain(self) -> float:
        """Conversion gain ``g`` (DN per electron)."""
        return self.gain_dn_per_e if self.gain_dn_per_e is not None else self.max_dn / self.full_well_e

    def illumination(self, t: float) -> float:
        """Relative scene illumination ``e(t) = 1 + a sin(2 pi t / T)`` at time ``t`` (s) of the run."""
        return 1.0 + self.illumination_amplitude * math.sin(2.0 * math.pi * t / self.illumination_period_s)

    def electrons(self, gray: ArrayLike, t: float = 0.0) -> Array:
        """Mean electrons ``mu = e(t) exposure full_well I / 255`` of rendered grey levels ``I`` (any shape)."""
        scale = self.illumination(t) * self.exposure * self.full_well_e / 255.0
        return np.asarray(gray, dtype=float) * scale

    def blur(self, gray: NDArray[np.float32]) -> NDArray[np.float32]:
        """The defocus blur: a Gaussian of ``defocus_sigma_px`` (px), kernel to 3 sigma, edges replicated."""
        if self.defocus_sigma_px <= 0:
            return gray
        k = 2 * int(math.ceil(3.0 * self.defocus_sigma_px)) + 1
        return cv2.GaussianBlur(gray, (k, k), self.defocus_sigma_px, borderType=cv2.BORDER_REPLICATE)

    def expose(self, gray: ArrayLike, t: float, rng: np.random.Generator) -> NDArray[np.uint8]:
        """The delivered 8-bit image of the rendered grey levels ``gray`` (H, W) (0-255) at time ``t`` (s).

        .. math:: DN = \\mathrm{clip}\\big(\\mathrm{round}(g\\,\\min(n_p + n_r, x_{sat})), 0, 2^b - 1\\big),
            \\quad n_p \\sim \\mathcal{P}(\\mu), \\; n_r \\sim \\mathcal{N}(0, \\sigma_r^2)

        with ``mu`` of :meth:`electrons` after :meth:`blur`; returned as ``round(255 DN / (2^b - 1))``.
        """
        g = np.asarray(gray, dtype=np.float32)
        if g.ndim != 2:
            raise InvalidInputError(f"sensor input must be a grey image (H, W), got shape {g.shape}")
        mu = self.blur(g) * np.float32(self.illumination(t) * self.exposure * self.full_well_e / 255.0)
        # photon + read noise in one normal draw of variance mu + sigma_r^2 where mu >= POISSON_EXACT_BELOW_E
        # (Poisson's skewness 1 / sqrt(mu) < 0.19 there), exact Poisson draws below: the same mean and
        # variance at a third of the cost of Poisson draws over the frame (float32: electrons to ~1e-7)
        z = rng.standard_normal(mu.shape, dtype=np.float32)
        n = mu + np.sqrt(mu + np.float32(self.read_noise_e**2)) * z
        low = mu < POISSON_EXACT_BELOW_E
        if np.any(low):
            n[low] = rng.poisson(mu[low]) + self.read_noise_e * rng.standard_normal(int(low.sum()))
        return self._deliver(n)

    def expose_mean(self, gray: ArrayLike, t: float) -> NDArray[np.uint8]:
        """The delivered 8-bit image without the photon and read noise: :meth:`expose` with ``n = mu``.

        The detector's systematic offsets in this camera's images (e.g. a disk's centroid against its centre's
        pinhole image) without its random ones.
        """
        g = np.asarray(gray, dtype=np.float32)
        if g.ndim != 2:
            raise InvalidInputError(f"sensor input must be a grey image (H, W), got shape {g.shape}")
        return self._deliver(self.blur(g) * np.float32(self.illumination(t) * self.exposure * self.full_well_e / 255.0))

    def _deliver(self, n: NDArray[np.float32]) -> NDArray[np.uint8]:
        """Electrons ``n`` (H, W), overwritten, to the delivered image: saturation, gain, rounding, 8 bits."""
        np.minimum(n, np.float32(self.full_well_e), out=n)
        n *= np.float32(self.gain)
        dn = np.clip(np.rint(n, out=n), 0, self.max_dn, out=n)
        if self.max_dn != 255:
            dn = np.rint(dn * np.float32(255.0 / self.max_dn))
        return dn.astype(np.uint8)

    def mean_dn(self, gray: ArrayLike, t: float = 0.0) -> Array:
        """Expected pixel value (DN, before quantization and clipping) of rendered grey levels ``gray``."""
        return self.gain * self.electrons(gray, t)

    def noise_variance_dn(self, gray: ArrayLike, t: float = 0.0) -> Array:
        """Predicted temporal variance (DN^2) of a pixel of rendered grey ``gray``, away from saturation.

        .. math:: \\sigma_{DN}^2 = g^2 (\\mu + \\sigma_r^2) + \\frac{1}{12}

        (photon noise, read noise, uniform rounding to integer DN).
        """
        return self.gain**2 * (self.electrons(gray, t) + self.read_noise_e**2) + 1.0 / 12.0


__all__ = ["POISSON_EXACT_BELOW_E", "SensorModel"]
