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
from statistics import NormalDist
from typing import Sequence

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


def colour_maps(means: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """(n, 3, 4) float32 affine colour maps ``T`` (``x' = T[:, :3] x + T[:, 3]`` per pixel) of
    :func:`adjust_colour` for n images with per-channel means ``means`` (n, 3) and ``factors``
    (n, 4): brightness, contrast, saturation, hue_deg. The four steps are linear in the pixel but
    for the contrast's mean, so they are one (3, 3) matrix and one offset:
    ``x' = c b x A + (1 - c) m 1^T A`` with ``m`` the mean luma of ``b x`` and
    ``A = (s I + (1 - s) L 1^T) H^T`` (L the luma weights, H the hue rotation)."""
    luma = _LUMA.astype(np.float64)
    out = np.empty((len(factors), 3, 4), dtype=np.float32)
    for k, ((b, c, s, h), mean) in enumerate(zip(np.asarray(factors, np.float64), np.asarray(means, np.float64))):
        A = s * np.eye(3) + (1.0 - s) * np.outer(luma, np.ones(3))
        if h != 0.0:
            A = A @ _hue_matrix64(h).T
        offset = np.zeros(3)
        if c != 1.0:
            offset = (1.0 - c) * (b * float(np.dot(luma, mean))) * A.sum(axis=0)
        out[k, :, :3] = (c * b * A).T
        out[k, :, 3] = offset
    return out


def _adjust_colours(x: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """(n, H, W, 3) float32 images ``x`` changed by :func:`colour_maps` of their own means and
    ``factors`` (n, 4), clipped to [0, 1] (new array)."""
    n = len(x)
    T = colour_maps(np.array([cv2.mean(im)[:3] for im in x]), factors)     # cv2: float64 means, fast
    flat = np.matmul(x.reshape(n, -1, 3), T[:, :, :3].transpose(0, 2, 1))
    flat += T[:, None, :, 3]
    return _clip01(flat.reshape(x.shape))


def adjust_colour(rgb: np.ndarray, brightness: float = 1.0, contrast: float = 1.0, saturation: float = 1.0,
                  hue_deg: float = 0.0) -> np.ndarray:
    """Deterministic colour change of (H, W, 3) RGB in [0, 1], clipped to [0, 1]: multiply by
    ``brightness``; blend with the image's mean luma by ``contrast``; blend each pixel with its
    luma by ``saturation``; rotate hue by ``hue_deg`` (:func:`hue_matrix`). All 1/0 = identity
    (:func:`colour_maps`)."""
    x = np.ascontiguousarray(rgb, dtype=np.float32)
    return _adjust_colours(x[None], np.array([[brightness, contrast, saturation, hue_deg]]))[0]


def _clip01(x: np.ndarray) -> np.ndarray:
    """``x`` clipped to [0, 1] in place (np.clip's dispatch costs more than the work on a crop)."""
    np.maximum(x, 0.0, out=x)
    np.minimum(x, 1.0, out=x)
    return x


def colour_jitter(rgb: np.ndarray, rng: np.random.Generator, brightness: float = 0.3, contrast: float = 0.3,
                  saturation: float = 0.3, hue_deg: float = 8.0) -> np.ndarray:
    """:func:`adjust_colour` with factors drawn uniformly in [1 - b, 1 + b] (hue in +- hue_deg)."""
    return adjust_colour(rgb, *_draw_colour(rng, brightness, contrast, saturation, hue_deg))


def _draw_colour(rng: np.random.Generator, brightness: float, contrast: float, saturation: float,
                 hue_deg: float) -> tuple[float, float, float, float]:
    spread = np.array([brightness, contrast, saturation, hue_deg], dtype=np.float64)
    lo, hi = np.array([1, 1, 1, 0]) - spread, np.array([1, 1, 1, 0]) + spread
    return tuple(float(v) for v in rng.uniform(lo, hi))


def gaussian_blur(rgb: np.ndarray, rng: np.random.Generator, max_sigma_px: float = 1.0) -> np.ndarray:
    """Gaussian blur with sigma drawn uniformly in [0.2, max_sigma_px] px (kernel 2 ceil(3 sigma) + 1)."""
    return _blur(np.asarray(rgb, dtype=np.float32), _draw_blur(rng, max_sigma_px))


def _draw_blur(rng: np.random.Generator, max_sigma_px: float) -> float:
    return float(rng.uniform(min(0.2, max_sigma_px), max_sigma_px))


def _blur(rgb: np.ndarray, sigma: float) -> np.ndarray:
    k = 2 * int(np.ceil(3 * sigma)) + 1
    return cv2.GaussianBlur(rgb, (k, k), sigma, borderType=cv2.BORDER_REFLECT)


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...], bank: np.ndarray | None = None) -> np.ndarray:
    """Standard normal float32 values of ``shape``: drawn from ``rng``, or, with ``bank`` (a 1-D
    float32 array of standard normal values, :func:`normal_bank`), the run of ``bank`` at an
    offset drawn from ``rng`` (a copy): one draw instead of one per value, which on a crop is
    most of an augmentation's cost. A run is i.i.d. normal; runs of different samples overlap
    with probability about run length / bank length."""
    return _normals([_draw_normal(rng, shape, bank)], shape, bank)[0]


def _draw_normal(rng: np.random.Generator, shape: tuple[int, ...], bank: np.ndarray | None) -> int | np.ndarray:
    """What :func:`standard_normal` draws: a bank offset, or the values themselves (no bank, or a
    run longer than it)."""
    n = int(np.prod(shape))
    if bank is None or n > len(bank):
        return rng.standard_normal(size=shape, dtype=np.float32)
    return int(rng.integers(0, len(bank) - n + 1))


def _normals(sources: list, shape: tuple[int, ...], bank: np.ndarray | None) -> np.ndarray:
    """(len(sources), *shape) float32 normal values of :func:`_draw_normal`'s draws: bank runs
    are gathered at once."""
    n = int(np.prod(shape))
    if all(isinstance(v, int) for v in sources):
        return bank[np.add.outer(np.asarray(sources, dtype=np.int64), np.arange(n))].reshape(len(sources), *shape)
    return np.stack([bank[v:v + n].reshape(shape) if isinstance(v, int) else v for v in sources])


def normal_bank(size: int = 1 << 20, seed: int = 0) -> np.ndarray:
    """(size,) float32 standard normal values of ``seed``: the bank of :func:`standard_normal`."""
    return np.random.default_rng([seed, 0x6E6F697365]).standard_normal(size, dtype=np.float32)


def pixel_noise(rgb: np.ndarray, rng: np.random.Generator, max_sigma: float = 0.03,
                bank: np.ndarray | None = None) -> np.ndarray:
    """Additive Gaussian noise, sigma drawn uniformly in [0, max_sigma] (RGB units), clipped to [0, 1]
    (normal values from ``rng`` or ``bank``: :func:`standard_normal`)."""
    x = np.asarray(rgb, dtype=np.float32)
    sigma, normal = _draw_noise(rng, x.shape, max_sigma, bank)
    return _noisy_rgb(x[None], np.array([sigma], np.float32), _normals([normal], x.shape, bank))[0]


def _draw_noise(rng: np.random.Generator, shape: tuple[int, ...], max_sigma: float,
                bank: np.ndarray | None) -> tuple[float, int | np.ndarray]:
    sigma = float(np.float32(rng.uniform(0.0, max_sigma)))
    return sigma, _draw_normal(rng, shape, bank)


def _noisy_rgb(x: np.ndarray, sigma: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(n, ...) float32 ``x + sigma * normal`` clipped to [0, 1]; ``sigma`` (n,)."""
    noise = normal * sigma.reshape((-1,) + (1,) * (normal.ndim - 1))
    noise += x
    return _clip01(noise)


# --- depth ----------------------------------------------------------------------------------------

def depth_edges(depth_mm: np.ndarray, jump_mm: float) -> np.ndarray:
    """(..., H, W) bool: pixels with depth whose 4-neighbour differs by more than ``jump_mm`` (or has
    none, i.e. depth 0); beyond each image's border its edge pixels repeat."""
    d = np.asarray(depth_mm, dtype=np.float32)
    H, W = d.shape[-2:]
    stack = d.reshape(-1, H, W)
    # The largest and smallest of the 3 x 3 cross (the pixel and its 4 neighbours): the pixel
    # itself adds nothing to "a neighbour differs by more than jump_mm" (jump_mm >= 0), and a
    # neighbour <= 0 is the smallest of the cross when the pixel has depth. A stack of images is
    # one tall image with each one's first and last rows repeated above and below it, so that no
    # image sees its neighbour's rows.
    tall = np.concatenate([stack[:, :1], stack, stack[:, -1:]], axis=1).reshape(-1, W)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    hi = cv2.dilate(tall, cross, borderType=cv2.BORDER_REPLICATE).reshape(-1, H + 2, W)[:, 1:-1]
    lo = cv2.erode(tall, cross, borderType=cv2.BORDER_REPLICATE).reshape(-1, H + 2, W)[:, 1:-1]
    edges = (stack > 0) & ((hi - stack > jump_mm) | (stack - lo > jump_mm) | (lo <= 0))
    return edges.reshape(d.shape)


def depth_noise(depth_mm: np.ndarray, rng: np.random.Generator, sigma_mm: float = 1.5,
                edge_dropout: float = 0.3, edge_jump_mm: float = 20.0, bank: np.ndarray | None = None) -> np.ndarray:
    """Sensor-like depth: Gaussian noise of sigma drawn in [0, sigma_mm] mm on pixels with depth,
    and pixels at depth discontinuities (:func:`depth_edges`) dropped to 0 with probability
    ``edge_dropout``. Pixels without depth stay 0; results are clamped to >= 0. Normal values
    from ``rng`` or ``bank`` (:func:`standard_normal`)."""
    d = np.asarray(depth_mm, dtype=np.float32)
    sigma, normal, coin = _draw_depth_noise(rng, d.shape, sigma_mm, bank)
    return _noisy_depth(d[None], np.array([sigma], np.float32), _normals([normal], d.shape, bank),
                        _normals([coin], d.shape, bank) < _normal_quantile(edge_dropout), edge_jump_mm)[0]


def _draw_depth_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma_mm: float,
                      bank: np.ndarray | None) -> tuple[float, int | np.ndarray, int | np.ndarray]:
    """Sigma, the noise's normal values and the edge-dropout coins' (:func:`_draw_normal`: a pixel
    drops where its coin's normal value is below the dropout's quantile, probability p)."""
    sigma = float(np.float32(rng.uniform(0.0, sigma_mm)))
    return sigma, _draw_normal(rng, shape, bank), _draw_normal(rng, shape, bank)


def _normal_quantile(p: float) -> float:
    """The standard normal's p-quantile (-inf for p <= 0, inf for p >= 1)."""
    if p <= 0:
        return -math.inf
    if p >= 1:
        return math.inf
    return NormalDist().inv_cdf(float(p))


def _noisy_depth(d: np.ndarray, sigma: np.ndarray, normal: np.ndarray, drop_coin: np.ndarray,
                 edge_jump_mm: float) -> np.ndarray:
    """(n, H, W) float32: ``d`` + ``sigma`` (n,) x ``normal`` where d > 0, clamped to >= 0, 0 where
    d is 0 and at depth edges where ``drop_coin`` (n, H, W) bool is set."""
    noise = normal * sigma[:, None, None]
    drop = depth_edges(d, float(edge_jump_mm)) & drop_coin
    noise += d
    out = np.where(d > 0, np.maximum(noise, 0.0), 0.0).astype(np.float32)
    out[drop] = 0.0
    return out


def depth_holes(depth_mm: np.ndarray, rng: np.random.Generator, max_holes: int = 3,
                max_radius_frac: float = 0.12) -> np.ndarray:
    """Set 1..max_holes random elliptical blobs to 0 (missing depth); radii up to ``max_radius_frac``
    of the image's larger side. Other pixels are unchanged."""
    d = np.array(depth_mm, dtype=np.float32)
    _punch_holes(d, _draw_holes(rng, d.shape, max_holes, max_radius_frac))
    return d


def _draw_holes(rng: np.random.Generator, shape: tuple[int, int], max_holes: int,
                max_radius_frac: float) -> tuple[tuple[int, int, int, int, float], ...]:
    """(centre x, centre y, semi-axis x, semi-axis y px, angle deg) of each hole."""
    H, W = shape
    r_max = max(1.0, max_radius_frac * max(H, W))
    holes = []
    for _ in range(int(rng.integers(1, max_holes + 1))):
        cx, cy = float(rng.uniform(0, W)), float(rng.uniform(0, H))
        ax = (max(1, int(rng.uniform(1, r_max))), max(1, int(rng.uniform(1, r_max))))
        holes.append((int(cx), int(cy), ax[0], ax[1], float(rng.uniform(0, 180))))
    return tuple(holes)


def _punch_holes(d: np.ndarray, holes: tuple[tuple[int, int, int, int, float], ...]) -> None:
    """Set the ellipses ``holes`` of (H, W) float32 ``d`` to 0, in place."""
    hole = np.zeros(d.shape, dtype=np.uint8)
    for cx, cy, ax, ay, angle in holes:
        cv2.ellipse(hole, (cx, cy), (ax, ay), angle, 0, 360, 1, -1)
    d[hole > 0] = 0.0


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
        """Build from a dict of field values; unknown keys, out-of-range probabilities or negative
        strengths raise :class:`DltposeError` naming the key."""
        names = {f.name for f in fields(AugmentConfig)}
        bad = sorted(set(d) - names)
        if bad:
            raise DltposeError(f"augmentation config: unknown key(s) {', '.join(map(repr, bad))} "
                               f"(known: {', '.join(sorted(names))})")
        cfg = AugmentConfig(**d)
        for k, v in asdict(cfg).items():
            if k.startswith("p_") and not 0.0 <= float(v) <= 1.0:
                raise DltposeError(f"augmentation config: {k!r} must be a probability in [0, 1], got {v!r}")
            if not float(v) >= 0.0:
                raise DltposeError(f"augmentation config: {k!r} must be >= 0, got {v!r}")
        return cfg

    @staticmethod
    def parse_settings(items: str | Sequence[str]) -> dict[str, float]:
        """``["hue_deg=4", "p_colour=0.5"]`` or ``"hue_deg=4, p_colour=0.5"`` (comma- or
        space-separated) -> ``{"hue_deg": 4.0, "p_colour": 0.5}``, checked by :meth:`from_dict`; a
        malformed item, an unknown key or a value that is no number raises :class:`DltposeError`
        naming it."""
        if isinstance(items, str):
            items = items.replace(",", " ").split()
        out: dict[str, float] = {}
        for item in items:
            key, sep, raw = str(item).partition("=")
            key = key.strip()
            if not sep or not key:
                raise DltposeError(f"augmentation setting {item!r}: expected KEY=VALUE, e.g. hue_deg=4")
            try:
                out[key] = float(raw)
            except ValueError:
                raise DltposeError(f"augmentation setting {item!r}: {raw.strip()!r} is not a number") from None
        AugmentConfig.from_dict(out)
        return out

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

    def draw(self, rng: np.random.Generator, shape: tuple[int, int], mask_any: bool = True) -> "CropDraw":
        """What :meth:`apply` does to one (H, W) = ``shape`` crop, drawn from ``rng`` in a fixed
        order (each op's coin, then each applied op's values, as :meth:`__call__` draws them);
        ``mask_any``: whether the crop's input mask has a pixel (an empty one is not morphed)."""
        c = self.config
        coins = rng.random(6)
        H, W = shape
        d = {}
        if coins[0] < c.p_mask and mask_any:
            d["morph_px"] = int(rng.integers(-int(c.mask_max_px), int(c.mask_max_px) + 1))
        if coins[1] < c.p_colour:
            d["colour"] = _draw_colour(rng, c.brightness, c.contrast, c.saturation, c.hue_deg)
        if coins[2] < c.p_blur:
            d["blur_sigma_px"] = _draw_blur(rng, c.blur_max_sigma_px)
        if coins[3] < c.p_noise:
            d["noise"] = _draw_noise(rng, (H, W, 3), c.noise_max_sigma, self.bank)
        if coins[4] < c.p_depth_noise:
            d["depth_noise"] = _draw_depth_noise(rng, (H, W), c.depth_sigma_mm, self.bank)
        if coins[5] < c.p_depth_holes:
            d["holes"] = _draw_holes(rng, (H, W), int(c.depth_max_holes), c.depth_hole_radius_frac)
        return CropDraw(**d)

    def apply(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, draws: list["CropDraw"]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n crops augmented in place: ``rgb`` (n, H, W, 3) float32 [0, 1], ``depth_mm`` (n, H, W)
        float32 mm, input ``mask`` (n, H, W) bool (C-contiguous arrays, returned), crop k as
        ``draws[k]`` says. Each crop's result is that of the ops in the order mask, colour, blur,
        pixel noise, depth noise, depth holes; an op runs once over all the crops it applies to."""
        c = self.config
        depth = depth_mm
        for a, dtype in ((rgb, np.float32), (depth, np.float32), (mask, np.bool_)):
            if a.dtype != dtype or not a.flags.c_contiguous:
                raise ValueError(f"Augmenter.apply works in place on C-contiguous {np.dtype(dtype)} arrays, "
                                 f"got {a.dtype}")
        if len(draws) != len(rgb):
            raise ValueError(f"{len(rgb)} crops and {len(draws)} draws")
        for k, d in enumerate(draws):
            if d.morph_px is not None:
                mask[k] = morph_mask(mask[k], d.morph_px)
        sel = [k for k, d in enumerate(draws) if d.colour is not None]
        if sel:
            rgb[sel] = _adjust_colours(rgb[sel], np.array([draws[k].colour for k in sel]))
        for k, d in enumerate(draws):
            if d.blur_sigma_px is not None:
                rgb[k] = _blur(rgb[k], d.blur_sigma_px)
        sel = [k for k, d in enumerate(draws) if d.noise is not None]
        if sel:
            sigma = np.array([draws[k].noise[0] for k in sel], np.float32)
            rgb[sel] = _noisy_rgb(rgb[sel], sigma, _normals([draws[k].noise[1] for k in sel], rgb.shape[1:], self.bank))
        sel = [k for k, d in enumerate(draws) if d.depth_noise is not None]
        if sel:
            sigma = np.array([draws[k].depth_noise[0] for k in sel], np.float32)
            normal = _normals([draws[k].depth_noise[1] for k in sel], depth.shape[1:], self.bank)
            coin = _normals([draws[k].depth_noise[2] for k in sel], depth.shape[1:], self.bank)
            drop = coin < _normal_quantile(c.depth_edge_dropout)
            depth[sel] = _noisy_depth(depth[sel], sigma, normal, drop, c.depth_edge_jump_mm)
        for k, d in enumerate(draws):
            if d.holes is not None:
                _punch_holes(depth[k], d.holes)
        return rgb, depth, mask

    def __call__(self, rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Augmented copies of a crop's ``rgb`` (S, S, 3) float32 [0, 1], ``depth_mm`` (S, S) float32
        mm and input ``mask`` (S, S) bool: :meth:`apply` of :meth:`draw` for one crop."""
        m = np.array(mask, dtype=bool)
        d = self.draw(rng, m.shape, bool(m.any()))
        out = self.apply(np.array(rgb, dtype=np.float32)[None], np.array(depth_mm, dtype=np.float32)[None], m[None], [d])
        return out[0][0], out[1][0], out[2][0]


@dataclass(frozen=True)
class CropDraw:
    """One crop's augmentation as :meth:`Augmenter.draw` drew it; None: the op is not applied.
    ``morph_px``: :func:`morph_mask`'s k; ``colour``: brightness, contrast, saturation, hue_deg
    (:func:`adjust_colour`); ``blur_sigma_px``; ``noise``: sigma and the (H, W, 3) standard
    normal values (a bank offset or the values: :func:`_draw_normal`); ``depth_noise``: sigma mm
    and the (H, W) normal values of the noise and of the edge-dropout coins; ``holes``: :func:`depth_holes`' ellipses (centre x, y, semi-axes x, y px,
    angle deg)."""
    morph_px: int | None = None
    colour: tuple[float, float, float, float] | None = None
    blur_sigma_px: float | None = None
    noise: tuple[float, int | np.ndarray] | None = None
    depth_noise: tuple[float, int | np.ndarray, int | np.ndarray] | None = None
    holes: tuple[tuple[int, int, int, int, float], ...] | None = None
