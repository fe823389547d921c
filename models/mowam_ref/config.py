"""Model presets and the bundle-level constants the exporter writes (torch-free)."""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the reference MoWAM. Interface sizes must match the manifest."""

    # Interface (what the bundle manifest declares).
    views: int = 2
    height: int = 64
    width: int = 64
    state_dim: int = 8
    lang_tokens: int = 16
    lang_dim: int = 64
    action_dim: int = 7
    horizon: int = 32
    motion_views: int = 1
    motion_dim: int = 10
    # Internals.
    patch: int = 8
    # Patch encoder: "linear" (one strided conv, ViT style) or "conv" (two 3x3 stride-2 convs,
    # then a strided conv to patch size): a small stem locates few-pixel objects inside a
    # patch far sooner than a single linear projection does.
    stem: str = "linear"
    stem_channels: int = 32
    # One extra observation token, a learned linear map of every patch token at once
    # (weights per position, like a CNN's flatten head): it carries "where" in a single
    # token that attention can read, which a few layers of attention over patch tokens
    # learn only slowly.
    summary_token: bool = False
    hidden_video: int = 128
    hidden_am: int = 128
    layers: int = 2  # per branch; layer i of the action-motion branch reads video layer i's K/V
    heads: int = 4
    head_dim: int = 32
    mlp_ratio: int = 2  # keeps tiny ~2 MB and medium ~100 MB per graph
    verifier_hidden: int = 128
    verifier_layers: int = 2
    verifier_heads: int = 4
    future_frames: int = 1  # training-only future-frame path
    time_freq_dim: int = 256

    @property
    def inner(self) -> int:
        """Attention width shared by both branches, so their K/V can be concatenated."""
        return self.heads * self.head_dim

    @property
    def patches_per_view(self) -> int:
        return (self.height // self.patch) * (self.width // self.patch)

    @property
    def video_tokens(self) -> int:
        """Sv: patch tokens of every view, one state token and the optional summary token."""
        return self.views * self.patches_per_view + 1 + int(self.summary_token)

    @property
    def latent_dim(self) -> int:
        """Size of one future-frame latent (a flattened RGB patch)."""
        return self.patch * self.patch * 3


PRESETS: dict[str, ModelConfig] = {
    "tiny": ModelConfig(),
    "medium": replace(
        ModelConfig(),
        hidden_video=512,
        hidden_am=512,
        layers=8,
        heads=8,
        head_dim=64,
        verifier_hidden=256,
        verifier_heads=8,
    ),
}

# Bundle-level constants. Normalisers are plausible LIBERO-like values, not fitted to data:
# the weights are random until a training run replaces them.
OBSERVATION_VIEWS = ["agentview", "wrist"]
MOTION_VIEWS = ["agentview"]

# state: eef position xyz (m), eef axis-angle (rad), two gripper finger positions (m).
STATE_OFFSET = [-0.05, 0.02, 1.05, 3.05, -0.05, 0.0, 0.025, -0.025]
STATE_SCALE = [0.10, 0.15, 0.12, 0.40, 0.30, 0.30, 0.012, 0.012]

# action: delta eef position (m), delta axis-angle (rad), gripper command (-1 open, 1 close).
ACTION_OFFSET = [0.002, -0.001, 0.0, 0.0, 0.0, 0.0, 0.0]
ACTION_SCALE = [0.05, 0.05, 0.05, 0.12, 0.12, 0.12, 1.0]

# motion, in pixels of the 64x64 view: per-step deltas of centre/span/palm offset, then
# absolute span and palm offset (spec "Motion layout").
MOTION_OFFSET = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 6.0, 0.0, 0.0, -4.0]
MOTION_SCALE = [0.8, 0.8, 0.25, 0.25, 0.25, 0.25, 2.5, 1.0, 1.0, 1.5]

SAMPLER = {"steps": 10, "shift": 5.0, "time_scale": 1000.0}
CONTROL = {"rate_hz": 20.0, "execute": 10}

INSTRUCTIONS = [
    "pick up the red cube",
    "push the blue block to the left",
    "reach the green ball",
]
# Instructions written as .npy (every token valid, words cycled to fill L); the rest are
# .npz with a padding mask.
FULL_LENGTH_INSTRUCTIONS = {"pick up the red cube"}
