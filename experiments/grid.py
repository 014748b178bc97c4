"""The paper's grid as data: its SFT and RLFT variants, sweeps, steps and where each cell writes."""
from __future__ import annotations

import dataclasses
from pathlib import Path

from magnified.io.checkpoint import latest_checkpoint

SFT_VARIANTS: dict[str, tuple[str, ...]] = {
    "sft": (),
    "blackout": ("raster.blackout=true",),
    "no_route": ("prompt.use_route=false",),
}
SFT_LABELS = {"sft": "SFT", "blackout": "SFT, blackout images", "no_route": "SFT, without route"}
DEFAULT_RLFT = "w_o=0.5"
NO_REWARD = "no_reward"
SHUFFLED = "shuffled"
CLOSED_LOOP = "closed_loop"
SAMPLED = "sampled"
# The sampled token-level policy gradient (REINFORCE with the leave-one-out baseline), as the default ran it before
# the alternatives replaced it: the cells that study that gradient start from these.
SAMPLED_GRADIENT = ("rl.counterfactual=0", "rl.pg_tokens=all", "actor.median_plans=false", "rl.alpha=0.7",
                    "reward.imitation=0.0", "rl.ema_decay=0.0", "rl.sample_average=false", "rl.lr_peak=8e-5")
RLFT_VARIANTS: dict[str, tuple[str, ...]] = {
    "w_o=0": ("reward.w_o=0.0",),
    "w_o=0.25": ("reward.w_o=0.25",),
    DEFAULT_RLFT: ("reward.w_o=0.5",),
    "w_o=0.75": ("reward.w_o=0.75",),
    "w_o=1": ("reward.w_o=1.0",),
    "alpha=0": ("rl.alpha=0.0",),
    "alpha=0.1": ("rl.alpha=0.1",),
    "alpha=0.5": ("rl.alpha=0.5",),
    "alpha=0.7": ("rl.alpha=0.7",),
    # The default trains through each waypoint's counterfactual alternatives (docs/design.md), which price every
    # waypoint by its own costs: the reward's level matters to the sampled gradient only, so the level ablation
    # runs on it. Sequence level puts the summed cost on the last token; it needs gamma = 1 to reach the others.
    SAMPLED: SAMPLED_GRADIENT,
    "sequence": (*SAMPLED_GRADIENT, "reward.level=sequence", "rl.gamma=1.0"),
    # The control: the default cell's updates with every reward 0. What it changes against SFT is what the
    # update does with no signal.
    NO_REWARD: ("reward.scale=0.0",),
    # The fairer control: the same rewards, each batch's permuted across its plans (the same scale and baseline,
    # no link between a plan and its reward). RLFT must beat it, not only SFT.
    SHUFFLED: ("reward.shuffle=true",),
    # Closed-loop RLFT: the default cell's learner, its actors driving each scene in the simulator (the same
    # steps and batch, so the same rollout budget). Evaluated beside it open loop and closed loop with log
    # and with IDM agents.
    CLOSED_LOOP: ("actor.mode=closed_loop",),
    # The sampled gradient with a little of the alternatives' expected gradient beside it.
    "counterfactual=3": (*(f for f in SAMPLED_GRADIENT if not f.startswith("rl.counterfactual=")),
                         "rl.counterfactual=3"),
}
CLAIM_CELLS = (DEFAULT_RLFT, NO_REWARD, SHUFFLED, CLOSED_LOOP)  # run on several RL seeds per SFT seed (--rl-seeds)
CLOSED_CELLS = (DEFAULT_RLFT, CLOSED_LOOP)  # the RLFT cells evaluated closed loop too
DEFAULT_ALPHA = "0.3"  # configs/default.toml's rl.alpha: the DEFAULT_RLFT cell is the alpha sweep's 0.3
W_O_SWEEP = ("w_o=0", "w_o=0.25", DEFAULT_RLFT, "w_o=0.75", "w_o=1")
ALPHA_SWEEP = ("alpha=0", "alpha=0.1", DEFAULT_RLFT, "alpha=0.5", "alpha=0.7")
LEVEL_SWEEP = (SAMPLED, "sequence")
COUNTERFACTUAL_SWEEP = (SAMPLED, "counterfactual=3", DEFAULT_RLFT)
ABLATION_COLUMNS = (("ade_8s", "ADE@8s [m]"), ("overlap_rate", "Overlap Rate"), ("offroad_rate", "Off-Road Rate"),
                    ("route_progress", "Route Progress"), ("parse_failure_rate", "Parse failures"))
OPEN_LOOP_K = 80  # re-plan period = the 8 s horizon at 10 Hz: the t0 plan is executed, i.e. open loop


@dataclasses.dataclass
class Step:
    """One command of the grid. `out` is its directory; `done` marks it finished; `needs` are step names."""

    name: str
    argv: list[str]
    out: Path
    needs: tuple[str, ...] = ()
    resumable: bool = False
    companion: list[str] | None = None  # a command that runs beside argv (the actors of a distributed RLFT)
    actors: int = 0  # actor processes the companion starts; recorded in DONE for the report

    @property
    def done(self) -> Path:
        return self.out / "DONE"


def sft_dir(root: Path, variant: str, seed: int) -> Path:
    return root / "sft" / f"{variant}_s{seed}"


def rlft_dir(root: Path, variant: str, seed: int, rl_seed: int = 0) -> Path:
    """RLFT cell `variant` from SFT seed `seed`, RL seed `rl_seed` (0 for the ablations, which run one)."""
    return root / "rlft" / f"{variant.replace('=', '')}_s{seed}_r{rl_seed}"


def rl_seed_value(seed: int, rl_seed: int) -> int:
    """rl.seed and actor.seed of RL seed `rl_seed` on SFT seed `seed`: distinct for every pair."""
    return 1000 * seed + rl_seed


def eval_dir(root: Path, name: str, seed: int | None, loop: str, rl_seed: int | None = None) -> Path:
    tag = name.replace("=", "").replace("/", "_")
    if seed is not None:
        tag += f"_s{seed}" + ("" if rl_seed is None else f"_r{rl_seed}")
    return root / "eval" / loop / tag


def final_checkpoint(run: Path) -> Path:
    """The newest checkpoint of a finished run (the run's last step)."""
    ckpt = latest_checkpoint(run)
    if ckpt is None:
        raise FileNotFoundError(f"{run}: no checkpoint; was the run finished?")
    return ckpt
