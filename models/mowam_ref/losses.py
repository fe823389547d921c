"""Training losses of the paper (Sec. III-C, III-D), for the reference MoWAM.

- Flow matching (Wan/Fast-WAM convention): x_sigma = (1 - sigma) x0 + sigma eps, target
  v = eps - x0, sigma from the same shifted schedule the sampler uses. Actions and motion
  share one sigma per sample (they are denoised jointly); motion is supervised as two terms,
  m_dyn (components 0..5) and m_str (6..9).
- Future-frame loss: the video branch denoises future-frame latents conditioned on the
  observation K/V (training only).
- Verifier: pairwise ranking max(0, gamma - s(m+) + s(m-)) against three perturbations of
  the demonstrated motion that keep the initial end-effector state: reduced motion, a
  smooth spatial shift, and early truncation.

An action-only model (motion_views = 0, the Fast-WAM-like baseline) gets the action and
future-frame terms only, computed exactly as for the motion model; there is no motion term
and no verifier loss.

Motion here is in pixel units unless a name says otherwise; `MotionNormalizer` maps to the
model space the graphs use.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .model import MoWAM, image_latents


def shifted_sigma(u: torch.Tensor, shift: float) -> torch.Tensor:
    return shift * u / (1.0 + (shift - 1.0) * u)


def sample_sigma(batch: int, shift: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Training sigmas with the inference schedule's density (u ~ U(0, 1), then shifted)."""
    return shifted_sigma(torch.rand(batch, generator=generator), shift)


def _noised(x0: torch.Tensor, sigma: torch.Tensor, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_sigma, velocity target) for clean x0 [B, ...] and sigma [B]."""
    eps = torch.randn(x0.shape, generator=generator, dtype=x0.dtype)
    s = sigma.reshape(-1, *([1] * (x0.dim() - 1)))
    return (1.0 - s) * x0 + s * eps, eps - x0


def _motion_affine(values, views: int | None) -> torch.Tensor:
    """[10] (shared by every view) or [Vm, 10] (one row per view) from 10 numbers, Vm x 10
    flat (view by view, as checkpoints and the manifest store them) or [Vm, 10]."""
    t = torch.as_tensor(values, dtype=torch.float32)
    if t.shape == (10,):
        return t  # broadcasts over the views, as before per-view normalisers
    if t.dim() == 1 and t.numel() % 10 == 0 and t.numel():
        t = t.reshape(-1, 10)
    if t.dim() != 2 or t.shape[1] != 10 or (views is not None and t.shape[0] != views):
        want = "10 or [Vm, 10]" if views is None else f"10 or {views} x 10"
        raise ValueError(f"motion normaliser of shape {list(t.shape)}; want {want} numbers")
    return t


class MotionNormalizer:
    """pixels <-> model space with per-component offset/scale [Vm, 10], one row per motion
    view (or [10] shared by every view), broadcast over [..., Vm, 10]. `views`, when given,
    is checked against the rows."""

    def __init__(self, offset, scale, views: int | None = None):
        self.offset = _motion_affine(offset, views)
        self.scale = _motion_affine(scale, views)

    def normalize(self, pixels: torch.Tensor) -> torch.Tensor:
        return (pixels - self.offset) / self.scale

    def denormalize(self, model: torch.Tensor) -> torch.Tensor:
        return model * self.scale + self.offset


def motion_from_keypoints(left: torch.Tensor, right: torch.Tensor, palm: torch.Tensor) -> torch.Tensor:
    """Structured motion from projected keypoints [B, H+1, Vm, 2] (step 0 = now) ->
    [B, H, Vm, 10] in the spec's layout [dc, ds, dr, s, r] (paper Sec. III-B)."""
    span = right - left
    centre = (left + right) / 2
    offset = palm - centre
    dyn = torch.cat([centre.diff(dim=1), span.diff(dim=1), offset.diff(dim=1)], dim=-1)
    return torch.cat([dyn, span[:, 1:], offset[:, 1:]], dim=-1)


def _rebuild(geometry0: torch.Tensor, dyn: torch.Tensor) -> torch.Tensor:
    """Motion whose m_str is the running sum of its (ds, dr) from the initial geometry."""
    return torch.cat([dyn, geometry0 + dyn[..., 2:6].cumsum(dim=1)], dim=-1)


def motion_negatives(motion: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Perturbed copies of demonstrated motion [B, H, Vm, 10] (pixels), all starting from
    the same end-effector state as the demonstration."""
    b, h, vm, _ = motion.shape
    dyn = motion[..., :6]
    geometry0 = motion[:, :1, :, 6:] - dyn[:, :1, :, 2:6]  # (s_0, r_0) implied by step 1

    # Reduced motion: every change shrunk, so the end effector falls short.
    alpha = 0.2 + 0.4 * torch.rand(b, 1, 1, 1, generator=generator)
    reduced = _rebuild(geometry0, dyn * alpha)

    # Smooth spatial shift: the centre drifts along a smoothstep ramp to 4..10 px away.
    tau = torch.linspace(0.0, 1.0, h + 1)
    ramp = 3 * tau**2 - 2 * tau**3
    angle = 2 * torch.pi * torch.rand(b, 1, vm, 1, generator=generator)
    radius = 4.0 + 6.0 * torch.rand(b, 1, vm, 1, generator=generator)
    drift = radius * torch.cat([angle.cos(), angle.sin()], dim=-1)  # [B, 1, Vm, 2]
    shifted = motion.clone()
    shifted[..., 0:2] = shifted[..., 0:2] + ramp.diff()[None, :, None, None] * drift

    # Truncated: stops at a step in [H/4, 3H/4) and holds still (early stopping).
    stop = torch.randint(h // 4, max(3 * h // 4, h // 4 + 1), (b, 1), generator=generator)
    moving = (torch.arange(h)[None] < stop).to(motion.dtype)[:, :, None, None]
    truncated = _rebuild(geometry0, dyn * moving)
    return {"reduced": reduced, "shifted": shifted, "truncated": truncated}


def ranking_loss(positive: torch.Tensor, negative: torch.Tensor, margin: float) -> torch.Tensor:
    """E[max(0, gamma - s(m+) + s(m-))]."""
    return F.relu(margin - positive + negative).mean()


@dataclass(frozen=True)
class LossWeights:
    action: float = 1.0
    motion_dyn: float = 1.0
    motion_str: float = 1.0
    future: float = 1.0
    rank: float = 1.0


def flow_matching_losses(
    model: MoWAM,
    batch: dict[str, torch.Tensor],
    shift: float = 5.0,
    time_scale: float = 1000.0,
    generator: torch.Generator | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Action, m_dyn, m_str and future-frame flow-matching losses, plus obs_pooled; for an
    action-only model, action and future-frame only.

    batch: images uint8 [B, V, h, w, 3], future_images uint8 [B, F, V, h, w, 3], state
    [B, state_dim] (normalized), lang [B, L, D], lang_mask bool [B, L], action [B, H, A]
    and motion [B, H, Vm, 10] (both normalized; motion is not read by an action-only model).
    """
    images, lang, mask, state = batch["images"], batch["lang"], batch["lang_mask"], batch["state"]
    b = images.shape[0]
    # Gradients of the action-motion losses reach the video branch through the shared K/V.
    obs_kv, pooled = model.observe(images, lang, mask, state)

    sigma = sample_sigma(b, shift, generator)
    x_action, target_action = _noised(batch["action"], sigma, generator)
    if model.has_motion:
        x_motion, target_motion = _noised(batch["motion"], sigma, generator)
        v_action, v_motion = model.denoise(x_action, x_motion, sigma * time_scale, state, lang, mask, obs_kv)
    else:
        v_action = model.denoise(x_action, sigma * time_scale, state, lang, mask, obs_kv)

    latents = image_latents(batch["future_images"], model.cfg.patch)
    sigma_v = sample_sigma(b, shift, generator)  # the two branches are noised independently
    x_future, target_future = _noised(latents, sigma_v, generator)
    v_future = model.video.predict_future(obs_kv, x_future, sigma_v * time_scale, lang, mask)

    losses = {"action": F.mse_loss(v_action, target_action)}
    if model.has_motion:
        losses["motion_dyn"] = F.mse_loss(v_motion[..., :6], target_motion[..., :6])
        losses["motion_str"] = F.mse_loss(v_motion[..., 6:], target_motion[..., 6:])
    losses["future"] = F.mse_loss(v_future, target_future)
    return losses, pooled


def verifier_loss(
    model: MoWAM,
    obs_pooled: torch.Tensor,
    lang: torch.Tensor,
    lang_mask: torch.Tensor,
    motion_pixels: torch.Tensor,
    normalizer: MotionNormalizer,
    margin: float = 0.5,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Mean ranking loss of the demonstration against each kind of negative. The image
    features are detached: the verifier learns to read them, not to reshape them."""
    pooled = obs_pooled.detach()
    positive = model.score(normalizer.normalize(motion_pixels), lang, lang_mask, pooled)
    terms = [
        ranking_loss(positive, model.score(normalizer.normalize(neg), lang, lang_mask, pooled), margin)
        for neg in motion_negatives(motion_pixels, generator).values()
    ]
    return torch.stack(terms).mean()


def training_losses(
    model: MoWAM,
    batch: dict[str, torch.Tensor],
    normalizer: MotionNormalizer,
    weights: LossWeights = LossWeights(),
    shift: float = 5.0,
    time_scale: float = 1000.0,
    margin: float = 0.5,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Every loss term and their weighted `total` (no `rank` without a verifier)."""
    losses, pooled = flow_matching_losses(model, batch, shift, time_scale, generator)
    if model.verifier is not None:
        motion_pixels = normalizer.denormalize(batch["motion"])
        losses["rank"] = verifier_loss(model, pooled, batch["lang"], batch["lang_mask"], motion_pixels, normalizer, margin, generator)
    losses["total"] = sum(getattr(weights, name) * value for name, value in losses.items())
    return losses
