"""The whole configuration of flip_rl, in one place: one dataclass per section, and the named presets.

Defaults are the ``tiny`` preset (a 2-core CPU, minutes). ``paper`` overrides them with FLIP's settings
(DESIGN.md) for a GPU. Every number a module uses comes from here; modules take their section.

    cfg = load_config("tiny", ["action.hidden=128", "env.tasks=[0,1]"])
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

from flip_rl.errors import InputError
from flip_rl.trainers.trainer import TrainConfig


def _train(**kw: Any) -> Any:
    return field(default_factory=lambda: TrainConfig(**kw))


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


@dataclass
class CollectConfig:
    """Scripted-expert demonstration collection."""

    episodes_per_task: int = 4
    init_state_offset: int = 0
    workers: int = 1
    max_attempts_factor: int = 2  # try at most factor × episodes init states per task


@dataclass
class AnnotateConfig:
    """Flow annotation of demos: query grid, horizon and tracker."""

    grid: int = 8  # grid × grid query points per view
    horizon: int = 8  # L, frames per track (points[:, 0] is the grid)
    tracker: str = "sim"  # sim | opencv | cotracker
    cotracker_path: str | None = None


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

    kind: str = "kl"  # kl | pixel | pretrained
    pretrained_path: str | None = None
    latent_channels: int = 4
    block_out_channels: list[int] = field(default_factory=lambda: [32, 64])
    layers_per_block: int = 1
    train: TrainConfig = _train(steps=300, batch_size=32, lr=3e-4)


@dataclass
class ActionConfig:
    """The flow-generating action module (FlowCVAE and its ablations)."""

    variant: str = "cvae"  # cvae | abs | noaux | diffusion
    train: TrainConfig = _train(steps=400, batch_size=16, lr=3e-4)


@dataclass
class DynamicsConfig:
    """The flow-conditioned latent video DiT."""

    variant: str = "flip"  # flip | sc | noflow
    train: TrainConfig = _train(steps=400, batch_size=8, lr=3e-4)


@dataclass
class ValueConfig:
    """The LIV value module."""

    clip_length: int = 4  # frames per LIV state; 1 = original frame-level LIV
    gamma: float = 0.98
    train: TrainConfig = _train(steps=300, batch_size=16, lr=3e-4)


@dataclass
class PolicyConfig:
    """The plan-conditioned diffusion policy."""

    variant: str = "fv"  # dp | f | v | fv
    action_horizon: int = 16
    n_action_steps: int = 8
    train: TrainConfig = _train(steps=400, batch_size=16, lr=3e-4)


@dataclass
class PlannerConfig:
    """Beam-search planning (FLIP Algorithm 1)."""

    beams: int = 2
    candidates: int = 2
    steps: int = 2
    replace_every: int = 1  # every this many steps the lowest-return beam is overwritten by the highest
    gamma: float = 0.98  # plans are scored by their discounted return sum_t gamma^t V(clip_t)
    use_value: bool = True  # False: FLIP-NV (candidates and the final beam picked at random)
    num_inference_steps: int = 10  # DDIM steps of the dynamics module while planning
    seed: int = 0  # base of the per-candidate seeds (batched and loop planners draw identical noise)
    amp_dtype: str = "none"  # none | bf16 | fp16: autocast of the module calls (bf16 is for GPUs)
    compile: bool = False  # torch.compile the modules' networks
    max_plan_steps: int = 64  # long-horizon eval: cap on planning steps per demo
    video_fps: int = 8  # long-horizon eval: mp4 frame rate


@dataclass
class EvalConfig:
    """Closed-loop evaluation in LIBERO."""

    episodes_per_task: int = 2
    init_state_offset: int = 40  # evaluate on init states the demos did not use
    video: bool = True


@dataclass
class FlipConfig:
    """Every setting of a flip_rl run."""

    preset: str = "tiny"
    run_dir: str = "runs/tiny"
    seed: int = 0
    device: str = "cpu"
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


# Named presets: overrides of the dataclass defaults (which are ``tiny``).
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {},
    "paper": {
        "run_dir": "runs/paper",
        "device": "cuda",
        "env": {"image_size": 128, "tasks": list(range(10))},
        "collect": {"episodes_per_task": 50},
        "annotate": {"grid": 23, "horizon": 16},
        "data": {"history": 16},
        "autoencoder": {"block_out_channels": [128, 256, 512, 512], "layers_per_block": 2},
        "action": {},
        "dynamics": {},
        "value": {},
        "policy": {},
        "planner": {"beams": 4, "candidates": 4, "steps": 8, "num_inference_steps": 25, "amp_dtype": "bf16"},
        "eval": {"episodes_per_task": 50, "init_state_offset": 0},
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
        raise ConfigError(f"bad value for {e.full_key!r}: {e.msg}") from None
    return OmegaConf.to_object(merged)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass config as a plain (JSON-able) dict."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (section) dataclass from a dict, ignoring nothing: unknown keys raise :class:`ConfigError`."""
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), data))
    except (ConfigAttributeError, ConfigKeyError) as e:
        raise ConfigError(f"unknown config key for {cls.__name__}: {e.full_key!r}") from None
