"""Time-of-flight sensor model for the simulated blaze: range noise, flying pixels, multipath,
dropouts, and the amplitude-derived intensity and confidence images. Seeded and switchable."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class ToFNoiseParams:
    """Model constants. Lengths in metres.

    sigma0 + sigma_per_m * z is the range noise (1 sigma) of a well-lit pixel; it grows as
    1/sqrt(amplitude) for weak returns (capped at ``max_sigma_gain`` times). Pixels next to a
    depth step larger than ``edge_jump`` become flying pixels with probability ``flying_prob``
    (depth mixed between foreground and background). ``multipath_gain`` times the local concavity
    (how much farther a pixel is than its ``multipath_window`` neighbourhood) is added as a
    positive bias, capped at ``multipath_max``. Pixels seen at incidence cosine below
    ``grazing_cos`` drop out with a probability rising to 1 at 90 degrees.
    """

    sigma0: float = 0.001
    sigma_per_m: float = 0.0015
    max_sigma_gain: float = 4.0
    reference_amplitude: float = 0.5 / 9.0      # albedo 0.5 at 3 m, seen head-on
    edge_jump: float = 0.03
    flying_prob: float = 0.6
    multipath_gain: float = 0.04
    multipath_max: float = 0.005
    multipath_window: int = 15
    grazing_cos: float = 0.17                    # ~80 degrees
    intensity_gain: float = 12000.0              # grey levels per unit amplitude (at 1 ms exposure)
    confidence_gain: float = 40000.0             # confidence levels per unit amplitude
    shot_noise: float = 0.02                     # relative amplitude noise


@dataclass
class ToFImage:
    """Sensor output: depth H x W float32 metres (0 = no measurement), intensity and confidence
    H x W uint16."""

    depth: np.ndarray
    intensity: np.ndarray
    confidence: np.ndarray


def amplitude(depth: np.ndarray, cos_inc: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """Relative return amplitude: albedo * cos(incidence) / z^2 (z in metres), 0 where no hit."""
    z2 = np.maximum(depth, 0.05) ** 2
    a = albedo * np.clip(cos_inc, 0, 1) / z2
    return np.where(depth > 0, a, 0).astype(np.float32)


def range_sigma(depth: np.ndarray, amp: np.ndarray | None = None, p: ToFNoiseParams = ToFNoiseParams()) -> np.ndarray:
    """1-sigma range noise in metres for each pixel."""
    s = p.sigma0 + p.sigma_per_m * depth
    if amp is not None:
        gain = np.sqrt(p.reference_amplitude / np.maximum(amp, 1e-9))
        s = s * np.clip(gain, 1.0, p.max_sigma_gain)
    return s.astype(np.float32)


def concavity(depth: np.ndarray, window: int) -> np.ndarray:
    """How much farther each valid pixel is than the mean of its valid neighbourhood (metres, >= 0)."""
    valid = (depth > 0).astype(np.float32)
    k = (window, window)
    s = cv2.boxFilter(depth * valid, -1, k, normalize=False, borderType=cv2.BORDER_REPLICATE)
    c = cv2.boxFilter(valid, -1, k, normalize=False, borderType=cv2.BORDER_REPLICATE)
    mean = s / np.maximum(c, 1)
    return np.where(depth > 0, np.maximum(depth - mean, 0), 0).astype(np.float32)


def depth_edges(depth: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixels next to a depth step larger than ``jump`` and the depth across the largest step."""
    h, w = depth.shape
    pad = np.pad(depth, 1, mode="edge")
    best_jump = np.zeros_like(depth)
    other = np.zeros_like(depth)
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        j = np.where((nb > 0) & (depth > 0), np.abs(nb - depth), 0)
        take = j > best_jump
        best_jump = np.where(take, j, best_jump)
        other = np.where(take, nb, other)
    edge = best_jump > jump
    return edge, other


class ToFNoise:
    """Applies the ToF sensor model to an exact rendering. ``enabled=False`` gives the exact depth
    and noise-free intensity/confidence (for tests). Each call draws fresh noise from a generator
    seeded once with ``seed``."""

    def __init__(self, params: ToFNoiseParams | None = None, *, seed: int = 0, enabled: bool = True):
        self.p = params or ToFNoiseParams()
        self.enabled = enabled
        self.rng = np.random.default_rng(seed)

    def apply(self, depth: np.ndarray, cos_inc: np.ndarray, albedo: np.ndarray, *,
              exposure_us: float = 1000.0, long_range: bool = False) -> ToFImage:
        """depth (m, 0 = no hit), cos_inc, albedo: H x W float32 from the renderer. LongRange mode
        trades precision for reach: 1.5 times the range noise, half the amplitude per exposure."""
        p = self.p
        depth = depth.astype(np.float32)
        hit = depth > 0
        amp = amplitude(depth, cos_inc, albedo) * np.float32(exposure_us / 1000.0) * (0.5 if long_range else 1.0)
        if not self.enabled:
            inten = np.clip(amp * p.intensity_gain, 0, 65535).astype(np.uint16)
            conf = np.clip(amp * p.confidence_gain, 0, 65535).astype(np.uint16)
            return ToFImage(depth.copy(), inten, conf)
        rng = self.rng
        h, w = depth.shape
        out = depth.copy()
        # multipath: concave regions (farther than their surroundings) read long
        out += np.minimum(p.multipath_gain * concavity(depth, p.multipath_window), p.multipath_max)
        # flying pixels: mixed returns of foreground and background at depth steps
        edge, other = depth_edges(depth, p.edge_jump)
        fly = edge & (rng.random((h, w), dtype=np.float32) < p.flying_prob)
        wmix = rng.random((h, w), dtype=np.float32)
        out = np.where(fly, wmix * out + (1 - wmix) * other, out)
        amp_f = np.where(fly, amp * (0.3 + 0.7 * wmix), amp)
        # range noise growing with distance and with weak returns
        sigma = range_sigma(out, amp_f, p) * np.float32(1.5 if long_range else 1.0)
        out = out + rng.standard_normal((h, w), dtype=np.float32) * sigma
        # dropouts on grazing surfaces
        graze = np.clip((p.grazing_cos - cos_inc) / p.grazing_cos, 0, 1)
        drop = hit & (rng.random((h, w), dtype=np.float32) < graze)
        amp_n = amp_f * (1 + p.shot_noise * rng.standard_normal((h, w), dtype=np.float32))
        amp_n = np.maximum(amp_n, 0)
        conf = np.clip(amp_n * p.confidence_gain, 0, 65535)
        conf[drop] = 0
        out[~hit | drop] = 0
        out = np.maximum(out, 0)
        inten = np.clip(amp_n * p.intensity_gain, 0, 65535).astype(np.uint16)
        return ToFImage(out.astype(np.float32), inten, conf.astype(np.uint16))
