"""DLTPose's training losses: radial L_R, NOCS L_C and pseudo-symmetric L_P, and their weighted sum.

    from dltpose.learn.losses import LossWeights, total_loss, nocs_affines_from_rotations
    w = torch.stack([LossWeights.for_object(sym).as_tensor() for sym in is_symmetric])   # (B, 3)
    loss, parts = total_loss(net(x), batch, w, affines=affines)

Shapes: predictions and targets are (B, C, H, W) (C = N_k radial maps in decimetres, or 3 NOCS
coordinates), masks (B, 1, H, W), bool or {0, 1} float (a float mask weights pixels). Pixels
outside the mask never matter, even if their targets are NaN.

* ``radial_loss`` (L_R): masked mean absolute error over pixels and channels (decimetres).
* ``nocs_loss`` (L_C): soft-L1 per coordinate, ``5 d^2`` for ``|d| <= 0.1``, ``|d| - 0.05`` otherwise
  (continuous with a continuous slope at 0.1; it is Huber / smooth-L1 with beta = 0.1), masked
  mean over pixels and the 3 coordinates.
* ``pseudo_symmetric_loss`` (L_P): NOCS are discretised into ``n_b`` bins per axis,
  ``bin(x) = floor(n_b * clamp(x, 0, 1 - eps))``; per sample the loss is the minimum over the
  object's pseudo-symmetries (NOCS-space affines ``x' = A x + b``, identity included) of the masked
  pixel mean of ``sum_axes (bin(pred) - bin(target'))^2 / n_b^2``.
  **Normalisation**: we divide by ``n_b^2``, i.e. the loss is the squared distance between the bin
  corners in NOCS units. It is then independent of ``n_b`` and commensurate with L_C (an error of
  0.3 on one axis costs 0.09 in L_P, 0.25/3 in L_C); unnormalised it would be 100x larger for
  n_b = 10 and swamp the other terms at the paper's weights. ``normalize=False`` gives the raw
  squared bin differences.
  **Estimator**: the floor has zero gradient almost everywhere, so the term would not train as
  written. ``estimator="straight_through"`` (default) uses the floor in the forward pass and the
  identity scaled by n_b (the slope of ``n_b x``) in the backward pass, also through the clamp, so
  a prediction outside [0, 1] is still pulled towards the target's bin. ``estimator="soft"``
  replaces the floor by a sum of sigmoid steps ``sum_{k=1}^{n_b-1} sigmoid((n_b x - k) / tau)``
  (``temperature`` tau, in bins), which equals the floor at bin centres and tends to it as tau -> 0;
  it is applied to both prediction and target, so identical maps give exactly 0.
* ``total_loss``: ``lambda1 L_R + lambda2 L_C + lambda3 L_P`` with per-sample weights (B, 3), so one
  batch can mix symmetric (1, 0, 0) and asymmetric / pseudo-symmetric (0.6, 0.2, 0.2) objects. The
  terms are computed per sample (masked means over that sample's pixels) and averaged over the
  samples whose mask is not empty.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

#: NOCS are clamped to [0, 1 - CLAMP_EPS] before binning, so x = 1 lands in the last bin.
CLAMP_EPS = 1e-6
ESTIMATORS = ("straight_through", "soft")
DEFAULT_TEMPERATURE = 0.25


# --------------------------------------------------------------------------- masked means

def _check_pair(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, channels: int | None,
                name: str) -> torch.Tensor:
    """Validate shapes; return the mask as pred's dtype, shape (B, 1, H, W)."""
    if pred.ndim != 4:
        raise ValueError(f"{name}: pred must be (B, C, H, W), got {tuple(pred.shape)}")
    if channels is not None and pred.shape[1] != channels:
        raise ValueError(f"{name}: pred must have {channels} channels, got {tuple(pred.shape)}")
    if target.shape != pred.shape:
        raise ValueError(f"{name}: target {tuple(target.shape)} does not match pred {tuple(pred.shape)}")
    b, _, h, w = pred.shape
    if mask.shape not in ((b, 1, h, w), (b, h, w)):
        raise ValueError(f"{name}: mask must be ({b}, 1, {h}, {w}), got {tuple(mask.shape)}")
    return mask.reshape(b, 1, h, w).to(pred.dtype)


def _clean_target(target: torch.Tensor, mask: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
    """Target with every unmasked pixel replaced by ``fill`` (so NaN/inf there cannot leak)."""
    return torch.where(mask > 0, target.detach(), torch.full_like(target, fill))


def _per_sample_mean(values: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """values (B, C, H, W), mask (B, 1, H, W) -> (mean over masked pixels and channels (B,),
    mask weight (B,)). A sample with an empty mask gets 0 (still connected to the graph)."""
    weight = mask.sum(dim=(1, 2, 3))
    total = (values * mask).sum(dim=(1, 2, 3))
    mean = total / (weight.clamp_min(1e-12) * values.shape[1])
    return mean, weight


def _reduce(per_sample: torch.Tensor, weight: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return per_sample
    if reduction == "mean":
        valid = (weight > 0).to(per_sample.dtype)
        return (per_sample * valid).sum() / valid.sum().clamp_min(1.0)
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


def radial_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                reduction: str = "pooled") -> torch.Tensor:
    """L_R: masked mean of |pred - target| over pixels and channels (decimetres).

    pred, target: (B, N_k, H, W); mask: (B, 1, H, W). ``reduction="pooled"`` (default): one mean over
    every masked pixel of the batch -> scalar; ``"mean"``: mean of the per-sample means over samples
    with a non-empty mask; ``"none"``: the per-sample means (B,). An empty mask gives 0 (with grad).
    """
    m = _check_pair(pred, target, mask, None, "radial_loss")
    values = (pred - _clean_target(target, m)).abs()
    return _masked_reduce(values, m, reduction)


def _soft_l1(d: torch.Tensor) -> torch.Tensor:
    """5 d^2 for |d| <= 0.1, |d| - 0.05 otherwise (elementwise)."""
    return F.smooth_l1_loss(d, torch.zeros_like(d), reduction="none", beta=0.1)


def nocs_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
              reduction: str = "pooled") -> torch.Tensor:
    """L_C: soft-L1 of the NOCS error per coordinate, masked mean over pixels and the 3 coordinates.

    pred, target: (B, 3, H, W) NOCS; mask: (B, 1, H, W). ``reduction`` as in ``radial_loss``.
    """
    m = _check_pair(pred, target, mask, 3, "nocs_loss")
    values = _soft_l1(pred - _clean_target(target, m))
    return _masked_reduce(values, m, reduction)


def _masked_reduce(values: torch.Tensor, mask: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "pooled":
        weight = mask.sum()
        return (values * mask).sum() / (weight.clamp_min(1e-12) * values.shape[1])
    mean, weight = _per_sample_mean(values, mask)
    return _reduce(mean, weight, reduction)


# --------------------------------------------------------------------------- pseudo-symmetric loss

def hard_bins(x: torch.Tensor, n_bins: int) -> torch.Tensor:
    """floor(n_b * clamp(x, 0, 1 - eps)) as float; zero gradient almost everywhere."""
    return torch.floor(n_bins * x.clamp(0.0, 1.0 - CLAMP_EPS))


def straight_through_bins(x: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Forward: ``hard_bins(x)``; backward: d/dx = n_b (the identity scaled by n_b, through the clamp)."""
    scaled = n_bins * x
    return scaled + (hard_bins(x, n_bins) - scaled).detach()


def soft_bins(x: torch.Tensor, n_bins: int, temperature: float = DEFAULT_TEMPERATURE) -> torch.Tensor:
    """sum_{k=1}^{n_b-1} sigmoid((n_b x - k) / tau): a smooth floor (tau in bins), in [0, n_b - 1]."""
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    edges = torch.arange(1, n_bins, device=x.device, dtype=x.dtype)
    steps = torch.sigmoid((n_bins * x.unsqueeze(-1) - edges) / temperature)
    return steps.sum(dim=-1)


def _apply_affines(affines: torch.Tensor, nocs: torch.Tensor) -> torch.Tensor:
    """affines (B, T, 3, 4), nocs (B, 3, P) -> (B, T, 3, P): A x + b for each of the T affines."""
    return torch.einsum("btij,bjp->btip", affines[..., :3], nocs) + affines[..., 3:]


def pseudo_symmetric_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                          affines: torch.Tensor | None = None, n_bins: int = 10,
                          estimator: str = "straight_through", temperature: float = DEFAULT_TEMPERATURE,
                          normalize: bool = True, reduction: str = "mean") -> torch.Tensor:
    """L_P: binned NOCS loss, minimum over the object's pseudo-symmetries.

    pred, target: (B, 3, H, W) NOCS; mask: (B, 1, H, W); affines: (B, T, 3, 4) NOCS-space maps
    ``target' = A target + b`` (``None``: identity only; pad with identities when objects have
    different counts, see ``stack_affines``); the identity should be one of them. Per sample:
    ``min_t mean_{masked px} sum_axes (bin(pred) - bin(target'_t))^2`` (divided by n_b^2 when
    ``normalize``). ``reduction``: ``"mean"`` (over samples with a non-empty mask) or ``"none"`` (B,).
    """
    m = _check_pair(pred, target, mask, 3, "pseudo_symmetric_loss")
    if not isinstance(n_bins, int) or n_bins < 1:
        raise ValueError(f"n_bins must be a positive integer, got {n_bins!r}")
    b, _, h, w = pred.shape
    if affines is None:
        affines = torch.eye(3, 4, dtype=pred.dtype, device=pred.device).expand(b, 1, 3, 4)
    if affines.ndim != 4 or affines.shape[0] != b or affines.shape[2:] != (3, 4):
        raise ValueError(f"pseudo_symmetric_loss: affines must be ({b}, T, 3, 4), got {tuple(affines.shape)}")
    if estimator == "straight_through":
        pred_bins = straight_through_bins(pred, n_bins)
    elif estimator == "soft":
        pred_bins = soft_bins(pred, n_bins, temperature)
    else:
        raise ValueError(f"unknown estimator {estimator!r}; choose one of {', '.join(ESTIMATORS)}")
    tgt = _clean_target(target, m, fill=0.5).reshape(b, 3, h * w)
    with torch.no_grad():
        tgt_t = _apply_affines(affines.to(pred.dtype).detach(), tgt)  # (B, T, 3, P)
        if estimator == "soft":
            tgt_bins = soft_bins(tgt_t, n_bins, temperature)
        else:
            tgt_bins = hard_bins(tgt_t, n_bins)
    diff = pred_bins.reshape(b, 1, 3, h * w) - tgt_bins  # (B, T, 3, P)
    sq = (diff * diff).sum(dim=2)  # (B, T, P)
    if normalize:
        sq = sq / float(n_bins * n_bins)
    mflat = m.reshape(b, 1, h * w)
    weight = mflat.sum(dim=(1, 2))
    per_t = (sq * mflat).sum(dim=2) / weight.clamp_min(1e-12).unsqueeze(1)  # (B, T)
    per_sample = per_t.min(dim=1).values
    return _reduce(per_sample, weight, reduction)


def twin_radial_loss(pred: torch.Tensor, nocs_target: torch.Tensor, mask: torch.Tensor, affines: torch.Tensor,
                     box_min_mm: torch.Tensor, box_size_mm: torch.Tensor, keypoints_mm: torch.Tensor,
                     reduction: str = "none") -> torch.Tensor:
    """L_R with the minimum over the object's pseudo-symmetries ("twins"), as L_P takes it.

    A pseudo-symmetry maps the model onto (nearly) itself, so the views of the pose and of its twin
    look alike and an L1 regressor asked for one of them learns their average. Per sample this
    loss is ``min_t mean_{masked px, channels} |pred - r_t|`` where ``r_t`` are the radial maps
    (dm) of the twin object points ``x_t = box_min + box_size * (A_t nocs + b_t)`` to the keypoints.

    pred: (B, N_k, H, W) dm; nocs_target: (B, 3, H, W) the target pose's NOCS; mask: (B, 1, H, W);
    affines: (B, T, 3, 4) NOCS-space maps (identity included, :func:`nocs_affines_from_rotations`);
    box_min_mm, box_size_mm: (B, 3) the model box (mm, object frame); keypoints_mm: (B, N_k, 3) in
    the stored keypoint order (no symmetric channel permutation). With the identity alone it is
    L_R against the radial maps recomputed from the NOCS. ``reduction``: "none" (B,) or "mean".
    """
    m = _check_pair(pred[:, :3], nocs_target, mask, 3, "twin_radial_loss")
    b, nk, h, w = pred.shape
    if affines.ndim != 4 or affines.shape[0] != b or affines.shape[2:] != (3, 4):
        raise ValueError(f"twin_radial_loss: affines must be ({b}, T, 3, 4), got {tuple(affines.shape)}")
    if keypoints_mm.shape != (b, nk, 3):
        raise ValueError(f"twin_radial_loss: keypoints_mm must be ({b}, {nk}, 3), got {tuple(keypoints_mm.shape)}")
    with torch.no_grad():
        tgt = _clean_target(nocs_target, m, fill=0.5).reshape(b, 3, h * w).to(pred.dtype)
        twins = _apply_affines(affines.to(pred.dtype), tgt)                             # (B, T, 3, P)
        pts = box_min_mm.to(pred.dtype)[:, None, :, None] + box_size_mm.to(pred.dtype)[:, None, :, None] * twins
        diff = pts[:, :, None] - keypoints_mm.to(pred.dtype)[:, None, :, :, None]        # (B, T, N_k, 3, P)
        radial = diff.norm(dim=3) / 100.0                                                # (B, T, N_k, P) dm
    err = (pred.reshape(b, 1, nk, h * w) - radial).abs().sum(dim=2)                     # (B, T, P)
    mflat = m.reshape(b, 1, h * w)
    weight = mflat.sum(dim=(1, 2))
    per_t = (err * mflat).sum(dim=2) / (weight.clamp_min(1e-12).unsqueeze(1) * nk)       # (B, T)
    return _reduce(per_t.min(dim=1).values, weight, reduction)


# --------------------------------------------------------------------------- affines

def nocs_affines_from_rotations(rotations_4x4, min_mm, size_mm, include_identity: bool = True) -> torch.Tensor:
    """NOCS-space affines of model-frame pseudo-symmetries.

    rotations_4x4: (T, 4, 4) transforms ``p' = R p + t`` in the model frame (t in mm), e.g. BOP's
    ``symmetries_discrete``; min_mm, size_mm: (3,) the model's box corner and size (mm), with
    ``nocs = (p - min) / size``. Returns float32 (T', 3, 4) ``[A | b]`` with ``A = S^-1 R S`` and
    ``b = S^-1 (R min + t - min)`` (S = diag(size)), so that ``nocs' = A nocs + b``. With
    ``include_identity`` (default) the identity is prepended as entry 0, so T' = T + 1 (BOP's
    lists leave the identity out); T = 0 is allowed and gives the identity alone. A rotation that
    does not map the box onto itself (e.g. 90 degrees about an axis of a non-square box) sends some
    NOCS outside [0, 1]; the loss clamps them into the border bins.
    """
    rot = np.asarray(rotations_4x4, dtype=np.float64).reshape(-1, 4, 4)
    mn = np.asarray(min_mm, dtype=np.float64).reshape(-1)
    size = np.asarray(size_mm, dtype=np.float64).reshape(-1)
    if mn.shape != (3,) or size.shape != (3,):
        raise ValueError(f"min_mm and size_mm must have 3 values, got {mn.shape} and {size.shape}")
    if not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise ValueError(f"size_mm must be positive, got {size.tolist()}")
    if not np.allclose(rot[:, 3], [0, 0, 0, 1]):
        raise ValueError("rotations_4x4 must have a last row of [0, 0, 0, 1]")
    if include_identity:
        rot = np.concatenate([np.eye(4)[None], rot], axis=0)
    r, t = rot[:, :3, :3], rot[:, :3, 3]
    a = r * size[None, None, :] / size[None, :, None]
    b = (np.einsum("tij,j->ti", r, mn) + t - mn) / size
    return torch.from_numpy(np.concatenate([a, b[..., None]], axis=2).astype(np.float32))


def stack_affines(per_sample: Sequence[torch.Tensor]) -> torch.Tensor:
    """Stack per-sample (T_i, 3, 4) affines into (B, max T_i, 3, 4), padding with identities."""
    if len(per_sample) == 0:
        raise ValueError("stack_affines needs at least one sample")
    t_max = max(int(a.shape[0]) for a in per_sample)
    out = torch.eye(3, 4, dtype=torch.float32).repeat(len(per_sample), max(t_max, 1), 1, 1)
    for i, a in enumerate(per_sample):
        if a.ndim != 3 or a.shape[1:] != (3, 4):
            raise ValueError(f"stack_affines: sample {i} must be (T, 3, 4), got {tuple(a.shape)}")
        out[i, : a.shape[0]] = a.to(torch.float32)
    return out


# --------------------------------------------------------------------------- weights and total

@dataclass(frozen=True)
class LossWeights:
    """(lambda1, lambda2, lambda3) for L_R, L_C and L_P."""

    radial: float = 0.6
    nocs: float = 0.2
    pseudo_symmetric: float = 0.2

    def __post_init__(self):
        for name in ("radial", "nocs", "pseudo_symmetric"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"LossWeights.{name} must be finite and >= 0, got {v}")

    @classmethod
    def for_object(cls, symmetric: bool, asymmetric_weights: Sequence[float] = (0.6, 0.2, 0.2),
                   symmetric_weights: Sequence[float] = (1.0, 0.0, 0.0)) -> "LossWeights":
        """The paper's weights: (1, 0, 0) for symmetric objects, (0.6, 0.2, 0.2) for the others
        (asymmetric and pseudo-symmetric); both triples can be overridden."""
        return cls(*(float(v) for v in (symmetric_weights if symmetric else asymmetric_weights)))

    def as_tensor(self) -> torch.Tensor:
        """(3,) float32 [lambda1, lambda2, lambda3]."""
        return torch.tensor([self.radial, self.nocs, self.pseudo_symmetric], dtype=torch.float32)


def total_loss(pred: dict, batch: dict, weights: torch.Tensor, affines: torch.Tensor | None = None,
               n_bins: int = 10, estimator: str = "straight_through",
               temperature: float = DEFAULT_TEMPERATURE, twins: dict | None = None
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """lambda1 L_R + lambda2 L_C + lambda3 L_P with per-sample weights.

    pred: {"radial": (B, N_k, H, W), "nocs": (B, 3, H, W)}; batch: {"radial", "nocs",
    "target_mask" (B, 1, H, W)}; weights: (B, 3) [lambda1, lambda2, lambda3] per sample (or (3,)
    for all); affines: (B, T, 3, 4) as in ``pseudo_symmetric_loss``. Returns (scalar total, parts)
    where parts holds detached 0-d tensors "radial", "nocs", "pseudo_symmetric" (each unweighted,
    averaged over the samples with a non-empty mask and a positive weight for that term; 0 if
    none) and "total". The total is the mean of the per-sample weighted sums over the samples with
    a non-empty mask (0, with grad, if there are none).

    twins: None, or {"use" (B,) bool, "box_min_mm", "box_size_mm" (B, 3), "keypoints_mm" (B, N_k,
    3)}: the samples with ``use`` take L_R's minimum over ``affines`` (:func:`twin_radial_loss`).
    """
    for key in ("radial", "nocs"):
        if key not in pred:
            raise ValueError(f"total_loss: pred lacks {key!r}")
    for key in ("radial", "nocs", "target_mask"):
        if key not in batch:
            raise ValueError(f"total_loss: batch lacks {key!r}")
    b = pred["radial"].shape[0]
    weights = torch.as_tensor(weights, dtype=pred["radial"].dtype, device=pred["radial"].device)
    if weights.shape == (3,):
        weights = weights.expand(b, 3)
    if weights.shape != (b, 3):
        raise ValueError(f"total_loss: weights must be ({b}, 3), got {tuple(weights.shape)}")
    m = _check_pair(pred["radial"], batch["radial"], batch["target_mask"], None, "total_loss")
    lr = radial_loss(pred["radial"], batch["radial"], m, reduction="none")
    if twins is not None and affines is not None and bool(twins["use"].any()):
        use = twins["use"].to(device=lr.device, dtype=torch.bool)
        lt = twin_radial_loss(pred["radial"][use], batch["nocs"][use], m[use], affines[use.to(affines.device)],
                              twins["box_min_mm"][use], twins["box_size_mm"][use], twins["keypoints_mm"][use])
        lr = lr.clone()
        lr[use] = lt
    zero = lr * 0.0
    # A sample whose weight for a term is 0 is masked out of that term entirely, so a symmetric
    # object's NOCS target may be undefined (NaN) without reaching the loss or its gradient; a term
    # with weight 0 for the whole batch is not computed at all.
    lc, lp = zero, zero
    if bool((weights[:, 1] > 0).any()):
        m_c = m * (weights[:, 1] > 0).to(m.dtype).view(b, 1, 1, 1)
        lc = nocs_loss(pred["nocs"], batch["nocs"], m_c, reduction="none")
    if bool((weights[:, 2] > 0).any()):
        m_p = m * (weights[:, 2] > 0).to(m.dtype).view(b, 1, 1, 1)
        lp = pseudo_symmetric_loss(pred["nocs"], batch["nocs"], m_p, affines, n_bins=n_bins,
                                   estimator=estimator, temperature=temperature, reduction="none")
    per_sample = weights[:, 0] * lr + weights[:, 1] * lc + weights[:, 2] * lp
    valid = (m.sum(dim=(1, 2, 3)) > 0).to(per_sample.dtype)
    n_valid = valid.sum().clamp_min(1.0)
    total = (per_sample * valid).sum() / n_valid
    parts = {}
    for j, (name, v) in enumerate((("radial", lr), ("nocs", lc), ("pseudo_symmetric", lp))):
        used = valid * (weights[:, j] > 0).to(valid.dtype)
        parts[name] = ((v * used).sum() / used.sum().clamp_min(1.0)).detach()
    parts["total"] = total.detach()
    return total, parts
