"""Seeded input augmentations for synthetic-to-real transfer (numpy + OpenCV).

Every function takes an explicit ``rng: np.random.Generator`` and returns new arrays (inputs are
not modified), so the same generator state gives the same bytes. They act on the network's
INPUT side only: ``rgb`` (H, W, 3) float32 in [0, 1], ``depth_mm`` (H, W) float32 mm (0 = no
measurement), ``mask`` (H, W) bool (the object mask the network is given), and the crop box
``(x0, y0, side)`` px. Targets are never augmented: the dataset masks them with the exact GT
visible mask, not with the augmented input mask.

:class:`Augmenter` applies them with the probabilities of an :class:`AugmentConfig`, in a fixed
order (box; then mask, colour, blur, pixel noise, depth noise, depth holes on the crop), always
drawing each "apply?" coin so that the random stream does not depend on earlier outcomes.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

from dltpose.errors import DltposeError

_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


# --- colour ---------------------------------------------------------------------------------------

def hue_matrix(angle_deg: float) -> np.ndarray:
    """(3, 3) float32 rotation of RGB space by ``angle_deg`` about the grey axis (1, 1, 1)/sqrt(3):
    shifts hue, keeps grey pixels and the channel sum unchanged."""
    return _hue_matrix64(angle_deg).astype(np.float32)


def _hue_matrix64(angle_deg: float) -> np.ndarray:
    # Rodrigues' formula for the unit axis u = (1, 1, 1)/sqrt(3): c I + s [u]x + (1 - c) u u^T.
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    d, o, r = c + (1 - c) / 3, (1 - c) / 3, s / math.sqrt(3.0)
    return np.array([[d, o - r, o + r], [o + r, d, o - r], [o - r, o + r, d]])


def adjust_colour(rgb: np.ndarray, brightness: float = 1.0, contrast: float = 1.0, saturation: float = 1.0,
                  hue_deg: float = 0.0) -> np.ndarray:
    """Deterministic colour change of (H, W, 3) RGB in [0, 1], clipped to [0, 1]: multiply by
    ``brightness``; blend with the image's mean luma by ``contrast``; blend each pixel with its
    luma by ``saturation``; rotate hue by ``hue_deg`` (:func:`hue_matrix`). All 1/0 = identity.

    The four steps are linear in the pixel but for the contrast's mean, so they run as one
    (3, 3) matrix and one offset: ``x' = c b x A + (1 - c) m 1^T A`` with ``m`` the mean luma of
    ``b x`` and ``A = (s I + (1 - s) L 1^T) H^T`` (L the luma weights, H the hue rotation)."""
    x = np.asarray(rgb, dtype=np.float32)
    b, c, s = float(brightness), float(contrast), float(saturation)
    A = s * np.eye(3) + (1.0 - s) * np.outer(_LUMA.astype(np.float64), np.ones(3))
    if hue_deg != 0.0:
        A = A @ _hue_matrix64(hue_deg).T
    offset = np.zeros(3)
    if c != 1.0:
        means = cv2.mean(np.ascontiguousarray(x))[:3]              # per channel, float64
        m = b * float(np.dot(_LUMA.astype(np.float64), means))
        offset = (1.0 - c) * m * A.sum(axis=0)
    # One affine map per pixel, dst = T [r, g, b, 1]^T with T = [(c b A)^T | offset].
    T = np.concatenate([(c * b * A).T, offset[:, None]], axis=1).astype(np.float32)
    out = cv2.transform(np.ascontiguousarray(x).reshape(-1, 1, 3), T).reshape(x.shape)
    return _clip01(out)


def _clip01(x: np.ndarray) -> np.ndarray:
    """``x`` clipped to [0, 1] in place (np.clip's dispatch costs more than the work on a crop)."""
    np.maximum(x, 0.0, out=x)
    np.minimum(x, 1.0, out=x)
    return x


def colour_jitter(rgb: np.ndarray, rng: np.random.Generator, brightness: float = 0.3, contrast: float = 0.3,
                  saturation: float = 0.3, hue_deg: float = 8.0) -> np.ndarray:
    """:func:`adjust_colour` with factors drawn uniformly in [1 - b, 1 + b] (hue in +- hue_deg)."""
    spread = np.array([brightness, contrast, saturation, hue_deg], dtype=np.float64)
    b, c, s, h = (float(v) for v in rng.uniform(np.array([1, 1, 1, 0]) - spread, np.array([1, 1, 1, 0]) + spread))
    return adjust_colour(rgb, b, c, s, h)


def gaussian_blur(rgb: np.ndarray, rng: np.random.Generator, max_sigma_px: float = 1.0) -> np.ndarray:
    """Gaussian blur with sigma drawn uniformly in [0.2, max_sigma_px] px (kernel 2 ceil(3 sigma) + 1)."""
    sigma = float(rng.uniform(min(0.2, max_sigma_px), max_sigma_px))
    k = 2 * int(np.ceil(3 * sigma)) + 1
    return cv2.GaussianBlur(np.asarray(rgb, dtype=np.float32), (k, k), sigma, borderType=cv2.BORDER_REFLECT)


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...], bank: np.ndarray | None = None) -> np.ndarray:
    """Standard normal float32 values of ``shape``: drawn from ``rng``, or, with ``bank`` (a 1-D
    float32 array of standard normal values, :func:`normal_bank`), the run of ``bank`` at an
    offset drawn from ``rng`` (a copy): one draw instead of one per value, which on a crop is
    most of an augmentation's cost. A run is i.i.d. normal; runs of different samples overlap
    with probability about run length / bank length."""
    n = int(np.prod(shape))
    if bank is None or n > len(bank):
        return rng.standard_normal(size=shape, dtype=np.float32)
    start = int(rng.integers(0, len(bank) - n + 1))
    return bank[start:start + n].reshape(shape).copy()


def normal_bank(size: int = 1 << 20, seed: int = 0) -> np.ndarray:
    """(size,) float32 standard normal values of ``seed``: the bank of :func:`standard_normal`."""
    return np.random.default_rng([seed, 0x6E6F697365]).standard_normal(size, dtype=np.float32)


def pixel_noise(rgb: np.ndarray, rng: np.random.Generator, max_sigma: float = 0.03,
                bank: np.ndarray | None = None) -> np.ndarray:
    """Additive Gaussian noise, sigma drawn uniformly in [0, max_sigma] (RGB units), clipped to [0, 1]
    (normal values from ``rng`` or ``bank``: :func:`standard_normal`)."""
    x = np.asarray(rgb, dtype=np.float32)
    sigma = np.float32(rng.uniform(0.0, max_sigma))
    noise = standard_normal(rng, x.shape, bank)
    noise *= sigma
    noise += x
    return _clip01(noise)


# --- depth ----------------------------------------------------------------------------------------

def depth_edges(depth_mm: np.ndarray, jump_mm: float) -> np.ndarray:
    """(H, W) bool: pixels with depth whose 4-neighbour differs by more than ``jump_mm`` (or has
    none, i.e. depth 0); beyond the border the edge pixels repeat."""
    d = np.asarray(depth_mm, dtype=np.float32)
    # The largest and smallest of the 3 x 3 cross (the pixel and its 4 neighbours): the pixel
    # itself adds nothing to "a neighbour differs by more than jump_mm" (jump_mm >= 0), and a
    # neighbour <= 0 is the smallest of the cross when the pixel has depth.
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    hi = cv2.dilate(d, cross, borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(d, cross, borderType=cv2.BORDER_REPLICATE)
    return (d > 0) & ((hi - d > jump_mm) | (d - lo > jump_mm) | (lo <= 0))


def depth_noise(depth_mm: np.ndarray, rng: np.random.Generator, sigma_mm: float = 1.5,
                edge_dropout: float = 0.3, edge_jump_mm: float = 20.0, bank: np.ndarray | None = None) -> np.ndarray:
    """Sensor-like depth: Gaussian noise of sigma drawn in [0, sigma_mm] mm on pixels with depth,
    and pixels at depth discontinuities (:func:`depth_edges`) dropped to 0 with probability
    ``edge_dropout``. Pixels without depth stay 0; results are clamped to >= 0. Normal values
    from ``rng`` or ``bank`` (:func:`standard_normal`)."""
    d = np.asarray(depth_mm, dtype=np.float32)
    valid = d > 0
    sigma = np.float32(rng.uniform(0.0, sigma_mm))
    noise = standard_normal(rng, d.shape, bank)
    noise *= sigma
    drop = depth_edges(d, float(edge_jump_mm)) & (rng.random(d.shape, dtype=np.float32) < edge_dropout)
    noise += d
    out = np.where(valid, np.maximum(noise, 0.0), 0.0).astype(np.float32)
    out[drop] = 0.0
    return out


def depth_holes(depth_mm: np.ndarray, rng: np.random.Generator, max_holes: int = 3,
                max_radius_frac: float = 0.12) -> np.ndarray:
    """Set 1..max_holes random elliptical blobs to 0 (missing depth); radii up to ``max_radius_frac``
    of the image's larger side. Other pixels are unchanged."""
    d = np.array(depth_mm, dtype=np.float32)
    H, W = d.shape
    hole = np.zeros((H, W), dtype=np.uint8)
    r_max = max(1.0, max_radius_frac * max(H, W))
    for _ in range(int(rng.integers(1, max_holes + 1))):
        cx, cy = float(rng.uniform(0, W)), float(rng.uniform(0, H))
        ax = (max(1, int(rng.uniform(1, r_max))), max(1, int(rng.uniform(1, r_max))))
        cv2.ellipse(hole, (int(cx), int(cy)), ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    d[hole > 0] = 0.0
    return d


# --- mask and box ---------------------------------------------------------------------------------

def morph_mask(mask: np.ndarray, k: int) -> np.ndarray:
    """Dilate (k > 0) or erode (k < 0) an (H, W) bool mask by |k| px with a (2|k|+1)^2 square;
    k = 0 returns a copy. Erosion that would empty the mask returns the mask unchanged."""
    m = np.asarray(mask, dtype=bool)
    if k == 0:
        return m.copy()
    kernel = np.ones((2 * abs(k) + 1,) * 2, dtype=np.uint8)
    op = cv2.dilate if k > 0 else cv2.erode
    out = op(m.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return out if out.any() else m.copy()


def random_morph(mask: np.ndarray, rng: np.random.Generator, max_px: int = 2) -> np.ndarray:
    """:func:`morph_mask` by k drawn uniformly from -max_px..max_px (detector-like mask errors)."""
    return morph_mask(mask, int(rng.integers(-max_px, max_px + 1)))


def jitter_box(box: tuple[float, float, float], rng: np.random.Generator, shift: float = 0.05,
               scale: float = 0.1) -> tuple[float, float, float]:
    """A detector-like box error: the centre moves by up to ``shift`` x side on each axis, the side
    is multiplied by a factor in [1 - scale, 1 + scale] (uniform)."""
    x0, y0, side = (float(v) for v in box)
    cx, cy = x0 + 0.5 * side, y0 + 0.5 * side
    dx, dy, f = rng.uniform((-shift, -shift, 1 - scale), (shift, shift, 1 + scale))
    cx += float(dx) * side
    cy += float(dy) * side
    side *= float(f)
    return cx - 0.5 * side, cy - 0.5 * side, side


# --- configuration --------------------------------------------------------------------------------

@dataclass(frozen=True)
class AugmentConfig:
    """Probabilities (``p_*``) and strengths of each augmentation; defaults aim at synthetic -> real.

    Pixel quantities are crop pixels (augmentations run on the S x S crop), except the box
    jitter, which is relative to the box side."""
    p_box: float = 0.8
    box_shift: float = 0.05
    box_scale: float = 0.1
    p_mask: float = 0.5
    mask_max_px: int = 3
    p_colour: float = 0.8
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue_deg: float = 8.0
    p_blur: float = 0.3
    blur_max_sigma_px: float = 1.2
    p_noise: float = 0.5
    noise_max_sigma: float = 0.03
    p_depth_noise: float = 0.8
    depth_sigma_mm: float = 1.5
    depth_edge_dropout: float = 0.3
    depth_edge_jump_mm: float = 20.0
    p_depth_holes: float = 0.3
    depth_max_holes: int = 3
    depth_hole_radius_frac: float = 0.12

    @staticmethod
    def from_dict(d: dict) -> "AugmentConfig":
        """Build from a dict of field values; unknown keys or out-of-range probabilities raise
        :class:`DltposeError` naming the key."""
        names = {f.name for f in fields(AugmentConfig)}
        bad = sorted(set(d) - names)
        if bad:
            raise DltposeError(f"augmentation config: unknown key(s) {', '.join(map(repr, bad))} "
                               f"(known: {', '.join(sorted(names))})")
        cfg = AugmentConfig(**d)
        for k, v in asdict(cfg).items():
            if k.startswith("p_") and not 0.0 <= float(v) <= 1.0:
                raise DltposeError(f"augmentation config: {k!r} must be a probability in [0, 1], got {v!r}")
        return cfg

    @staticmethod
    def off() -> "AugmentConfig":
        """Every probability 0: an Augmenter that changes nothing (but still draws its coins)."""
        return AugmentConfig(**{f.name: 0.0 for f in fields(AugmentConfig) if f.name.startswith("p_")})


class Augmenter:
    """Applies an :class:`AugmentConfig` (or a dict of its fields) with a caller-given generator;
    its pixel and depth noise read their normal values from one fixed bank
    (:func:`normal_bank`, 4 MiB) at offsets the generator draws."""

    def __init__(self, config: AugmentConfig | dict | None = None):
        if config is None:
            config = AugmentConfig()
        elif isinstance(config, dict):
            config = AugmentConfig.from_dict(config)
        self.config = config
        self.bank = normal_bank()

    def box(self, box: tuple[float, float, float], rng: np.random.Generator) -> tuple[float, float, float]:
        """The crop box ``(x0, y0, side)`` px, jittered with probability p_box."""
        c = self.config
        return jitter_box(box, rng, c.box_shift, c.box_scale) if rng.random() < c.p_box else box

    def __call__(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Augmented copies of a crop's ``rgb`` (S, S, 3) float32 [0, 1], ``depth_mm`` (S, S) float32
        mm and input ``mask`` (S, S) bool."""
        c = self.config
        coins = rng.random(6)
        rgb = np.array(rgb, dtype=np.float32)
        depth = np.array(depth_mm, dtype=np.float32)
        mask = np.array(mask, dtype=bool)
        if coins[0] < c.p_mask and mask.any():
            mask = random_morph(mask, rng, int(c.mask_max_px))
        if coins[1] < c.p_colour:
            rgb = colour_jitter(rgb, rng, c.brightness, c.contrast, c.saturation, c.hue_deg)
        if coins[2] < c.p_blur:
            rgb = gaussian_blur(rgb, rng, c.blur_max_sigma_px)
        if coins[3] < c.p_noise:
            rgb = pixel_noise(rgb, rng, c.noise_max_sigma, self.bank)
        if coins[4] < c.p_depth_noise:
            depth = depth_noise(depth, rng, c.depth_sigma_mm, c.depth_edge_dropout, c.depth_edge_jump_mm, self.bank)
        if coins[5] < c.p_depth_holes:
            depth = depth_holes(depth, rng, int(c.depth_max_holes), c.depth_hole_radius_frac)
        return rgb, depth, mask
