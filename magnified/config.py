"""Typed configuration: one frozen dataclass per component, loaded from TOML with overrides."""
from __future__ import annotations

import argparse
import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from magnified.config_fields import ConfigError, Section, build_section, option as _f  # noqa: F401  (ConfigError: raised here too)

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "default.toml"


@dataclass(frozen=True)
class DataConfig(Section):
    source: str = _f("synthetic", "scene source: synthetic | womd | highway", choices=("synthetic", "womd", "highway"))
    train_glob: str = _f("data/synthetic/train/*", "glob of training scene shards")
    eval_glob: str = _f("data/synthetic/eval/*", "glob of evaluation scene shards")
    train_dir: str = _f("data/synthetic/train", "where make_scenes writes the train split")
    eval_dir: str = _f("data/synthetic/eval", "where make_scenes writes the eval split")
    num_train_scenes: int = _f(2000, "scenes make_scenes writes to the train split", ge=1)
    num_eval_scenes: int = _f(2000, "scenes make_scenes writes to the eval split", ge=1)
    scenes_per_shard: int = _f(250, "scenes per TFRecord shard", ge=1)
    seed: int = _f(0, "generator seed (the eval split uses seed + 1_000_003)", ge=0)
    highway_env: str = _f("highway-v0", "highway-env id when source = highway")
    skip_bad_records: bool = _f(False, "skip and count corrupt TFRecord records instead of failing")


@dataclass(frozen=True)
class RasterConfig(Section):
    raster_px: int = _f(128, "raster side length [px]", ge=8)
    meters_per_px: float = _f(0.5, "raster resolution [m/px]", gt=0)
    history_steps: int = _f(10, "past steps drawn as trails (1 s at 10 Hz)", ge=0)
    ego_forward_fraction: float = _f(0.5, "ego position from the top as a fraction of the height (0.5 = centre)",
                                     ge=0, le=1)
    blackout: bool = _f(False, "replace every raster by zeros (the paper's blackout-image ablation)")


@dataclass(frozen=True)
class PromptConfig(Section):
    style: str = _f("compact", "paper: the paper's full prompt; compact: thinned content for CPU")
    use_route: bool = _f(True, "include the route; false replaces it by a high-level command")
    num_route_points: int = _f(10, "route points in the prompt", ge=0)
    route_interval: int = _f(8, "route point stride along the projected route [points]", ge=1)
    num_past_points: int = _f(5, "past positions/velocities/accelerations in the prompt", ge=0)
    past_stride: int = _f(2, "stride between past points [steps at 10 Hz]", ge=1)
    num_agents: int = _f(4, "nearest valid agents whose current location is listed", ge=0)


@dataclass(frozen=True)
class TrajectoryConfig(Section):
    num_waypoints: int = _f(16, "waypoints the model writes", ge=1)
    output_hz: float = _f(2.0, "rate of the written waypoints [Hz]", gt=0)
    sim_hz: float = _f(10.0, "rate used for metrics and dynamics [Hz]", gt=0)
    max_speed_mps: float = _f(60.0, "a written waypoint farther than this speed allows from the one before "
                                    "(the first: from the ego) ends the plan as implausible [m/s]; 0 = off", ge=0)

    @property
    def horizon_s(self) -> float:
        return self.num_waypoints / self.output_hz


@dataclass(frozen=True)
class TokenizerConfig(Section):
    kind: str = _f("builtin", "builtin (number-aware vocabulary) | hf (a Hugging Face fast tokenizer)")
    hf_path: str = _f("", "directory of a saved Hugging Face tokenizer when kind = hf")


@dataclass(frozen=True)
class ModelConfig(Section):
    backend: str = _f("builtin", "builtin (small PaLI-style model) | hf (Hugging Face vision-language model); "
                                 "a registered backend's name (magnified.policy.registry.BACKENDS)")
    d_model: int = _f(128, "transformer width", ge=1)
    n_heads: int = _f(4, "attention heads", ge=1)
    enc_layers: int = _f(3, "encoder layers over [image tokens; prompt tokens]", ge=1)
    dec_layers: int = _f(3, "decoder layers", ge=1)
    vit_layers: int = _f(2, "ViT layers over image patches", ge=0)
    patch_px: int = _f(32, "ViT patch side [px]", ge=1)
    mlp_ratio: int = _f(4, "MLP hidden width as a multiple of d_model", ge=1)
    dropout: float = _f(0.0, "dropout probability", ge=0, lt=1)
    max_prompt_tokens: int = _f(320, "prompt tokens kept (truncated beyond)", ge=1)
    max_output_tokens: int = _f(120, "maximum generated tokens, EOS included", ge=1)
    hf_model_path: str = _f("", "local directory of a Hugging Face model when backend = hf")
    grammar_constrained: bool = _f(True, "builtin backend: when decoding, mask the tokens that cannot continue a "
                                         "well-formed plan of trajectory.num_waypoints waypoints within "
                                         "trajectory.max_speed_mps; RL's teacher-forced pass uses the same mask")


@dataclass(frozen=True)
class SFTConfig(Section):
    steps: int = _f(1500, "training steps", ge=1)
    batch_size: int = _f(32, "scenes per step", ge=1)
    lr_peak: float = _f(2e-3, "peak learning rate after warm-up", gt=0)
    warmup_steps: int = _f(150, "linear warm-up steps", ge=0)
    decay_scale_steps: int = _f(150, "inverse-sqrt decay: lr = peak * sqrt(scale / step) after warm-up", ge=1)
    weight_decay: float = _f(0.01, "AdamW weight decay", ge=0)
    grad_clip: float = _f(1.0, "gradient-norm clip", gt=0)
    eval_every: int = _f(500, "steps between open-loop evaluations (0 = none)", ge=0)
    eval_scenes: int = _f(64, "held-out scenes per periodic evaluation", ge=0)
    ckpt_every: int = _f(500, "steps between checkpoints", ge=1)
    num_workers: int = _f(0, "data-loading worker processes (0 = in the training process)", ge=0)
    threads: int = _f(2, "CPU threads of the trainer's tensor ops; the weights depend on it (the order of float "
                         "sums), so one seed gives one checkpoint only at a fixed count; 0 = OMP_NUM_THREADS, else "
                         "the cores less the data workers", ge=0)
    ema_decay: float = _f(0.995, "exponential moving average of the weights that SFT evaluates and saves; 0 = off",
                          ge=0, lt=1)
    time_index_jitter: int = _f(0, "random shift of the current time index for augmentation [steps]", ge=0)
    cache_mb: int = _f(1024, "without jitter, each loader worker keeps made examples up to this size [MiB]; 0 = off",
                       ge=0)
    seed: int = _f(0, "training seed", ge=0)


@dataclass(frozen=True)
class RewardConfig(Section):
    w_o: float = _f(0.5, "off-road weight: r_t = -(1-w_o) c_t - w_o I_t", ge=0, le=1)
    level: str = _f("token", "token: each waypoint's reward on its token; sequence: sum on the last token",
                    choices=("token", "sequence"))
    parse_failure_penalty: float = _f(1.0, "penalty per unwritten waypoint (at least one), on the token where "
                                           "parsing failed", ge=0)
    comfort: float = _f(0.0, "weight of the jerk comfort term (off by default)", ge=0)
    progress: float = _f(0.0, "weight of the route-progress term (off by default)", ge=0)
    infeasibility: float = _f(0.0, "weight of the kinematic-infeasibility term (off by default)", ge=0)
    near_edge: float = _f(0.0, "weight of the near-miss cost to road edges: 1 - clearance / near_m per waypoint, "
                               "clipped to [0, 1] (off by default)", ge=0)
    near_agent: float = _f(0.0, "weight of the near-miss cost to other agents' boxes, as near_edge (off)", ge=0)
    near_m: float = _f(1.0, "the near-miss margin [m]: a clearance under it costs, linearly up to 1 at contact", gt=0)
    offroad_depth: float = _f(0.0, "weight of the off-road depth cost: how far the ego box is past a road edge over "
                                   "offroad_depth_m, clipped to [0, 1], per waypoint (off by default)", ge=0)
    offroad_depth_m: float = _f(10.0, "the depth [m] past a road edge at which the off-road depth cost reaches 1",
                                gt=0)
    imitation: float = _f(0.0, "weight of the imitation cost: each waypoint's distance from the logged ego position at "
                               "its step, over imitation_m, clipped to 1 (off by default)", ge=0)
    imitation_m: float = _f(10.0, "the distance [m] from the log at which a waypoint's imitation cost reaches 1", gt=0)
    safety: float = _f(1.0, "multiplies the overlap and off-road weights; 0 leaves only the optional terms (the "
                            "control for them)", ge=0)
    scale: float = _f(1.0, "multiplies every reward and penalty; 0 is the no-reward control (the same update, no "
                           "signal)", ge=0)
    shuffle: bool = _f(False, "the shuffled-reward control: the learner permutes each batch's per-plan token rewards "
                              "across its plans (same scale and baseline, no link between a plan and its reward)")


@dataclass(frozen=True)
class RLConfig(Section):
    steps: int = _f(40, "learner steps", ge=1)
    batch_size: int = _f(64, "rollouts per learner step", ge=1)
    lr_peak: float = _f(8e-5, "peak learning rate", ge=0)
    warmup_frac: float = _f(0.2, "share of steps with linear warm-up, then constant", ge=0, le=1)
    gamma_replan: float = _f(0.9, "closed loop: discount per re-plan of the rest of the drive's cost, which comes "
                                   "back to a plan as its return to go", ge=0, le=1)
    gamma: float = _f(1.0, "per-token discount of the reward-to-go (1: a waypoint's cost reaches every token before "
                           "it)", ge=0, le=1)
    alpha: float = _f(0.7, "KL weight: (1-alpha) pg + alpha KL", ge=0, le=1)
    value_coef: float = _f(0.5, "value-loss coefficient c_v", ge=0)
    value_lr: float = _f(1e-3, "learning rate of the value head, constant from the first step; 0 = the policy's", ge=0)
    kl_estimator: str = _f("exact", "exact (full vocabulary) | k1 | k3", choices=("exact", "k1", "k3"))
    temperature: float = _f(1.0, "sampling temperature of the actors and the learner's log-probs, KL and weights", gt=0)
    importance_clip: float = _f(0.0, "truncate importance weights pi/mu at this value; 0 disables them", ge=0)
    baseline: str = _f("value", "advantage baseline: value (the learned V(s_t), the paper's) | group (leave-one-out "
                                "over the plans of one scene, per waypoint) | group_value (group, and V(s_t) for a plan "
                                "alone in its group: a closed-loop re-plan)", choices=("value", "group", "group_value"))
    advantage_norm: str = _f("batch", "advantage normalisation: batch (whiten over the batch's tokens, the paper's) | "
                                      "none | group (divide by each group's std; needs baseline = group)",
                             choices=("batch", "none", "group"))
    freeze: str = _f("none", "train only the decoder and the value head: none | vision (the ViT is fixed) | encoder (the "
                             "ViT, prompt encoder, token table); the reference shares that pass", choices=("none", "vision", "encoder"))
    pg_tokens: str = _f("all", "tokens the sampled policy gradient acts on: all | integers (not those that start a "
                               "number's fraction, \".13\") | none (rl.counterfactual's term alone); the KL covers "
                               "every token", choices=("all", "integers", "none"))
    counterfactual: float = _f(0.0, "weight of the expected gradient over each waypoint's integer values near the "
                                    "sampled one, priced by the actors (magnified.rl.alternatives); 0 = off", ge=0)
    counterfactual_eta: float = _f(0.0, "rl.counterfactual: 0 = the expected gradient (it vanishes with the policy's "
                                        "mass on a value); > 0 = move each token toward pi * exp(dr / eta) over its "
                                        "alternatives, renormalised (a target, in nats)", ge=0)
    counterfactual_radius: float = _f(4.0, "rl.counterfactual: the alternatives' reach [m] from the sampled value", gt=0)
    counterfactual_axes: str = _f("xy", "rl.counterfactual: integer tokens priced: xy | y (lateral, at the plan's speed)", choices=("xy", "y"))
    counterfactual_tail: bool = _f(False, "rl.counterfactual: each alternative also moves the later waypoints by its "
                                          "offset and is priced by the return to go from its waypoint; false: its own "
                                          "waypoint's cost alone")
    scene_selection: str = _f("uniform", "scenes the actors sample: uniform | informative (mostly scenes whose "
                                         "sampled plans differ in cost, screened as they are sampled; "
                                         "magnified.rl.selection)", choices=("uniform", "informative"))
    uniform_fraction: float = _f(0.25, "scene_selection = informative: share of each batch's scenes still drawn "
                                       "uniformly (they screen new scenes)", ge=0, le=1)
    rescreen_every: int = _f(10, "scene_selection = informative: policy versions after which a pool scene not "
                                 "drawn again leaves the pool", ge=1)
    value_warmup_steps: int = _f(0, "first learner steps that train the value head only, on the init policy's "
                                    "rollouts", ge=0)
    diagnostics_every: int = _f(10, "steps between gradient diagnostics (the halves' policy-gradient cosine; one "
                                    "more backward pass); 0 = off", ge=0)
    grad_clip: float = _f(1.0, "gradient-norm clip", gt=0)
    max_policy_lag: int = _f(4, "drop rollouts more than this many versions old", ge=0)
    sync_every: int = _f(1, "publish weights every N steps", ge=1)
    ckpt_every: int = _f(40, "steps between checkpoints", ge=1)
    ema_decay: float = _f(0.0, "moving average of the weights checkpoints save; 0 = off", ge=0, lt=1)
    sample_average: bool = _f(False, "the actors sample the weight average (rl.ema_decay > 0), not the raw weights")
    queue_size: int = _f(256, "bounded intake queue [rollouts]", ge=1)
    min_actors: int = _f(1, "live actors the learner waits for before its first step", ge=0)
    seed: int = _f(0, "learner seed", ge=0)
    threads: int = _f(1, "CPU threads of the distributed learner's tensor ops: 1 leaves the other cores to actors on "
                         "the same machine (oversubscribed OpenMP threads spin); 0 = OMP_NUM_THREADS, else all cores. "
                         "The serial learner uses all cores", ge=0)

    def check(self) -> None:
        for bad, why in ((self.advantage_norm == "group" and self.baseline != "group", "rl.advantage_norm = group needs rl.baseline = group"),
                         (self.sample_average and self.ema_decay == 0, "rl.sample_average needs rl.ema_decay > 0")):
            if bad:
                raise ConfigError(why)


@dataclass(frozen=True)
class TransportConfig(Section):
    run: str = _f("", "run name R in magnified/R/...; empty: the basename of the learner's --out")
    mode: str = _f("peer", "zenoh session mode: peer | client | router", choices=("peer", "client", "router"))
    listen: list = _f(["tcp/127.0.0.1:7447"], "endpoints the learner listens on")
    connect: list = _f(["tcp/127.0.0.1:7447"], "endpoints actors connect to")
    multicast_scouting: bool = _f(False, "enable zenoh multicast scouting")
    max_message_mb: int = _f(1024, "largest message accepted [MiB]", ge=1)
    tls_root_ca: str = _f("", "TLS root CA certificate (PEM); enables tls/ endpoints")
    tls_cert: str = _f("", "TLS certificate of this process (PEM)")
    tls_key: str = _f("", "TLS private key of this process (PEM)")
    user: str = _f("", "zenoh user for user/password authentication")
    password: str = _f("", "zenoh password for user/password authentication")
    credentials_file: str = _f("", "file of user:password lines a listening session accepts")
    access_control: bool = _f(True, "with credentials_file set: only the learner serves weights, only actors put rollouts")
    learner_user: str = _f("learner", "the one user allowed to serve weights and hold the learner token")
    actor_users: list = _f([], "users allowed to put rollouts (empty: every credentials_file user but the learner)")


@dataclass(frozen=True)
class ActorConfig(Section):
    num_actors: int = _f(2, "actor processes started by python -m actors", ge=1)
    scenes_per_batch: int = _f(8, "scenes sampled per actor iteration", ge=1)
    samples_per_scene: int = _f(2, "plans sampled per scene", ge=1)
    seed: int = _f(0, "base seed; actor i uses seed + i", ge=0)
    connect_timeout_s: float = _f(120.0, "give up waiting for the learner after this long [s]", gt=0)
    mode: str = _f("open_loop", "open_loop: each plan scored against the log (the paper's); closed_loop: each scene "
                                "is driven in the simulator, re-planning every actor.replan_every steps, and every "
                                "plan is scored on what was executed", choices=("open_loop", "closed_loop"))
    agents: str = _f("log", "closed loop: other agents follow the log | idm", choices=("log", "idm"))
    replan_every: int = _f(10, "closed loop: re-planning period [steps at 10 Hz], a multiple of the steps per waypoint",
                           ge=1)
    branching: bool = _f(False, "closed loop on log scenes: fork samples_per_scene plans from the same state at every "
                                "re-plan point of one drive, each continued with the median plan to the horizon "
                                "(a group baseline per re-plan point; sim.branching)")
    median_plans: bool = _f(False, "open loop (closed loop leaves it out): also decode each scene's median plan, the one "
                                   "evaluation scores, and train it by its alternatives (rl.counterfactual > 0)")
    median_imitation: bool = _f(True, "median plans' alternatives priced by reward.imitation too; false: safety terms only")


@dataclass(frozen=True)
class EvalConfig(Section):
    replan_every: int = _f(10, "closed-loop re-planning period K [steps at 10 Hz]", ge=1)
    agents: str = _f("log", "other agents: log | idm", choices=("log", "idm"))
    dynamics: str = _f("waypoint", "ego dynamics: waypoint | bicycle", choices=("waypoint", "bicycle"))
    num_scenes: int = _f(500, "eval scenes (0 = all)", ge=0)
    batch_size: int = _f(64, "scenes planned per policy call", ge=1)
    workers: int = _f(1, "simulation worker processes", ge=1)
    seed: int = _f(0, "evaluation seed", ge=0)
    samples: int = _f(0, "also score this many plans per scene sampled at rl.temperature, open loop (0 = none)", ge=0)
    progress_scale: float = _f(1.0, "a control: each plan driven this share of its path's arc length (1 = off)", gt=0, le=1)
    greedy: bool = _f(True, "decode greedily (false: sample at rl.temperature)")
    median: bool = _f(True, "greedy decoding picks each number at the weighted median of its values, not at its mode (built-in backend, with the grammar)")


@dataclass(frozen=True)
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    raster: RasterConfig = field(default_factory=RasterConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    sft: SFTConfig = field(default_factory=SFTConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    rl: RLConfig = field(default_factory=RLConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# ----------------------------------------------------------------------------- loading


def _parse_value(text: str) -> Any:
    """Parse an override value as a TOML value; bare words are strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(tree: dict, overrides: list[str]) -> dict:
    """Apply `a.b=v` overrides to a nested dict (copying the touched sections)."""
    tree = {k: (dict(v) if isinstance(v, dict) else v) for k, v in tree.items()}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        path, text = item.split("=", 1)
        parts = path.strip().split(".")
        node = tree
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {path!r}: {part!r} is a value, not a section")
        node[parts[-1]] = _parse_value(text.strip())
    return tree


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a TOML config (default: configs/default.toml) and apply `--set` overrides."""
    path = Path(path) if path else DEFAULT_CONFIG
    try:
        with open(path, "rb") as f:
            tree = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: {e}") from None
    tree = apply_overrides(tree, overrides or [])
    return build_section(Config, tree, "")


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def to_toml(cfg: Any) -> str:
    """Serialise a Config to TOML (sections of scalars and lists)."""
    lines: list[str] = []
    for section, values in to_dict(cfg).items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def describe(cls: type = Config, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(key, default, help) for every field, for --help-config."""
    rows = []
    for f in dataclasses.fields(cls):
        typ = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(typ):
            rows += describe(typ, f"{prefix}{f.name}.")
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            rows.append((f"{prefix}{f.name}", default, f.metadata.get("help", "")))
    return rows


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """The --config / --set flags every command takes."""
    parser.add_argument("--config", default=None, help=f"TOML config file (default: {DEFAULT_CONFIG.relative_to(DEFAULT_CONFIG.parent.parent)})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set rl.alpha=0.3 (repeatable)")


def config_from_args(args: argparse.Namespace) -> Config:
    return load_config(args.config, args.overrides)


def rlft_config(ckpt_cfg: Config, cli_cfg: Config) -> Config:
    """Model inputs come from the SFT checkpoint; RL, reward, transport, actors, eval and data from the command."""
    return dataclasses.replace(ckpt_cfg, rl=cli_cfg.rl, reward=cli_cfg.reward, transport=cli_cfg.transport,
                               actor=cli_cfg.actor, eval=cli_cfg.eval, data=cli_cfg.data)
