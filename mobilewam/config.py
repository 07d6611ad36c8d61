"""Model configuration: dataclasses with validation and named presets.

Presets (``MODEL_PRESETS``, ``get_preset(name, **dotted_overrides)``; the config system is ``mobilewam.settings``):
  * ``wan2.2-ti2v-5b`` - the paper's sizes (world expert = Wan2.2-TI2V-5B DiT, action expert 1024 wide).
  * ``small``          - a CPU benchmark size (384x640 frames -> 240 tokens per latent frame).
  * ``debug``          - tiny, for tests.

Token layout (documented choice, see README "Model"):
  * video: ``1 + n_future`` latent frames; frame 0 is the clean current observation (t = 0), frames 1..n are
    noisy futures. One latent frame covers one action chunk of ``horizon`` (H = 4) control steps.
  * actions: one token per control step. Training denoises ``action_chunks`` chunks (H tokens each), the
    chunk aligned with the current frame first; deployment denoises the same ``action_chunks * H`` tokens
    (so the action expert sees exactly its training sequence) and the robot executes the first chunk.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from mobilewam import settings

# Fetch / MS-HAB whole-body action layout (13-D): arm 7, gripper 1, head pan/tilt 2, torso 1, base fwd/yaw 2.
FETCH_ACTION_DIM = 13
LOCO_DIMS = (11, 12)  # base forward velocity, base yaw rate
MANIP_DIMS = tuple(range(0, 11))  # arm, gripper, head, torso


@dataclass
class WorldConfig:
    """Wan2.2 DiT hyper-parameters; field names equal diffusers' ``WanTransformer3DModel`` config keys."""

    patch_size: tuple[int, int, int] = (1, 2, 2)
    num_attention_heads: int = 24
    attention_head_dim: int = 128
    in_channels: int = 48
    out_channels: int = 48
    text_dim: int = 4096
    freq_dim: int = 256
    ffn_dim: int = 14336
    num_layers: int = 30
    cross_attn_norm: bool = True
    eps: float = 1e-6
    rope_max_seq_len: int = 1024

    def __post_init__(self):
        self.patch_size = tuple(int(p) for p in self.patch_size)
        if len(self.patch_size) != 3 or min(self.patch_size) < 1:
            raise ValueError(f"patch_size must be 3 positive ints, got {self.patch_size}")
        if self.attention_head_dim % 2 or self.attention_head_dim < 6:
            raise ValueError("attention_head_dim must be even and >= 6 (RoPE splits it into t/h/w)")
        for name in ("num_attention_heads", "in_channels", "out_channels", "text_dim", "freq_dim", "ffn_dim",
                     "num_layers", "rope_max_seq_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"WorldConfig.{name} must be >= 1")
        if self.patch_size[0] != 1:  # each latent frame is patched on its own (current frame = deployment's)
            raise ValueError(f"patch_size {self.patch_size}: the temporal patch must be 1 (Wan2.2-TI2V's is)")
        if self.out_channels != self.in_channels:  # the flow-matching target is the latent itself
            raise ValueError(f"out_channels {self.out_channels} must equal in_channels {self.in_channels} (the "
                             f"video head predicts the velocity of the input latents)")

    @property
    def dim(self) -> int:
        return self.num_attention_heads * self.attention_head_dim

    @classmethod
    def from_diffusers(cls, cfg: dict[str, Any]) -> "WorldConfig":
        """Build from a diffusers ``config.json`` dict; refuses features the world expert does not implement."""
        if cfg.get("image_dim") not in (None, 0):
            raise ValueError("image_dim (I2V image cross-attention) is not supported by the TI2V world expert")
        if cfg.get("added_kv_proj_dim") not in (None, 0):
            raise ValueError("added_kv_proj_dim is not supported by the TI2V world expert")
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if k == "patch_size" else v) for k, v in cfg.items() if k in names})


@dataclass
class ActionConfig:
    dim: int = 1024
    ffn_dim: int = 4096
    action_dim: int = FETCH_ACTION_DIM
    state_dim: int = 18
    horizon: int = 4
    moe: bool = True
    num_experts: int = 3  # shared, locomotion, manipulation
    router_temperature: float = 1.0
    # std of Gaussian noise on the router logits in training only (noisy gating, Shazeer et al. 2017). Cloned
    # experts under a zero router are a symmetric fixed point (identical expert gradients, zero router gradient);
    # per-sample noisy weights break it, while the MoE output still equals the dense FFN at initialisation
    # (any convex mix of identical experts) and deployment routing stays deterministic. 0 = exactly the paper.
    router_noise: float = 1.0
    # Symmetry breaking at initialisation instead of in the routing: the experts' output projections get a
    # zero-sum perturbation (std expert_perturb x the dense weights' std; MobileMoE.init_from_dense), so the MoE
    # still equals the dense FFN at init and the router is still zero, but experts and router leave the
    # symmetric point deterministically (no train/deploy routing mismatch). 0 = exactly the paper's clones.
    expert_perturb: float = 0.0
    # "single": one action expert; "two": separate locomotion / manipulation experts (Table 6 ablation)
    experts_layout: str = "single"
    two_expert_mask: str = "bidir"  # bidir | m2l (manip attends loco) | l2m (loco attends manip)
    # The paper injects proprioception only as one context token (linearly projected, appended to the text).
    # state_film additionally adds an embedding of the state to the action expert's timestep embedding, so
    # every action block's adaLN modulation (and the output head) is conditioned on it (FiLM, as Diffusion
    # Policy conditions on observations). Off = exactly the paper; the CPU quickstart train preset turns it on.
    state_film: bool = False
    loco_dims: tuple[int, ...] = LOCO_DIMS
    manip_dims: tuple[int, ...] = MANIP_DIMS

    def __post_init__(self):
        if self.experts_layout not in ("single", "two"):
            raise ValueError(f"experts_layout must be 'single' or 'two', got {self.experts_layout!r}")
        if self.two_expert_mask not in ("bidir", "m2l", "l2m"):
            raise ValueError(f"two_expert_mask must be bidir|m2l|l2m, got {self.two_expert_mask!r}")
        if self.router_temperature <= 0:
            raise ValueError("router_temperature must be > 0")
        if self.router_noise < 0 or self.expert_perturb < 0:
            raise ValueError("router_noise and expert_perturb must be >= 0")
        if self.num_experts != 3 and self.moe:
            raise ValueError("the mobile MoE has exactly 3 experts (shared, locomotion, manipulation)")
        self.loco_dims, self.manip_dims = tuple(self.loco_dims), tuple(self.manip_dims)
        if self.experts_layout == "two":
            self._check_partition()
        for name in ("dim", "ffn_dim", "action_dim", "state_dim", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"ActionConfig.{name} must be >= 1")

    def _check_partition(self) -> None:
        """The two-expert layout splits the action dims between its experts: every dim in exactly one group."""
        loco, manip, n = self.loco_dims, self.manip_dims, self.action_dim
        every = list(loco) + list(manip)
        problems = []
        out = sorted({d for d in every if not 0 <= d < n})
        if out:
            problems.append(f"{out} out of range")
        twice = sorted({d for d in every if every.count(d) > 1})
        if twice:
            problems.append(f"{twice} given more than once")
        missing = sorted(set(range(n)) - set(every))
        if missing:
            problems.append(f"{missing} in neither")
        if not loco or not manip:
            problems.append("each group needs at least one dim")
        if problems:
            raise ValueError(f"the two-expert layout needs action.loco_dims {list(loco)} (locomotion) and "
                             f"action.manip_dims {list(manip)} (manipulation) to partition the action's {n} dims "
                             f"(0..{n - 1}): {'; '.join(problems)}; give both for this robot's action layout, e.g. "
                             f"--set model.action.loco_dims=[...] --set model.action.manip_dims=[...]")


TAP_RULES = ("uniform", "all", "first_last", "last", "middle", "first")


@dataclass
class CoFConfig:
    enabled: bool = True
    style: str = "transformer"  # transformer | mlp | parallel (no chaining: every step reads h_0)
    depth: int = 3  # K
    blocks_per_module: int = 3
    num_taps: int = 4
    tap_rule: str = "uniform"  # see TAP_RULES; or give tap_layers explicitly (1-indexed block outputs)
    tap_layers: tuple[int, ...] | None = None
    weights: tuple[float, ...] = (0.4, 0.2, 0.1)
    lam: float = 0.1
    shift: float = 10.0

    def __post_init__(self):
        if self.style not in ("transformer", "mlp", "parallel"):
            raise ValueError(f"CoF style must be transformer|mlp|parallel, got {self.style!r}")
        if self.tap_rule not in TAP_RULES:
            raise ValueError(f"tap_rule must be one of {TAP_RULES}, got {self.tap_rule!r}")
        if self.depth < 1 or self.blocks_per_module < 1 or self.num_taps < 1:
            raise ValueError("CoF depth, blocks_per_module and num_taps must be >= 1")
        self.weights = tuple(float(w) for w in self.weights)
        if len(self.weights) != self.depth:
            # default decay continues halving, so K=1..4 ablations need no hand-written weights
            base = list(self.weights) or [0.4]
            while len(base) < self.depth:
                base.append(base[-1] / 2)
            self.weights = tuple(base[: self.depth])
        if self.tap_layers is not None:
            self.tap_layers = tuple(int(t) for t in self.tap_layers)


def tap_layers_for(cfg: CoFConfig, num_layers: int) -> tuple[int, ...]:
    """Backbone block outputs (1-indexed) that feed the CoF fusion MLP.

    ``uniform`` with 4 taps on 30 layers gives the paper's (4, 12, 20, 30); on other depths the same
    fractions of depth (rounded, deduplicated, clamped to [1, L]), so the rule generalises to small models.
    """
    L = num_layers
    if cfg.tap_layers is not None:
        taps = cfg.tap_layers
        out = [t for t in taps if not 1 <= t <= L]
        if out:  # explicit layers are the user's: never clamped into another layer
            raise ValueError(f"cof.tap_layers {list(taps)}: {out} outside the backbone's block outputs 1..{L}")
    elif cfg.tap_rule == "all":
        taps = tuple(range(1, L + 1))
    elif cfg.tap_rule == "first_last":
        taps = (1, L)
    elif cfg.tap_rule == "first":
        taps = tuple(range(1, cfg.num_taps + 1))
    elif cfg.tap_rule == "last":
        taps = tuple(range(L - cfg.num_taps + 1, L + 1))
    elif cfg.tap_rule == "middle":
        start = (L - cfg.num_taps) // 2 + 1
        taps = tuple(range(start, start + cfg.num_taps))
    else:  # uniform
        n = cfg.num_taps
        if n == 1:
            taps = (L,)
        else:
            # paper: 4 taps on 30 layers at fractions (4, 12, 20, 30) / 30; other n: evenly spaced ending at L
            fracs = [(4 + 8 * i) / 30 for i in range(n - 1)] if n == 4 else [(i + 1) / n for i in range(n - 1)]
            taps = tuple(max(1, round(f * L)) for f in fracs) + (L,)
    taps = tuple(sorted({min(max(int(t), 1), L) for t in taps}))
    if not taps:
        raise ValueError("no CoF tap layers")
    return taps


@dataclass
class ModelConfig:
    name: str = "custom"
    world: WorldConfig = field(default_factory=WorldConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    cof: CoFConfig = field(default_factory=CoFConfig)
    n_future: int = 3  # future latent frames in a training sample
    action_chunks: int = 1  # action chunks (each `horizon` tokens) denoised per sample
    text_len: int = 512  # context tokens (Wan pads prompts to 512 with zeros)
    latent_hw: tuple[int, int] = (24, 40)  # latent grid of one composited frame (384x640 / 16)
    video_shift: float = 5.0
    action_shift: float = 5.0
    cond_dropout: float = 0.1  # text and proprio dropped together with this probability
    video_loss: bool = True  # False: action-only training (no future-video branch)
    denoise_steps: int = 20
    sample_shift: float = 1.0  # schedule shift of the deployed action sampler (1.0 = uniform Euler steps)
    # scale of the deployed sampler's initial noise: 1.0 samples the learned action distribution; < 1 trades
    # diversity for steadier chunks (0 = the deterministic flow from the origin)
    sample_temperature: float = 1.0
    # What the action head outputs. "velocity": the flow-matching velocity eps - a (the paper). "sample": the
    # clean chunk a itself, trained with MSE on a; the sampler turns it into the same velocity,
    # (x_tau - a_hat) / tau, so the interpolant, the ODE and the deployed Euler loop are unchanged ("x-prediction",
    # Li & He 2025). On small demonstration sets it clones far more precisely (README, quickstart).
    action_pred: str = "velocity"

    def __post_init__(self):
        if self.action_pred not in ("velocity", "sample"):
            raise ValueError(f"action_pred must be 'velocity' or 'sample', got {self.action_pred!r}")
        self.latent_hw = tuple(int(v) for v in self.latent_hw)
        ph, pw = self.world.patch_size[1:]
        if self.latent_hw[0] % ph or self.latent_hw[1] % pw:
            raise ValueError(f"latent_hw {self.latent_hw} must be divisible by the patch {ph}x{pw}")
        if self.n_future < 0 or self.action_chunks < 1 or self.denoise_steps < 1:
            raise ValueError("n_future >= 0, action_chunks >= 1, denoise_steps >= 1 required")
        if self.cof.enabled and self.n_future < self.cof.depth:
            raise ValueError(f"CoF depth K={self.cof.depth} needs n_future >= K, got n_future={self.n_future}")
        if self.cof.enabled and self.cof.style == "transformer" and self.cof.blocks_per_module > self.world.num_layers:
            raise ValueError("CoF blocks_per_module cannot exceed the backbone depth (they are cloned from it)")
        if not 0.0 <= self.cond_dropout < 1.0:
            raise ValueError("cond_dropout must be in [0, 1)")
        if self.sample_temperature < 0:
            raise ValueError("sample_temperature must be >= 0")
        for name in ("video_shift", "action_shift", "sample_shift"):  # tau' = s tau / (1 + (s - 1) tau)
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 (a timestep shift; 1 = none), got {getattr(self, name)}")
        if not self.cof.shift > 0:
            raise ValueError(f"cof.shift must be > 0, got {self.cof.shift}")
        if self.text_len < 0:
            raise ValueError(f"text_len must be >= 0 (context tokens), got {self.text_len}")
        ph, pw = self.world.patch_size[1:]
        need = max(1 + self.n_future, self.latent_hw[0] // ph, self.latent_hw[1] // pw)
        if self.world.rope_max_seq_len < need:
            raise ValueError(f"world.rope_max_seq_len {self.world.rope_max_seq_len} is below the largest position "
                             f"of a sample ({need}: {1 + self.n_future} frames, a {self.latent_hw[0] // ph}x"
                             f"{self.latent_hw[1] // pw} patch grid)")
        tap_layers_for(self.cof, self.world.num_layers)  # validates

    @property
    def tokens_per_frame(self) -> int:
        ph, pw = self.world.patch_size[1:]
        return (self.latent_hw[0] // ph) * (self.latent_hw[1] // pw)

    @property
    def action_tokens(self) -> int:
        return self.action_chunks * self.action.horizon

    def to_dict(self) -> dict:
        return settings.to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return settings.from_dict(cls, d)

    def replace(self, **overrides) -> "ModelConfig":
        """Copy with dotted overrides, e.g. ``replace(**{"cof.enabled": False, "action.moe": False})``."""
        return settings.replace(self, **overrides)


MODEL_PRESETS: settings.Registry[ModelConfig] = settings.Registry("model preset")


@MODEL_PRESETS.register("wan2.2-ti2v-5b")
def _wan5b() -> ModelConfig:
    return ModelConfig(name="wan2.2-ti2v-5b")


@MODEL_PRESETS.register("small")
def _small() -> ModelConfig:
    return ModelConfig(
        name="small",
        world=WorldConfig(num_attention_heads=16, attention_head_dim=64, text_dim=512, freq_dim=256,
                          ffn_dim=4096, num_layers=8),
        action=ActionConfig(dim=256, ffn_dim=1024),
        cof=CoFConfig(blocks_per_module=1),
        n_future=3,
        text_len=64,
        latent_hw=(24, 40),
    )


@MODEL_PRESETS.register("debug")
def _debug() -> ModelConfig:
    return ModelConfig(
        name="debug",
        world=WorldConfig(num_attention_heads=2, attention_head_dim=16, text_dim=32, freq_dim=32, ffn_dim=64,
                          num_layers=4),
        action=ActionConfig(dim=32, ffn_dim=64, state_dim=18),
        cof=CoFConfig(blocks_per_module=1),
        n_future=3,
        text_len=8,
        latent_hw=(4, 8),
        denoise_steps=20,
    )


def get_preset(name: str, **overrides) -> ModelConfig:
    """A fresh model preset (``MODEL_PRESETS``) with dotted overrides."""
    return MODEL_PRESETS.get(name, **overrides)


# Ablation switches of the paper's Tables 2-6, as dotted config overrides.
ABLATIONS: dict[str, dict[str, Any]] = {
    "full": {},
    "wam_only": {"cof.enabled": False, "action.moe": False},
    "cof_no_moe": {"action.moe": False},
    "no_cof": {"cof.enabled": False},
    "parallel_foresight": {"cof.style": "parallel", "action.moe": False},
    "mlp_cof": {"cof.style": "mlp", "action.moe": False},
    "transformer_cof": {"cof.style": "transformer", "action.moe": False},
    "taps_all": {"cof.tap_rule": "all"},
    "taps_first_last": {"cof.tap_rule": "first_last"},
    "taps_last4": {"cof.tap_rule": "last"},
    "taps_middle4": {"cof.tap_rule": "middle"},
    "taps_first4": {"cof.tap_rule": "first"},
    "k1": {"cof.depth": 1},
    "k2": {"cof.depth": 2},
    "k4": {"cof.depth": 4},
    "two_experts_bidir": {"action.experts_layout": "two", "action.two_expert_mask": "bidir", "action.moe": False},
    "two_experts_m2l": {"action.experts_layout": "two", "action.two_expert_mask": "m2l", "action.moe": False},
    "two_experts_l2m": {"action.experts_layout": "two", "action.two_expert_mask": "l2m", "action.moe": False},
}


def apply_ablation(cfg: ModelConfig, name: str) -> ModelConfig:
    if name not in ABLATIONS:
        raise KeyError(f"unknown ablation {name!r}; choose from {sorted(ABLATIONS)}")
    over = dict(ABLATIONS[name])
    if over.get("cof.depth", cfg.cof.depth) > cfg.n_future:
        over["n_future"] = over["cof.depth"]
    return cfg.replace(**over) if over else cfg
