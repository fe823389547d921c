"""Model presets and the bundle-level constants the exporter writes (torch-free)."""

from __future__ import annotations

from dataclasses import dataclass, replace

# The bundle's observation views, in image order (a bundle-level constant, like those at the
# end; here because ModelConfig checks motion view names against it).
OBSERVATION_VIEWS = ["agentview", "wrist"]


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
    # Views with motion tokens. 0 = action-only (the paper's Fast-WAM-like baseline): the
    # action branch alone, no motion tokens or head, no verifier (the verifier_* sizes are
    # then unused); it exports an action-only bundle (no [motion], no verifier graph).
    motion_views: int = 1
    # Which views have motion, by name, in the bundle's `[motion] views` order (a training
    # config's `motion_views = ["agentview", "wrist"]`). Empty: the first `motion_views`
    # observation views, so the integer form and checkpoints older than this key (mowam-mini:
    # motion_views = 1) mean agentview alone. `resolved_motion_views` gives the names.
    motion_view_names: tuple[str, ...] = ()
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

    def __post_init__(self):
        # Checked here, so a config or checkpoint naming a bad view fails before anything is
        # built; a negative count is refused by the model (model.MoWAM).
        names = self.motion_view_names
        if isinstance(names, str) or not all(isinstance(n, str) for n in names):
            raise ValueError(f"motion_view_names = {names!r}: expected a list of view names")
        names = tuple(names)
        object.__setattr__(self, "motion_view_names", names)  # a list would make the config unhashable
        if names:
            unknown = [n for n in names if n not in OBSERVATION_VIEWS]
            if unknown:
                raise ValueError(f"motion view {unknown[0]!r} is not an observation view; the views are {OBSERVATION_VIEWS}")
            if len(set(names)) != len(names):
                dup = next(n for n in names if names.count(n) > 1)
                raise ValueError(f"motion view {dup!r} is named twice in {list(names)}")
            if len(names) != self.motion_views:
                raise ValueError(f"{len(names)} motion view names {list(names)} for motion_views = {self.motion_views}")
        elif self.motion_views > len(OBSERVATION_VIEWS):
            raise ValueError(f"motion_views = {self.motion_views}, but there are only {len(OBSERVATION_VIEWS)} observation views {OBSERVATION_VIEWS}")

    @property
    def resolved_motion_views(self) -> list[str]:
        """The motion views by name ([] for an action-only model)."""
        if self.motion_views <= 0:
            return []
        return list(self.motion_view_names) if self.motion_view_names else OBSERVATION_VIEWS[: self.motion_views]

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


def model_config_from_table(table: dict) -> ModelConfig:
    """A training config's `[model]` table: `preset` plus ModelConfig overrides.

    `motion_views` is a count (0 = action-only; N = the first N observation views) or a list
    of view names, e.g. ["agentview", "wrist"], which fixes the views and their order.
    """
    if "preset" not in table or table["preset"] not in PRESETS:
        raise ValueError(f"[model] preset = {table.get('preset')!r}: expected one of {sorted(PRESETS)}")
    overrides = {k: v for k, v in table.items() if k != "preset"}
    if "motion_view_names" in overrides:
        raise ValueError('[model] motion_view_names: name the views with motion_views = ["agentview", ...]')
    views = overrides.get("motion_views")
    if isinstance(views, list):
        if not views:
            # As in the bundle contract: an empty list is not how to say "no motion".
            raise ValueError("[model] motion_views = []: use motion_views = 0 for an action-only model")
        overrides["motion_views"] = len(views)
        overrides["motion_view_names"] = tuple(views)
    elif views is not None and (isinstance(views, bool) or not isinstance(views, int)):
        raise ValueError(f"[model] motion_views = {views!r}: expected a count (0 = action-only) or a list of view names")
    return replace(PRESETS[table["preset"]], **overrides)


# Bundle-level constants. Normalisers are plausible LIBERO-like values, not fitted to data:
# the weights are random until a training run replaces them.
MOTION_VIEWS = ["agentview"]  # the presets' (motion_views = 1): PRESETS[...].resolved_motion_views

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
