"""The whole configuration of flip_rl, in one place: one dataclass per section, and the named presets.

Defaults are the ``tiny`` preset (a small CPU, minutes). ``paper`` overrides them with FLIP's settings for a
GPU: the paper's where it states them, else the official FLIP code's, else ours (each labelled there). Every number a module uses comes from here; modules take their section.

    cfg = load_config("tiny", ["action.hidden=128", "env.tasks=[0,1]"])
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

from flip_rl.errors import InputError


@dataclass
class TrainConfig:
    """Optimisation settings shared by every module's training."""

    steps: int = 500
    batch_size: int = 16
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    warmup_steps: int = 0
    lr_schedule: str = "constant"  # after the warmup: constant | cosine (to 0 at the last step)
    log_every: int = 10
    ckpt_every: int = 200
    val_every: int = 0  # 0: validate only at the end
    keep_checkpoints: int = 2
    device: str = "cpu"
    amp_dtype: str | None = None  # none | bf16 | bfloat16 | fp16 | float16 | fp32 (fp16: with a GradScaler)
    tf32: bool = True  # CUDA: TF32 float32 matmuls and convolutions
    compile: bool = False
    compile_backend: str = "inductor"  # torch.compile backend (eager / aot_eager: graph capture only)
    seed: int = 0
    logger: str = "csv"  # csv | tensorboard | wandb | "" (none)


# -- lifetimes -----------------------------------------------------------------------------------------
# Every field of a module config (AutoencoderConfig, ActionConfig, DynamicsConfig, ValueConfig, PolicyConfig)
# has one lifetime, recorded in its dataclass field's metadata ({"lifetime": ...}; unmarked fields are "net"):
#   net    what the network is or what its weights mean (widths, depths, patch sizes, normalisation, the
#          prediction type and noise schedule it was trained with, the inputs it reads): a checkpoint is
#          resumed only with the same ones
#   loss   the training objective: loss weights, loss-only thresholds, the sampling / augmentation the loss
#          sees (free to change on resume, like train)
#   train  the nested TrainConfig, and training-run settings beside it (initial weights, caches, paths of
#          the training inputs)
#   eval   evaluation and acting: validation batches, sample counts, sampling steps / samplers, keys and
#          settings read only when the module is used
# The flat layout (policy.inference_steps=5, the YAML/JSON sections) is unchanged: the lifetime is metadata.
LIFETIMES = ("net", "loss", "train", "eval")


def _lifetime(lifetime: str, default: Any = dataclasses.MISSING, factory: Any = dataclasses.MISSING) -> Any:
    return field(default=default, default_factory=factory, metadata={"lifetime": lifetime})


def _loss(default: Any = dataclasses.MISSING, factory: Any = dataclasses.MISSING) -> Any:
    return _lifetime("loss", default, factory)


def _eval(default: Any = dataclasses.MISSING, factory: Any = dataclasses.MISSING) -> Any:
    return _lifetime("eval", default, factory)


def _run(default: Any = dataclasses.MISSING, factory: Any = dataclasses.MISSING) -> Any:
    """A training-run setting outside TrainConfig (lifetime ``train``)."""
    return _lifetime("train", default, factory)


def _train(**kw: Any) -> Any:
    return _lifetime("train", factory=lambda: TrainConfig(**kw))


@dataclass
class EnvConfig:
    """LIBERO environment construction."""

    suite: str = "libero_10"
    tasks: list[int] = field(default_factory=lambda: [0, 1])
    image_size: int = 64
    views: list[str] = field(default_factory=lambda: ["agentview", "robot0_eye_in_hand"])
    settle_steps: int = 20
    max_episode_steps: int = 600
    antialias: bool = False  # offscreen 4× MSAA: off is ~1.5× faster and needed for exact depth
    # privileged low-dim state: proprio gains LIBERO's object-state vector (each object's pose, and its pose
    # relative to the hand; 14 values per object). A diagnostic baseline: collect, train and act with it on
    object_state: bool = False


@dataclass
class CollectConfig:
    """Scripted-expert demonstration collection."""

    # tiny: 3 demos per task (1 held out); collection + sim annotation are ~40 % of the default run's time
    episodes_per_task: int = 3
    init_state_offset: int = 0
    workers: int = 1
    max_attempts_factor: int = 2  # try at most factor × episodes init states per task
    max_steps: int = 1000  # step limit of one expert episode (LIBERO-10 demos run ~300-700 steps)
    steps_after_finished: int = 20  # end a failing episode this many steps after the expert's plan ended
    frames_per_batch: int = 64  # polling granularity of the TorchRL collector (whole episodes are yielded)
    # exploration noise on the executed expert actions (standard deviation per action dimension, or [s] for
    # the six arm dimensions; the gripper gets none), AR(1)-correlated over steps; the demos keep the
    # expert's clean actions as labels, so they show it correcting its own deviations. [] or [0]: none
    action_noise: list[float] = field(default_factory=list)
    action_noise_correlation: float = 0.9  # AR(1) coefficient per step (0: white noise)
    # fixed: LIBERO's 50 init states per task from init_state_offset on (the ones evaluation uses);
    # random: fresh placements by LIBERO's own sampler, seeded by id (1,000,000 + offset + k), never an
    # evaluation state and as many as asked for
    placements: str = "fixed"
    # "mp": TorchRL's multi-process collectors on this machine; "ray": torchrl's RayCollector, one Ray actor
    # per worker (pip install flip-rl[ray]; joins the cluster of $RAY_ADDRESS, else starts Ray locally)
    backend: str = "mp"


@dataclass
class AnnotateConfig:
    """Flow annotation of demos: query grid, horizon and tracker."""

    grid: int = 8  # grid × grid query points per view
    horizon: int = 8  # L, frames per track (points[:, 0] is the grid)
    tracker: str = "sim"  # sim | opencv | cotracker
    cotracker_path: str | None = None  # local torch.hub dir (with hubconf.py) or a checkpoint file
    cotracker_model: str = "cotracker3_offline"  # hub entry point used with a torch.hub dir
    # sim tracker: a point is occluded when deeper than the rendered depth by more than abs + rel·depth (m)
    depth_tolerance: float = 0.01
    depth_tolerance_rel: float = 0.02
    # opencv tracker: DIS preset, finest pyramid level, forward-backward error threshold abs + rel·|flow| (px)
    opencv_preset: str = "medium"  # ultrafast | fast | medium
    opencv_finest_scale: int = 0
    fb_abs_threshold: float = 1.0
    fb_rel_threshold: float = 0.1


@dataclass
class DataConfig:
    """The annotated-clip store and what the models see of it."""

    store: str = "store"
    hdf5: str | None = None  # a folder of LIBERO HDF5 files to import instead of collecting
    history: int = 2  # h, frames of image history
    language_encoder: str = "minilm"  # minilm | a local sentence-transformers path
    val_episodes_per_task: int = 1


@dataclass
class AutoencoderConfig:
    """Latent autoencoder for the dynamics module (diffusers AutoencoderKL) or raw pixels."""

    kind: str = "kl"  # kl (small AutoencoderKL trained here) | pretrained (local SD/SDXL VAE dir) | pixel
    pretrained_path: str | None = _run(None)  # a diffusers AutoencoderKL folder (kind=pretrained)
    latent_channels: int = 4
    # one entry per resolution level; len - 1 downsamplings (3 levels: 64 px → 16×16 latents)
    block_out_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    layers_per_block: int = 1
    norm_num_groups: int = 16
    mid_attention: bool = False  # the mid-block self-attention of AutoencoderKL
    kl_weight: float = _loss(1e-6)  # β of the KL term (recon is MSE on [-1, 1] pixels)
    scale_batches: int = _run(8)  # batches of frames used to estimate the latent shift/scale (unit variance)
    val_batches: int = _eval(2)
    # short tiny runs: EMA 0.99 (0.999 would still weigh the random init by 0.999^300 ≈ 0.74)
    train: TrainConfig = _train(steps=300, batch_size=16, lr=1e-3, ema_decay=0.99)


@dataclass
class ActionConfig:
    """The flow-generating action module (FlowCVAE and its ablations)."""

    variant: str = "cvae"  # cvae | abs | noaux | diffusion
    hidden: int = 64  # transformer width D
    enc_layers: int = 2  # CVAE posterior encoder depth
    dec_layers: int = 2  # decoder (and diffusion denoiser) depth
    heads: int = 4
    mlp_ratio: float = 4.0
    patch_size: int = 8  # image patches (the h history frames of a view are stacked as channels)
    latent_dim: int = 16  # z
    point_freqs: int = 4  # Fourier frequencies of the query-point coordinates
    max_views: int = 4  # size of the learned view-embedding table
    # flow units: 1 unit = min(H, W) / (2 · flow_gain) pixels (heads, losses and the diffusion sample use it)
    flow_gain: float = 10.0
    # loss weights
    # 1 - cos(d_pred, d_gt) over steps that move more than direction_min_px
    direction_weight: float = _loss(1.0)
    scale_weight: float = _loss(1.0)  # L1 on per-step scales
    ade_weight: float = _loss(1.0)  # mean L2 error of the cumulatively rebuilt flow
    coord_weight: float = _loss(1.0)  # abs variant: L1 on the absolute coordinates
    # relative weight of moving (point, step) pairs in the flow terms (1 = plain means); tiny runs see few
    # moving points per batch and otherwise learn to predict "static" first
    moving_weight: float = _loss(10.0)
    kl_weight: float = _loss(1e-3)
    free_bits: float = _loss(0.0)  # nats per latent dimension below which KL is not penalised (0 = off)
    aux_image_weight: float = _loss(1.0)  # reconstruct history patches from the decoder's image tokens
    # reconstruct absolute flow coordinates from the decoder's query tokens
    aux_flow_weight: float = _loss(1.0)
    direction_min_px: float = _loss(0.1)  # steps shorter than this have no direction target
    # diffusion variant
    diffusion_train_steps: int = 100
    diffusion_inference_steps: int = _eval(10)
    diffusion_scheduler: str = _eval("ddim")  # ddim | ddpm (inference)
    diffusion_beta_schedule: str = "squaredcos_cap_v2"
    # a (point, step) is "moving" when its true step length is >= this (moving_weight and the metrics)
    moving_threshold_px: float = _loss(1.0)
    # evaluation
    val_batches: int = _eval(4)  # held-out batches per validation
    eval_samples: int = _eval(4)  # N of the best-of-N metrics
    # per-step scale the CVAE head starts at (flow units; ~0.06 px at 64 px)
    scale_init_units: float = _run(0.02)
    # EMA 0.99: at a few hundred steps, 0.999 would still be mostly the initial weights
    # lr 1e-3: measured on synthetic clips, 300 steps reach moving ADE 3.4 px vs 5.2 px at 3e-4 (static 6.0)
    train: TrainConfig = _train(steps=400, batch_size=16, lr=1e-3, ema_decay=0.99)


# The paper's action-module sizes (docs/design.md), as ActionConfig overrides: load_config("paper",
# [f"action.{k}={v}" for k, v in ACTION_SIZES["S"].items()]) picks CVAE-S.
ACTION_SIZES: dict[str, dict[str, Any]] = {
    "S": {"enc_layers": 4, "dec_layers": 6, "hidden": 384, "heads": 4, "patch_size": 8, "train.lr": 1e-4},
    "B": {"enc_layers": 6, "dec_layers": 8, "hidden": 768, "heads": 8, "patch_size": 8, "train.lr": 5e-5},
    # The paper lists CVAE-L with 12 heads, which does not divide 1024: 16 heads of 64 here (as DiT-L).
    "L": {"enc_layers": 8, "dec_layers": 12, "hidden": 1024, "heads": 16, "patch_size": 8, "train.lr": 1e-5},
}


@dataclass
class DynamicsConfig:
    """The flow-conditioned latent video DiT (and its ``sc`` / ``noflow`` baselines)."""

    variant: str = "flip"  # flip (flow tokens by cross-attention) | sc (pooled flow in AdaLN) | noflow
    hidden: int = 128  # transformer width D
    depth: int = 4  # blocks, alternating spatial / temporal attention (even: depth/2 of each)
    heads: int = 4
    mlp_ratio: float = 4.0
    patch_size: int = 4  # latent patch (16×16 latents → 4×4 tokens per frame)
    point_freqs: int = 4  # Fourier frequencies of each flow point's coordinates
    max_views: int = 4  # size of the learned view-embedding table
    learn_sigma: bool = False  # DiT's learned (interpolated) variance, trained with the VLB term
    # diffuse future latents minus the last history latent ("copy + change"); the sampler adds it back
    residual: bool = False
    # the last history latent warped by the conditioning flow to each future frame (modules/flow_warp.py):
    # none | condition (extra input channels of the future frames) | residual (also the base: the diffused
    # variable is the future minus the warped latents; excludes residual=true). flip / sc variants only
    flow_warp: str = "none"
    # diffusion
    num_train_timesteps: int = 1000
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "v_prediction"  # epsilon | v_prediction | sample
    # ddim | dpmsolver | ddpm (ancestral; with learn_sigma it samples the learned variance)
    sampler: str = _eval("ddim")
    num_inference_steps: int = _eval(10)
    timestep_spacing: str = _eval("trailing")
    cond_drop_prob: float = _loss(0.1)  # drop flow + language together (classifier-free guidance); 0 = off
    guidance_scale: float = _eval(1.0)  # 1 = no guidance
    # data / evaluation
    autoencoder_ckpt: str | None = _run(None)  # default: <run_dir>/../autoencoder/ckpt (trained if missing)
    cache_latents: bool = _run(True)  # encode every store frame once (CPU); False: encode each batch
    eval_clips: int = _eval(16)  # held-out clips of the eval
    eval_batch: int = _eval(8)
    train: TrainConfig = _train(steps=400, batch_size=8, lr=3e-4, ema_decay=0.99)


# The paper's DiT sizes (docs/design.md), as DynamicsConfig overrides (PRESETS["paper"] uses DiT-B).
DYNAMICS_SIZES: dict[str, dict[str, Any]] = {
    "S": {"depth": 8, "hidden": 384, "heads": 6, "train.lr": 1e-4},
    "B": {"depth": 12, "hidden": 768, "heads": 12, "train.lr": 1e-4},
    "L": {"depth": 16, "hidden": 1024, "heads": 16, "train.lr": 1e-4},
}


@dataclass
class ValueConfig:
    """The LIV value module: V = cos(psi_I(state), psi_L(language)) / (1 - gamma); a state is a clip."""

    clip_length: int = 4  # frames per LIV state (the clip ending at step t); 1 = original frame-level LIV
    gamma: float = 0.98
    view: int = 0  # camera view the value looks at (0 = agentview)
    in_key: list[str] = _eval(factory=lambda: ["pred_future", "pixels"])  # frames B×T×V×3×H×W
    # image encoder psi_I: conv | vit | a name registered with flip_rl.modules.value.register_image_encoder
    encoder: str = "conv"
    conv_channels: list[int] = field(default_factory=lambda: [32, 64, 64, 128])  # one stride-2 stage each
    vit_dim: int = 128
    vit_depth: int = 4
    vit_heads: int = 4
    patch_size: int = 8
    frame_dim: int = 128  # per-frame feature width before clip pooling
    clip_pool: str = "mean"  # last (last frame only) | mean | transformer (over the clip's frames)
    pool_depth: int = 1  # transformer pooling layers
    pool_heads: int = 4
    embed_dim: int = 64  # width of the shared LIV latent (image and language)
    language_hidden: int = 256  # psi_L MLP hidden width
    pretrained_path: str | None = _run(None)  # local .safetensors / .pt state dict for the image encoder
    pretrained_prefix: str = _run("")  # keep only keys with this prefix (stripped) from the pretrained file
    freeze_encoder: bool = False  # train only pooling, projections and psi_L
    # LIV loss (LIV's visionweight / langweight / clipweight; the official FLIP code trains with 1 / 0 / 1)
    image_weight: float = _loss(1.0)  # VIP term with the goal *image* state as goal
    # VIP term with the language latent as goal (LIV's "langweight"); 0 = off, as the official FLIP code;
    # ours at 1 until a measurement says whether it helps
    language_weight: float = _loss(1.0)
    # InfoNCE goal image <-> its language, other tasks' languages as negatives, symmetric; 0 = off. LIV's
    # "clipweight" term; ours: over the batch's distinct instructions and at nce_temperature (LIV: raw
    # cosines, temperature 1, every sample its own class)
    nce_weight: float = _loss(1.0)
    nce_temperature: float = _loss(0.1)  # ours: softmax temperature of the InfoNCE logits (cosines)
    # sub-trajectory sampling. pairing of the adjacent states (s_i, s_i+1):
    #   next_segment: s_i+1 is the clip right after s_i's (clip_length frames on, no shared frame), as the
    #     paper's clip-level LIV;
    #   one_step: s_i+1 is the clip step_stride frames on (overlapping clips); the ablation (with
    #     random_start=false, how the checkpoints without a pairing field were trained)
    pairing: str = _loss("next_segment")
    # True: the sub-trajectory start is uniform up to s_i (the paper's / official FLIP sampler); False: the
    # episode's first state (LIV on robot demos)
    random_start: bool = _loss(True)
    step_stride: int = _loss(1)  # one_step only: frames between s_i and s_i+1
    # random shift augmentation in pixels, the same for a whole sub-trajectory (0 = off)
    aug_shift: int = _loss(4)
    cache_episodes: int = _run(256)  # episodes whose pixels the sampler keeps in memory
    # evaluation
    eval_batch: int = _eval(64)  # states scored per forward pass when drawing value curves
    val_batches: int = _eval(4)  # held-out loss batches per validation
    max_plot_episodes: int = _eval(6)
    # EMA 0.99: with a few hundred steps, 0.999 would leave the averaged weights close to initialisation
    train: TrainConfig = _train(steps=300, batch_size=16, lr=3e-4, ema_decay=0.99)


@dataclass
class PolicyConfig:
    """The plan-conditioned diffusion policy."""

    variant: str = "fv"  # dp (no plan) | f (flow plan) | v (video plan) | fv (both)
    action_horizon: int = 16  # Ta, actions per predicted chunk
    n_action_steps: int = _eval(8)  # actions executed before replanning
    hidden: int = 96  # width of every token
    heads: int = 4
    # unet (Diffusion Policy's 1-D convolutional U-Net over the chunk, FiLM-conditioned on the flattened
    # observation tokens; benchmarks/results/policy_task5.md) | transformer (AdaLN-Zero blocks cross-attending
    # to the context)
    denoiser: str = "unet"
    depth: int = 3  # transformer: AdaLN-Zero denoiser blocks over the action chunk
    unet_channels: list[int] = field(default_factory=lambda: [64, 128, 256])  # unet: width of each level
    unet_cond: int = 256  # unet: width of the FiLM condition vector
    context_depth: int = 1  # transformer layers over the observation + plan tokens
    mlp_ratio: float = 2.0
    image_encoder: str = "patch"  # keypoints (per-view CNN + spatial softmax) | patch (pooled patch tokens)
    # keypoints: output channels of each stage (each halves the image)
    encoder_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    keypoints: int = 32  # keypoints: spatial-softmax heat maps per view
    global_condition: bool = False  # add the flattened observation tokens to the AdaLN condition
    image_patch: int = 8  # patch: patch size of the image encoder's stem
    image_tokens: int = 2  # patch: each image pooled to image_tokens × image_tokens tokens
    # patch: avg (each cell of the grid averaged: position within a cell is lost) | attention (learned
    # queries over all patches with their positions: where an object is reaches the tokens)
    image_pool: str = "avg"
    point_freqs: int = 4  # Fourier frequencies of a flow track's start point
    video_stride: int = 2  # use every n-th frame of the video plan (its last frame always kept)
    use_flow_visibility: bool = False  # planner flows carry no visibility: off keeps train = act inputs
    use_proprio: bool = True
    normalize_proprio: bool = True  # proprio → [-1, 1] by the training rows' per-dimension min/max
    # which proprio values the policy reads ([]: all). The 15 robot values are joints 0-6, fingers 7-8, hand
    # position 9-11 and hand orientation 12-14 as an axis-angle vector, which jumps by ~2π where the angle
    # crosses π (the hand pointing down, as in LIBERO's tasks); 0-11 leaves it out (the joints fix it anyway)
    proprio_indices: list[int] = field(default_factory=list)
    random_shift: int = _loss(4)  # training augmentation: shift history images by up to this many pixels
    train_timesteps: int = 100  # DDPM steps of the training noise schedule
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"  # sample | epsilon | v_prediction (sample learns far faster when tiny)
    inference_steps: int = _eval(8)  # DDIM steps at acting time
    # acting: the last action dimension (the gripper) snaps to the nearest of these levels. robosuite's
    # gripper moves its fingers by the command's sign (-1 opens, +1 closes, 0 holds), so a denoised 0.02
    # would close it where the demos held it; [] keeps the command continuous
    gripper_levels: list[float] = _eval(factory=lambda: [-1.0, 0.0, 1.0])
    # DDIM spacing; trailing starts from pure noise even with 1 step
    timestep_spacing: str = _eval("trailing")
    flow_key: list[str] = field(default_factory=lambda: ["flow", "points"])  # ("plan","flow") when acting
    flow_visible_key: list[str] = field(default_factory=lambda: ["flow", "visible"])
    video_key: list[str] = field(default_factory=lambda: ["future", "pixels"])  # ("plan","video") when acting
    eval_batches: int = _eval(4)  # held-out batches of the offline action-MSE evaluation
    eval_steps_sweep: list[int] = _eval(factory=lambda: [1, 2, 4, 8, 16])  # DDIM steps compared
    # CPU threads while acting (0: torch's default); 1 keeps OpenMP from oversubscribing the cores the
    # simulator runs on (figures in docs/design.md)
    acting_threads: int = _eval(1)
    # the actions of only the first N training episodes of each task (by episode id) train the policy, the
    # others are not sampled (the world model still trains on all of them); 0 = all
    labelled_episodes_per_task: int = _run(0)
    # EMA 0.99: with 0.999 a 400-step run's average would still weigh its random init by 0.999^400 ≈ 0.67
    train: TrainConfig = _train(steps=400, batch_size=16, lr=3e-4, ema_decay=0.99)


# The module config of each FlipConfig section whose fields carry lifetimes (a checkpoint's config record
# keeps a module's section under the same name: {"action": {...}, "shapes": {...}}).
MODULE_CONFIGS: dict[str, type] = {
    "autoencoder": AutoencoderConfig,
    "action": ActionConfig,
    "dynamics": DynamicsConfig,
    "value": ValueConfig,
    "policy": PolicyConfig,
}


def lifetime(cls: type, name: str) -> str:
    """The lifetime (one of :data:`LIFETIMES`) of field ``name`` of module config class ``cls``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise ConfigError(f"{cls.__name__} has no field {name!r}")
    return fields[name].metadata.get("lifetime", "net")


def lifetime_fields(cls: type, which: str) -> tuple[str, ...]:
    """The fields of ``cls`` of lifetime ``which`` (``"net"``, ``"loss"``, ``"train"`` or ``"eval"``), in
    declaration order."""
    if which not in LIFETIMES:
        raise ConfigError(f"unknown lifetime {which!r}; expected one of {LIFETIMES}")
    return tuple(f.name for f in dataclasses.fields(cls) if lifetime(cls, f.name) == which)


def section(cfg: Any, which: str) -> dict[str, Any]:
    """The fields of module config ``cfg`` of lifetime ``which``, as a plain dict:
    ``section(cfg.action, "net")`` is what a resume compares."""
    names = set(lifetime_fields(type(cfg), which))
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k in names}


def net_record(record: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's config record with every module section (``"action"``, ``"policy"``, ...: the keys of
    :data:`MODULE_CONFIGS`) cut to its ``net`` fields; the other entries (shapes, dims, the autoencoder
    architecture) as they are. Keys a section holds that its config class no longer has are kept, so they
    still differ; ``loss`` / ``train`` / ``eval`` fields, stored by older records or not, are dropped. What a
    resume or a checkpoint load compares (``flip_rl.checkpoint.load_checkpoint``'s default view)."""
    out = dict(record)
    for name, cls in MODULE_CONFIGS.items():
        if isinstance(record.get(name), Mapping):
            known = {f.name for f in dataclasses.fields(cls)}
            out[name] = {k: v for k, v in record[name].items() if k not in known or lifetime(cls, k) == "net"}
    return out


@dataclass
class PlannerConfig:
    """Beam-search planning (FLIP Algorithm 1). Sources: "official" = the official FLIP code's planner
    (scripts/hill_climbing.py of HeegerGao/FLIP), "ours" = chosen here."""

    beams: int = 2  # B, official (its planning_beam)
    candidates: int = 2  # A flows proposed per beam and step, official (its action_candidates)
    # planning steps (each L frames) per acting call; the policy uses the first L frames of the plan. Ours:
    # one step keeps a tiny closed-loop episode to ~2 CPU minutes (the official code plans offline only)
    steps: int = 1
    # every this many steps the lowest-return beam is overwritten by the highest; official (its replace_time)
    replace_every: int = 4
    # plans are scored by their discounted return sum_t gamma^t V(clip_t): the paper maximises a discounted
    # return; 0.98 is ours (the value's gamma). The official planner sums the values undiscounted
    gamma: float = 0.98
    use_value: bool = True  # False: FLIP-NV (candidates and the final beam picked at random)
    # dynamics sampling steps while planning; ours (plan PSNR 21.2 dB at DDIM 5 vs 21.1 at 10:
    # benchmarks/results/planner_libero.md). The official planner: ancestral DDPM, 500 steps
    num_inference_steps: int = 5
    sampler: str = "ddim"  # ddim | dpmsolver | ddpm (ancestral, as the official FLIP planner); ours: ddim
    seed: int = 0  # base of the per-candidate seeds (batched and loop planners draw identical noise)
    lazy_decode: bool = (
        True  # decode only the frames the value reads for all candidates, full clips of kept ones
    )
    amp_dtype: str = "none"  # none | bf16 | fp16: autocast of the module calls (bf16 is for GPUs)
    compile: bool = False  # torch.compile the modules' networks
    # long-horizon eval: cap on planning steps per demo (× L frames); ours for tiny (the official planner
    # plans 30 steps, its planning_horizon)
    max_plan_steps: int = 8
    video_fps: int = 8  # long-horizon eval: mp4 frame rate


@dataclass
class EvalConfig:
    """Closed-loop evaluation in LIBERO."""

    episodes_per_task: int = 1  # tiny: one closed-loop episode per task (~2-5 CPU minutes each)
    init_state_offset: int = 40  # evaluate on init states the demos did not use
    # step limit of one closed-loop episode (0: env.max_episode_steps). Tiny: the experts need ~280-300
    # steps on tasks 0/1, and each 8 steps cost a planning call, so 400 keeps an episode to minutes on a CPU
    max_episode_steps: int = 400
    video: bool = True
    plan_episodes: int = 2  # held-out demos of the long-horizon generation eval (`flip-rl long-horizon`)
    # env worker processes of the closed loop (1: episodes one after another in this process; N: N LIBERO
    # envs stepped at once, the agent batched over them; outcomes do not depend on it)
    workers: int = 1
    # where the f / v / fv policies' plans come from: "world_model" (the beam-search planner over the run's
    # world model) or "oracle" (the scripted expert's continuation in a shadow simulator, exact tracks and
    # frames: flip_rl.planners.oracle; needs workers = 1)
    planner: str = "world_model"
    # which scripted expert continues from the current state in an oracle plan: "restart" (a fresh expert
    # there, its skills resuming from what the scene shows: a held object is carried on, a placed one
    # skipped) or "lockstep" (the expert of the episode's first state, replayed to the current state:
    # its phase follows its own schedule, not the policy's progress). flip_rl/planners/oracle.py
    oracle_continuation: str = "restart"
    # True lets the closed loop start from init states the training demos were collected from (refused
    # otherwise: flip_rl/evaluation/train_states.py); for diagnostics only, such as dp on its own training
    # states ("train-state dp")
    allow_train_states: bool = False
    # which env steps render the cameras: "agent" (only the frames the agent reads: those of its planning
    # steps and the h - 1 before each; the others' pixels are marked not rendered; the same actions and
    # outcomes as "every_step", 4× fewer renders at h = 2, n_action_steps = 8) or "every_step". With
    # "agent", episode videos show the planning steps only (one frame per chunk, played in real time)
    render: str = "agent"
    # True: at each planning call of an agent acting on world-model plans, the oracle planner (the scripted
    # expert's continuation, as eval.planner = "oracle") plans too without acting, and the episode records
    # the world-model plan's error against it (flow ADE px, video PSNR) and its video shows both plans
    # (flip_rl/evaluation/plan_compare.py). Needs workers = 1 and a PlanExpert task; the ladder applies it to
    # its world-model (flip_*) rows only. Outcomes do not depend on it
    compare_oracle: bool = False


@dataclass
class LadderConfig:
    """The acting ladder (flip_rl.evaluation.ladder): which rows, how many closed-loop episodes per task."""

    # row names of flip_rl.evaluation.ladder_rows.LADDER_ROWS (evaluated in the ladder's order)
    rows: list[str] = field(
        default_factory=lambda: ["expert", "dp", "train_state_dp", "oracle_fv", "flip_fv", "flip_nv_fv"]
    )
    episodes_per_task: int = 20  # per row and task: a Wilson 95 % interval of about ±20 points at 50 %


@dataclass
class FlipConfig:
    """Every setting of a flip_rl run."""

    preset: str = "tiny"
    run_dir: str = "runs/tiny"
    seed: int = 0
    device: str = "cpu"
    # torch intra-op CPU threads (0: torch's default, one per core); 1 on the CPU presets, where jobs share
    # the cores (figures in docs/design.md)
    threads: int = 1
    env: EnvConfig = field(default_factory=EnvConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    annotate: AnnotateConfig = field(default_factory=AnnotateConfig)
    data: DataConfig = field(default_factory=DataConfig)
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    value: ValueConfig = field(default_factory=ValueConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    ladder: LadderConfig = field(default_factory=LadderConfig)


# Named presets: overrides of the dataclass defaults (which are ``tiny``).
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {},
    # The largest settings measured to fit about an hour of a 2-core CPU when data, world model, three
    # policies and their closed-loop evaluation run in two lanes (benchmarks/closed_loop_large.py): 16 demos
    # per task, 3-20x the tiny training steps (the world model trains at 2-6 steps/s here; the policy at ~14
    # with the transformer denoiser that was measured so, ~5 with today's U-Net, so its three policies now
    # take ~80 min of one lane), EMA 0.995-0.999 (horizons of 200-1000 steps), 4 closed-loop episodes per task
    "cpu_hour": {
        "run_dir": "runs/cpu_hour",
        "collect": {"episodes_per_task": 16},
        "autoencoder": {"train": {"steps": 1500, "ema_decay": 0.995}},
        "action": {"train": {"steps": 3000, "ema_decay": 0.995}},
        "dynamics": {"train": {"steps": 2000, "ema_decay": 0.995}},
        "value": {"train": {"steps": 1000, "ema_decay": 0.995}},
        # the policy setting measured on task 5 (8,000 steps at EMA 0.99: benchmarks/results/policy_task5.md)
        "policy": {"train": {"steps": 8000, "ema_decay": 0.99}},
        "eval": {"episodes_per_task": 4},
    },
    # The acting ladder on LIBERO-10 task 5 (book into the caddy) on two CPU cores, resumable stage by stage
    # and episode by episode: `python recipes/flip_libero.py preset=ladder_task5` runs every stage and the
    # ladder (the recipe's PRESET_STAGES). As LIBERO and the paper do: 50 demos from random placements for
    # the world model, the policy on the actions of the first 10, evaluation on LIBERO's fixed init states
    # 0-19. Budgets: the world model's are cpu_hour's; the policy's is the one measured on task 5 (8,000
    # steps: benchmarks/results/policy_task5.md); 300 env steps per episode (the expert needs 128-158)
    "ladder_task5": {
        "run_dir": "runs/ladder_task5",
        "env": {"tasks": [5]},
        "collect": {"episodes_per_task": 50, "placements": "random"},
        "autoencoder": {"train": {"steps": 1500, "ema_decay": 0.995}},
        "action": {"train": {"steps": 3000, "ema_decay": 0.995}},
        "dynamics": {"train": {"steps": 2000, "ema_decay": 0.995}},
        "value": {"train": {"steps": 1000, "ema_decay": 0.995}},
        "policy": {"labelled_episodes_per_task": 10, "train": {"steps": 8000, "ema_decay": 0.99}},
        "eval": {"episodes_per_task": 20, "init_state_offset": 0, "max_episode_steps": 300, "workers": 2},
        "ladder": {
            "rows": ["expert", "dp", "train_state_dp", "oracle_fv", "flip_fv", "flip_nv_fv"],
            "episodes_per_task": 20,
        },
    },
    # FLIP on LIBERO-10 for a GPU. Sources of each setting: "paper" = the FLIP paper (ICLR 2025; its model
    # tables as in docs/design.md), "official" = the official FLIP code (HeegerGao/FLIP: config/libero_10/*,
    # liv/cfgs/*, scripts/hill_climbing.py), "ours" = chosen here. Where the paper is silent and our choice
    # would contradict the official code, the official value is used.
    "paper": {
        "run_dir": "runs/paper",
        "device": "cuda",
        "threads": 0,
        # official: 128 px, all ten LIBERO-10 tasks
        "env": {"image_size": 128, "tasks": list(range(10))},
        # LIBERO-10 ships 50 demos per task (the official data), recorded from placements of LIBERO's own
        # sampler, not its 50 fixed init states (which evaluation uses): random placements, as LIBERO's
        "collect": {"episodes_per_task": 50, "placements": "random"},
        # official: 529 = 23 × 23 query points, 16-frame tracks (flow horizon L)
        "annotate": {"grid": 23, "horizon": 16},
        # official: the action module's 16-frame history (its dynamics module reads the last 4 frames only)
        "data": {"history": 16},
        # the Stable Diffusion VAE's layout (the official code fine-tunes the pretrained sd-vae-ft-ema decoder:
        # autoencoder.kind=pretrained); training here from scratch, steps / batch / EMA ours, lr 1e-4 official
        "autoencoder": {
            "block_out_channels": [128, 256, 512, 512],
            "layers_per_block": 2,
            "norm_num_groups": 32,
            "mid_attention": True,
            "train": {"steps": 50000, "batch_size": 32, "lr": 1e-4, "ema_decay": 0.999, "device": "cuda"},
        },
        # CVAE-B: sizes and lr 5e-5 paper (the official LIBERO-10 config also uses CVAE-B, at lr 2e-5);
        # CVAE-S / CVAE-L are in ACTION_SIZES; select one with e.g. action.hidden=384 ... overrides.
        # latent_dim, point_freqs, moving_weight: ours
        "action": {
            "hidden": 768,
            "enc_layers": 6,
            "dec_layers": 8,
            "heads": 8,
            "patch_size": 8,
            "latent_dim": 64,
            "point_freqs": 8,
            "moving_weight": 1.0,
            # batch 128: official (its LIBERO-10 CVAE config: global batch 128, over 2 GPUs there);
            # 100,000 steps: ours (the official script loops over epochs with no step limit), which
            # leaves EMA 0.999 a horizon of 1,000 steps
            "train": {"steps": 100000, "batch_size": 128, "lr": 5e-5, "device": "cuda", "ema_decay": 0.999},
        },
        # DiT-B (DYNAMICS_SIZES["B"]): official (its LIBERO-10 config: DynamicsModel-B, patch 2, learned
        # sigma, lr 1e-4, global batch 16); steps, EMA, cache_latents ours; num_inference_steps (held-out
        # eval samples) ours: DDIM 25 (the official eval samples over 300 diffusion steps)
        "dynamics": {
            "depth": 12,
            "hidden": 768,
            "heads": 12,
            "patch_size": 2,
            "learn_sigma": True,
            "num_inference_steps": 25,
            "cache_latents": True,  # ours: 1.1 GiB of latents at 150k frames; encoding was ~86 % of a step
            "train": {"steps": 200000, "batch_size": 16, "lr": 1e-4, "ema_decay": 0.9999, "device": "cuda"},
        },
        # LIV: gamma 0.98, no language-VIP term (langweight 0), the InfoNCE on raw cosines (temperature 1),
        # batch 128, 50,000 steps: official (it fine-tunes the pretrained LIV ResNet-50 at lr 1e-5); the conv
        # encoder trained from scratch, its widths, lr 1e-4 and EMA: ours; clip-level states (clip_length 4,
        # the official sampler's segment length) and next-segment pairs: paper
        "value": {
            "conv_channels": [64, 128, 256, 256],
            "frame_dim": 512,
            "embed_dim": 256,
            "language_hidden": 512,
            "language_weight": 0.0,
            "nce_temperature": 1.0,
            "train": {"steps": 50000, "batch_size": 128, "lr": 1e-4, "ema_decay": 0.999, "device": "cuda"},
        },
        # ours, all of it but labelled_episodes_per_task (the official code has no low-level policy)
        "policy": {
            "hidden": 256,
            "heads": 4,
            "depth": 8,
            "context_depth": 2,
            "mlp_ratio": 4.0,
            "image_patch": 8,
            "image_tokens": 4,
            "unet_channels": [256, 512, 1024],  # Diffusion Policy's U-Net widths (Chi et al.)
            "unet_cond": 512,
            "video_stride": 1,
            "random_shift": 8,
            "train_timesteps": 100,
            "inference_steps": 16,  # DDIM steps vs action MSE: benchmarks/results/policy.md
            # paper: the world model trains on all demos as action-free videos, the policy on the actions
            # of 10 demos per task
            "labelled_episodes_per_task": 10,
            "train": {
                "steps": 100000,
                "batch_size": 64,
                "lr": 1e-4,
                "warmup_steps": 500,
                "ema_decay": 0.9999,
            },
        },
        # B = A = 2, replace every 4 steps (the PlannerConfig defaults) and 30 steps of long-horizon plan:
        # official. Ours: 8 steps per closed-loop acting call, DDIM 25 (the official planner: ancestral DDPM
        # over 500 steps, planner.sampler=ddpm planner.num_inference_steps=500), bf16
        "planner": {
            "steps": 8,
            "num_inference_steps": 25,
            "amp_dtype": "bf16",
            "max_plan_steps": 30,
        },
        # ours: 50 episodes per task on LIBERO's own 50 fixed init states (0-49, which no demo starts from:
        # collect.placements=random), the env's step limit
        "eval": {"episodes_per_task": 50, "init_state_offset": 0, "max_episode_steps": 0},
    },
}


class ConfigError(InputError):
    """An unknown preset, an unknown key, or a value of the wrong type."""


def load_config(preset: str = "tiny", overrides: list[str] | None = None) -> FlipConfig:
    """Build a :class:`FlipConfig` from a preset name and ``key=value`` overrides (Hydra/OmegaConf dotlist)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    base = OmegaConf.structured(FlipConfig)
    try:
        merged = OmegaConf.merge(base, PRESETS[preset], {"preset": preset})
        if overrides:
            bad = [o for o in overrides if "=" not in o]
            if bad:
                raise ConfigError(f"override {bad[0]!r} is not of the form key=value")
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist(list(overrides)))
    except (ConfigAttributeError, ConfigKeyError) as e:
        raise ConfigError(f"unknown config key: {e.full_key!r} (see flip_rl/config.py)") from None
    except ValidationError as e:
        raise ConfigError(f"bad value for {e.full_key!r}: {str(e.msg).splitlines()[0]}") from None
    return OmegaConf.to_object(merged)


def apply_threads(cfg: FlipConfig) -> None:
    """Set torch's intra-op thread count from ``cfg.threads`` (a no-op at 0 or off the CPU)."""
    import torch  # here only: reading and checking configs loads no torch (~1.5 s)

    if cfg.threads > 0 and str(cfg.device).startswith("cpu"):
        torch.set_num_threads(cfg.threads)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass config as a plain (JSON-able) dict."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (section) dataclass from a dict, ignoring nothing: unknown keys raise :class:`ConfigError`."""
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), data))
    except (ConfigAttributeError, ConfigKeyError) as e:
        raise ConfigError(f"unknown config key for {cls.__name__}: {e.full_key!r}") from None
