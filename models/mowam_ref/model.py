"""A small PyTorch reference MoWAM (paper Sec. III-C/D), shaped like Fast-WAM's inference.

Two branches with the same number of layers form a Mixture-of-Transformers:

- Video branch: a learned patch encoder (standing in for the VAE) turns the current frames
  into tokens; each layer does self-attention, cross-attention to language and an MLP, with
  adaLN modulation from a timestep embedding. The observation pass runs at t = 0 and exposes
  each layer's self-attention keys/values. In training the same layers also denoise future
  frame latents, whose queries attend over [observation K/V ; future K/V], so the
  observation representation never depends on the noisy future (this is what lets
  inference skip future video entirely).
- Action-motion branch: state, action and motion tokens. Layer i's queries attend over
  [observation K/V of video layer i ; own K/V], then cross-attend to language.
- Verifier s(I, l, m): a small transformer over motion tokens with an image token (pooled
  final video features) and language cross-attention, giving one score per candidate.

With `motion_views = 0` the model is action-only (the paper's Fast-WAM-like baseline): the
action-motion branch has state and action tokens only and there is no verifier.

Observation-level tensors (observation K/V, language, state) may have batch 1 while the
candidates have batch K: every consumer expands them, so the exported graphs broadcast.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from .config import ModelConfig


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of t in [0, 1000] (sigma * time_scale), [B] -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.to(torch.float32)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int, key_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Multi-head attention on [B, S, heads*head_dim] tensors; key_mask [B, Sk], true = attend.

    Written out (not SDPA) so the exported graph is plain MatMul/Softmax that any runtime
    handles, at opset 18.
    """
    b, sq, inner = q.shape
    d = inner // heads
    q = q.reshape(b, sq, heads, d).transpose(1, 2)
    k = k.reshape(b, -1, heads, d).transpose(1, 2)
    v = v.reshape(b, -1, heads, d).transpose(1, 2)
    logits = torch.matmul(q, k.transpose(-1, -2)) * (d**-0.5)
    if key_mask is not None:
        logits = logits.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    out = torch.matmul(logits.softmax(dim=-1), v)
    return out.transpose(1, 2).reshape(b, sq, inner)


class TimeConditioner(nn.Module):
    """t -> (embedding [B, hidden], shared adaLN modulation [B, 6, hidden]), as in Wan."""

    def __init__(self, hidden: int, freq_dim: int):
        super().__init__()
        self.freq_dim = freq_dim
        self.embed = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.project = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))

    def forward(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        temb = self.embed(timestep_embedding(t, self.freq_dim))
        return temb, self.project(temb).unflatten(1, (6, -1))


class LanguageContext(nn.Module):
    """Projects language embeddings to a branch's width and prepends a learned, always-valid
    null token, so a fully masked instruction cannot make the softmax NaN."""

    def __init__(self, lang_dim: int, hidden: int):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(lang_dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, hidden))
        self.null = nn.Parameter(torch.randn(1, 1, hidden) * 0.02)

    def forward(self, lang: torch.Tensor, lang_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ctx = self.proj(lang)
        ctx = torch.cat([self.null.expand(ctx.shape[0], -1, -1), ctx], dim=1)
        mask = torch.cat([torch.ones_like(lang_mask[:, :1]), lang_mask], dim=1)
        return ctx, mask


class MoTLayer(nn.Module):
    """Self-attention (optionally over a prefix of another branch's K/V), language
    cross-attention and MLP, with adaLN shift/scale/gate.

    The per-layer learned modulation is added to the shared time modulation; with no time
    input (verifier) it acts as learned static scale/shift/gate.
    """

    def __init__(self, hidden: int, inner: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.heads = heads
        self.modulation = nn.Parameter(torch.randn(1, 6, hidden) / hidden**0.5)
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(hidden, 3 * inner)
        self.attn_out = nn.Linear(inner, hidden)
        self.norm_cross = nn.LayerNorm(hidden, eps=1e-6)
        self.cross_q = nn.Linear(hidden, inner)
        self.cross_kv = nn.Linear(hidden, 2 * inner)
        self.cross_out = nn.Linear(inner, hidden)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(hidden, mlp_ratio * hidden), nn.GELU(approximate="tanh"), nn.Linear(mlp_ratio * hidden, hidden)
        )

    def forward(
        self,
        h: torch.Tensor,
        time_mod: torch.Tensor | None,
        ctx: torch.Tensor,
        ctx_mask: torch.Tensor,
        prefix: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (h, k, v) where k, v are this layer's own keys/values (without prefix)."""
        b = h.shape[0]
        mod = self.modulation if time_mod is None else self.modulation + time_mod
        shift1, scale1, gate1, shift2, scale2, gate2 = mod.unsqueeze(2).unbind(1)
        x = modulate(self.norm1(h), shift1, scale1)
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        keys, values = k, v
        if prefix is not None:
            # Observation K/V may be batch 1 (inference) or batch B (training).
            keys = torch.cat([prefix[0].expand(b, -1, -1), k], dim=1)
            values = torch.cat([prefix[1].expand(b, -1, -1), v], dim=1)
        h = h + gate1 * self.attn_out(attention(q, keys, values, self.heads))
        # Project language once at its own batch (1 at inference), then broadcast.
        ck, cv = self.cross_kv(ctx).chunk(2, dim=-1)
        cross = attention(
            self.cross_q(self.norm_cross(h)), ck.expand(b, -1, -1), cv.expand(b, -1, -1), self.heads, ctx_mask.expand(b, -1)
        )
        h = h + self.cross_out(cross)
        h = h + gate2 * self.mlp(modulate(self.norm2(h), shift2, scale2))
        return h, k, v


def image_latents(images: torch.Tensor, patch: int) -> torch.Tensor:
    """Fixed latent space of the future-frame path: RGB patches flattened, in [-1, 1].

    uint8 [B, ..., h, w, 3] -> [B, ..., P, patch*patch*3]. A learned encoder cannot serve
    as its own regression target (it could collapse), so the targets are raw patches.
    """
    *lead, hh, ww, c = images.shape
    x = images.to(torch.float32) / 127.5 - 1.0
    x = x.reshape(*lead, hh // patch, patch, ww // patch, patch, c)
    x = x.movedim(-4, -3)  # [..., rows, cols, patch, patch, c]
    return x.reshape(*lead, (hh // patch) * (ww // patch), patch * patch * c)


class ConvStem(nn.Module):
    """Two 3x3 stride-2 convs and a strided conv to patch size, FiLM-conditioned on the
    instruction (as in RT-1's image tokenizer): a language-dependent scale and shift of
    the middle features lets the instruction pick out its object's colour before any
    attention, which a 2-layer transformer otherwise learns only slowly."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.patch % 4:
            raise ValueError("the conv stem needs a patch size that is a multiple of 4")
        c = cfg.stem_channels
        self.conv1 = nn.Conv2d(3, c, kernel_size=3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(c, 2 * c, kernel_size=3, stride=2, padding=1)
        self.conv3 = nn.Conv2d(2 * c, cfg.hidden_video, kernel_size=cfg.patch // 4, stride=cfg.patch // 4)
        self.film = nn.Linear(cfg.lang_dim, 4 * c)
        nn.init.zeros_(self.film.weight)  # starts as the plain stem
        nn.init.zeros_(self.film.bias)

    def forward(self, x: torch.Tensor, lang_vec: torch.Tensor) -> torch.Tensor:
        """x [N, 3, h, w] in [0, 1], lang_vec [N or 1, lang_dim] -> [N, hidden, h/p, w/p]."""
        act = lambda t: F.gelu(t, approximate="tanh")  # noqa: E731
        h = self.conv2(act(self.conv1(x)))
        scale, shift = self.film(lang_vec)[:, :, None, None].chunk(2, dim=1)
        return self.conv3(act(h * (1 + scale) + shift))


class LinearStem(nn.Module):
    """ViT-style patch embedding: one conv with kernel = stride = patch."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.hidden_video, kernel_size=cfg.patch, stride=cfg.patch)

    def forward(self, x: torch.Tensor, lang_vec: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


def patch_encoder(cfg: ModelConfig) -> nn.Module:
    """Images [N, 3, h, w] in [0, 1] (+ instruction) -> patch features [N, hidden, h/patch, w/patch]."""
    stems = {"linear": LinearStem, "conv": ConvStem}
    if cfg.stem not in stems:
        raise ValueError(f"stem {cfg.stem!r}: expected 'linear' or 'conv'")
    return stems[cfg.stem](cfg)


def instruction_vector(lang: torch.Tensor, lang_mask: torch.Tensor) -> torch.Tensor:
    """Masked mean of the instruction's token embeddings, [B, L, D] -> [B, D] (0 if all masked)."""
    m = lang_mask.to(lang.dtype)[..., None]
    return (lang * m).sum(dim=1) / m.sum(dim=1).clamp(min=1.0)


class VideoBranch(nn.Module):
    """The Video Transformer G_theta."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        hidden = cfg.hidden_video
        self.patch_embed = patch_encoder(cfg)
        # The conv stem's tokens are normalised: raw stem outputs are ~0.05 in scale, and the
        # (token-independent) language cross-attention added in layer 0 would swamp them,
        # leaving later layers' keys/values with almost no trace of where things are.
        self.patch_norm = nn.LayerNorm(hidden, eps=1e-6) if cfg.stem == "conv" else nn.Identity()
        self.view_embed = nn.Parameter(torch.randn(1, cfg.views, 1, hidden) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, 1, cfg.patches_per_view, hidden) * 0.02)
        self.state_embed = nn.Linear(cfg.state_dim, hidden)
        self.summary = nn.Linear(cfg.views * cfg.patches_per_view * hidden, hidden) if cfg.summary_token else None
        self.lang = LanguageContext(cfg.lang_dim, hidden)
        self.time = TimeConditioner(hidden, cfg.time_freq_dim)
        self.layers = nn.ModuleList(MoTLayer(hidden, cfg.inner, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.layers))
        self.norm_out = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        # Future-frame prediction (training only; never exported).
        self.future_embed = nn.Linear(cfg.latent_dim, hidden)
        self.frame_embed = nn.Parameter(torch.randn(1, cfg.future_frames, 1, 1, hidden) * 0.02)
        self.head_modulation = nn.Parameter(torch.randn(1, 2, hidden) / hidden**0.5)
        self.future_out = nn.Linear(hidden, cfg.latent_dim)

    def observation_tokens(
        self, images: torch.Tensor, state: torch.Tensor, lang: torch.Tensor, lang_mask: torch.Tensor
    ) -> torch.Tensor:
        """uint8 [B, V, h, w, 3], normalized state [B, state_dim], language -> [B, Sv, hidden]."""
        b, v, hh, ww, c = images.shape
        x = images.to(torch.float32) / 255.0
        x = x.permute(0, 1, 4, 2, 3).reshape(b * v, c, hh, ww)
        # One instruction vector per image (language may be batch 1 while images are not).
        lang_vec = instruction_vector(lang, lang_mask).expand(b, -1).repeat_interleave(v, dim=0)
        x = self.patch_norm(self.patch_embed(x, lang_vec).flatten(2).transpose(1, 2))  # [B*V, P, hidden], row-major patches
        x = x.reshape(b, v, -1, x.shape[-1]) + self.view_embed + self.pos_embed
        state_token = self.state_embed(state)[:, None]
        patches = x.reshape(b, -1, x.shape[-1])
        if self.summary is None:
            return torch.cat([state_token, patches], dim=1)
        summary = self.summary(F.gelu(patches, approximate="tanh").flatten(1))[:, None]
        return torch.cat([state_token, summary, patches], dim=1)

    def observe(
        self, images: torch.Tensor, lang: torch.Tensor, lang_mask: torch.Tensor, state: torch.Tensor
    ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor]:
        """Observation pass at t = 0: per-layer (K, V) [B, Sv, inner] and pooled [B, hidden]."""
        h = self.observation_tokens(images, state, lang, lang_mask)
        ctx, ctx_mask = self.lang(lang, lang_mask)
        _, mod = self.time(torch.zeros(1, dtype=torch.float32, device=h.device))
        kv = []
        for layer in self.layers:
            h, k, v = layer(h, mod, ctx, ctx_mask)
            kv.append((k, v))
        h = self.norm_out(h)
        # obs_pooled: the summary token's output when there is one (a CLS-like read-out that
        # learns "where" far sooner than the mean of all tokens does), else the mean.
        return kv, (h[:, 1] if self.summary is not None else h.mean(dim=1))

    def predict_future(
        self,
        obs_kv: list[tuple[torch.Tensor, torch.Tensor]],
        noisy: torch.Tensor,
        t: torch.Tensor,
        lang: torch.Tensor,
        lang_mask: torch.Tensor,
    ) -> torch.Tensor:
        """Velocity for noisy future latents [B, F, V, P, latent_dim] at timestep t [B]."""
        b, f, v, p, _ = noisy.shape
        h = self.future_embed(noisy) + self.frame_embed + self.view_embed[:, None] + self.pos_embed[:, None]
        h = h.reshape(b, f * v * p, -1)
        ctx, ctx_mask = self.lang(lang, lang_mask)
        temb, mod = self.time(t)
        for layer, kv in zip(self.layers, obs_kv):
            h, _, _ = layer(h, mod, ctx, ctx_mask, prefix=kv)
        shift, scale = (self.head_modulation + temb[:, None]).unsqueeze(2).unbind(1)
        out = self.future_out(modulate(self.norm_out(h), shift, scale))
        return out.reshape(b, f, v, p, -1)


class ActionMotionBranch(nn.Module):
    """The Action-Motion Transformer G_phi: one flow step for actions and motion jointly.

    With cfg.motion_views == 0 it is the action branch alone (the Fast-WAM-like baseline):
    state and action tokens only, and no motion parameters at all.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.has_motion = cfg.motion_views > 0
        hidden = cfg.hidden_am
        # Creation order is the motion model's, unchanged, so a seeded motion model keeps
        # the weights of earlier exports (mowam-tiny is `--seed 0`); the action-only model
        # skips the motion parameters in place.
        self.action_embed = nn.Linear(cfg.action_dim, hidden)
        self.motion_embed = nn.Linear(cfg.motion_dim, hidden) if self.has_motion else None
        self.state_embed = nn.Linear(cfg.state_dim, hidden)
        self.step_embed = nn.Parameter(torch.randn(1, cfg.horizon, hidden) * 0.02)  # future step, shared by both
        if self.has_motion:
            self.motion_view_embed = nn.Parameter(torch.randn(1, 1, cfg.motion_views, hidden) * 0.02)
        else:
            self.motion_view_embed = None
        # state, action (, motion)
        self.type_embed = nn.Parameter(torch.randn(3 if self.has_motion else 2, hidden) * 0.02)
        self.lang = LanguageContext(cfg.lang_dim, hidden)
        self.time = TimeConditioner(hidden, cfg.time_freq_dim)
        self.layers = nn.ModuleList(MoTLayer(hidden, cfg.inner, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.layers))
        self.norm_out = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.head_modulation = nn.Parameter(torch.randn(1, 2, hidden) / hidden**0.5)
        self.action_out = nn.Linear(hidden, cfg.action_dim)
        self.motion_out = nn.Linear(hidden, cfg.motion_dim) if self.has_motion else None

    def forward(self, x_action: torch.Tensor, *inputs):
        """Motion model: (x_action [B, H, A], x_motion [B, H, Vm, 10], t [B], state, lang,
        lang_mask, obs_kv) -> (v_action, v_motion).
        Action-only (motion_views = 0): (x_action, t, state, lang, lang_mask, obs_kv) -> v_action.
        """
        expected = 6 if self.has_motion else 5
        if len(inputs) != expected:
            kind = "motion model" if self.has_motion else "action-only model (motion_views = 0)"
            raise TypeError(f"the {kind}'s denoiser takes {expected + 1} inputs, got {len(inputs) + 1}")
        if not self.has_motion:
            return self._action_only(x_action, *inputs)
        x_motion, t, state, lang, lang_mask, obs_kv = inputs
        b, horizon, _ = x_action.shape
        a = self.action_embed(x_action) + self.step_embed + self.type_embed[1]
        m = self.motion_embed(x_motion) + self.step_embed[:, :, None] + self.motion_view_embed + self.type_embed[2]
        s = (self.state_embed(state) + self.type_embed[0])[:, None].expand(b, -1, -1)
        h = torch.cat([s, a, m.reshape(b, -1, m.shape[-1])], dim=1)
        out = self._trunk(h, t, lang, lang_mask, obs_kv)
        v_action = self.action_out(out[:, 1 : 1 + horizon])
        v_motion = self.motion_out(out[:, 1 + horizon :]).reshape(x_motion.shape)
        return v_action, v_motion

    def _action_only(self, x_action, t, state, lang, lang_mask, obs_kv) -> torch.Tensor:
        """The same token layout without the motion tokens: [state ; H actions]."""
        b = x_action.shape[0]
        a = self.action_embed(x_action) + self.step_embed + self.type_embed[1]
        s = (self.state_embed(state) + self.type_embed[0])[:, None].expand(b, -1, -1)
        out = self._trunk(torch.cat([s, a], dim=1), t, lang, lang_mask, obs_kv)
        return self.action_out(out[:, 1:])

    def _trunk(self, h, t, lang, lang_mask, obs_kv) -> torch.Tensor:
        """Layers over [observation K/V ; own tokens], then the modulated output norm."""
        ctx, ctx_mask = self.lang(lang, lang_mask)
        temb, mod = self.time(t)
        for layer, kv in zip(self.layers, obs_kv):
            h, _, _ = layer(h, mod, ctx, ctx_mask, prefix=kv)
        shift, scale = (self.head_modulation + temb[:, None]).unsqueeze(2).unbind(1)
        return modulate(self.norm_out(h), shift, scale)


class Verifier(nn.Module):
    """s_psi(I, l, m): scores normalized motion [B, H, Vm, 10] -> [B]; higher is better."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        hidden = cfg.verifier_hidden
        self.motion_embed = nn.Linear(cfg.motion_dim, hidden)
        self.step_embed = nn.Parameter(torch.randn(1, cfg.horizon, 1, hidden) * 0.02)
        self.view_embed = nn.Parameter(torch.randn(1, 1, cfg.motion_views, hidden) * 0.02)
        self.image_embed = nn.Sequential(nn.LayerNorm(cfg.hidden_video), nn.Linear(cfg.hidden_video, hidden))
        self.cls = nn.Parameter(torch.randn(1, 1, hidden) * 0.02)
        self.lang = LanguageContext(cfg.lang_dim, hidden)
        inner = hidden  # the verifier's attention never meets another branch
        self.layers = nn.ModuleList(
            MoTLayer(hidden, inner, cfg.verifier_heads, cfg.mlp_ratio) for _ in range(cfg.verifier_layers)
        )
        self.norm_out = nn.LayerNorm(hidden, eps=1e-6)
        self.score = nn.Linear(hidden, 1)

    def forward(self, motion: torch.Tensor, lang: torch.Tensor, lang_mask: torch.Tensor, obs_pooled: torch.Tensor) -> torch.Tensor:
        b = motion.shape[0]
        m = self.motion_embed(motion) + self.step_embed + self.view_embed
        image = self.image_embed(obs_pooled)[:, None].expand(b, -1, -1)
        h = torch.cat([self.cls.expand(b, -1, -1), image, m.reshape(b, -1, m.shape[-1])], dim=1)
        ctx, ctx_mask = self.lang(lang, lang_mask)
        for layer in self.layers:
            h, _, _ = layer(h, None, ctx, ctx_mask)
        return self.score(self.norm_out(h[:, 0])).squeeze(-1)


class MoWAM(nn.Module):
    """Both branches and the verifier; with cfg.motion_views == 0 (action-only) the
    action branch has no motion and there is no verifier (`verifier` is None)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.height % cfg.patch or cfg.width % cfg.patch:
            raise ValueError("image size must be a multiple of the patch size")
        if cfg.motion_views < 0:
            raise ValueError(f"motion_views = {cfg.motion_views}: expected 0 (action-only) or more")
        self.cfg = cfg
        self.has_motion = cfg.motion_views > 0
        self.video = VideoBranch(cfg)
        self.action_motion = ActionMotionBranch(cfg)
        # A verifier scores motion, so an action-only model has none.
        self.verifier = Verifier(cfg) if self.has_motion else None

    def observe(self, images, lang, lang_mask, state):
        return self.video.observe(images, lang, lang_mask, state)

    def denoise(self, x_action, *inputs):
        """(x_action, x_motion, t, state, lang, lang_mask, obs_kv) -> (v_action, v_motion), or
        action-only: (x_action, t, state, lang, lang_mask, obs_kv) -> v_action."""
        return self.action_motion(x_action, *inputs)

    def score(self, motion, lang, lang_mask, obs_pooled):
        if self.verifier is None:
            raise RuntimeError("this model is action-only (motion_views = 0): it has no verifier, so it cannot score motion")
        return self.verifier(motion, lang, lang_mask, obs_pooled)


def param_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

