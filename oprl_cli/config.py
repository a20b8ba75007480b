"""Run configuration: frozen dataclasses, their validation with one-line messages, config hashes, and
a run's config from `--set` items and its `config.toml` (the generic TOML <-> dataclass machinery is
`oprl_cli.settings_io`'s; the reward schemes' settings are `oprl_cli.config_scheme`'s, re-exported here). Every setting's path is the dotted field path of `RunConfig`
(e.g. `dqn.batch_size`, `scheme.oprl.capacity`). Resolving a run's settings from experiments.toml,
budgets and overrides is experiments.py's; this module imports no env construction (registry.py)."""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from envs.delivery import ChargingDeliveryEnv
from envs.delivery import check_settings as delivery_check
from envs.doom.scenario import Scenario
from envs.mo import is_mo
from oprl_cli.config_scheme import CLAUSES as CLAUSES  # the schemes' settings (config_scheme.py), re-exported
from oprl_cli.config_scheme import CNNS as CNNS
from oprl_cli.config_scheme import OPTIMIZERS as OPTIMIZERS
from oprl_cli.config_scheme import OPRLConfig as OPRLConfig
from oprl_cli.config_scheme import SchemeConfig as SchemeConfig
from oprl_cli.settings_io import ConfigError as ConfigError  # the package's config error, re-exported
from oprl_cli.settings_io import build, field_paths, flatten, merge, nest, plain, require, unknown_key

HASH_VERSION = 1
"""Part of every config hash (see RunConfig.config_hash)."""
_OPERATIONAL = ("checkpoint.", "torch_threads", "channels_last", "double_buffer", "grid")
"""Settings that change how a run is executed or labelled, not what it computes: left out of the config hash."""
HASH_BASELINE: dict[str, Any] = json.loads(Path(__file__).with_name("hash_baseline.json").read_text())
"""The value each setting is hashed against (RunConfig.config_hash): the dataclass defaults as they were
when hashing began, plus every setting added since at the value that reproduces the behaviour before it.
Never edit a value here: a default changed in the dataclasses then changes the hash of every run that
takes the new default, while the runs made under the old one keep theirs. A new setting must be added
here with its old-behaviour value (tests/test_config.py refuses a setting missing from this file)."""
ENV_NAMES = ("delivery", "doom")
"""oprl's own envs; besides them, `mo:<gymnasium id>` names any MO-Gymnasium-style env (envs/mo.py)."""
ENV_CHOICES = "delivery, doom, mo:<gymnasium id>"
TICKING_ENVS = ("delivery",)
"""The envs whose steps report `info["ticks"]` (tests check each env): `discount_ticks` changes nothing
for the others, so their runs do not read it (RunConfig.unused)."""


def known_env(env: str) -> bool:
    """One of oprl's own envs, or `mo:<gymnasium id>`."""
    return env in ENV_NAMES or is_mo(env)


LEARNER_NAMES = ("dqn", "a2c")
_DELIVERY = inspect.signature(ChargingDeliveryEnv.__init__).parameters
"""The charging & delivery game's constructor parameters: DeliveryConfig's defaults."""


@dataclass(frozen=True)
class DeliveryConfig:
    """Constructor settings of the charging & delivery game (`envs/delivery.py`). The defaults (the paper's
    game) and the rules a setting must follow are the env's own, read from its constructor and its
    `check_settings`: defined once, there."""

    size: int = _DELIVERY["size"].default
    """Grid side."""
    station: tuple[int, ...] = _DELIVERY["station"].default
    """Charging station cell (row, col); row 0 is the top."""
    start: tuple[int, ...] = _DELIVERY["start"].default
    """Agent's start cell."""
    packages: tuple[tuple[int, ...], ...] = _DELIVERY["packages"].default
    """Package cells in order of appearance (Appendix C-A)."""
    capacity: int = _DELIVERY["capacity"].default
    """Battery capacity (starts full)."""
    charge_amount: int = _DELIVERY["charge_amount"].default
    """Battery units per charge."""
    charge_ticks: int = _DELIVERY["charge_ticks"].default
    """Extra ticks a charge takes."""
    max_ticks: int = _DELIVERY["max_ticks"].default
    """Ticks before truncation."""
    tight_bounds: bool = _DELIVERY["tight_bounds"].default
    """The observation space bounds the charges feature by the most charges an episode can hold,
    ceil(max_ticks / (1 + charge_ticks)) = 17, so the networks' [0, 1] input scaling spans it (False:
    by max_ticks, as before, which squeezed it into [0, 0.17])."""

    def validate(self, path: str) -> None:
        settings = dataclasses.asdict(self)
        settings.pop("tight_bounds")
        try:
            delivery_check(**settings)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class DoomConfig:
    """Constructor settings of `oprl/DoomDefendLineAcid-v0` (`envs/doom/`); defaults = Sec. VI-A.2 + ours."""

    scenario: Scenario = field(default_factory=Scenario)
    """The scenario's rules (`envs/doom/scenario.py`, one field per rule)."""
    screen_size: int = 84
    """Side of the square grayscale observation."""

    def validate(self, path: str) -> None:
        require(8 <= self.screen_size <= 480, f"{path}.screen_size", f"must be in 8..480, got {self.screen_size}")


@dataclass(frozen=True)
class MOConfig:
    """Settings of an `mo:<gymnasium id>` env (`envs/mo.py`)."""

    main: str = "0"
    """The main objective: a name the env declares (else obj0..objN) or an index; the others are auxiliaries."""
    max_episode_steps: int = 0
    """Time limit (0 = the env's registered one, or 1,000 when it has none)."""

    def validate(self, path: str) -> None:
        require(self.max_episode_steps >= 0, f"{path}.max_episode_steps", "must be >= 0")


@dataclass(frozen=True)
class A2CConfig:
    """Advantage actor-critic (Sec. VI-C.1, Appendix C-B): CNN + game features + LSTM, n-step returns."""

    learning_rate: float = 7e-4
    """RMSprop step size (SB3's A2C default)."""
    n_steps: int = 5
    """Vector steps per rollout: the n of the n-step returns and the LSTM's truncated-BPTT length (the paper
    does not say; SB3's default). 20 ran faster (1,687 vs 1,468 env steps/s, 16 envs, 2 workers) but made
    4x fewer updates per env step, and its value function had not started to fit after 150k-500k steps
    (explained variance ~0) where n = 5's reached ~0.5."""
    ent_coef: float = 0.01
    """Entropy bonus."""
    vf_coef: float = 0.5
    """Value-loss weight."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip."""
    cnn: str = "small"
    """Screen encoder: small (2 conv layers) or nature (3); see `learners/networks.py`."""
    lstm_hidden: int = 128
    """LSTM units (Appendix C-B: the CNN's output feeds an LSTM)."""

    def validate(self, path: str) -> None:
        require(self.learning_rate > 0, f"{path}.learning_rate", f"must be > 0, got {self.learning_rate}")
        require(self.n_steps >= 1, f"{path}.n_steps", f"must be >= 1, got {self.n_steps}")
        for name in ("ent_coef", "vf_coef"):
            require(getattr(self, name) >= 0, f"{path}.{name}", f"must be >= 0, got {getattr(self, name)}")
        require(self.max_grad_norm > 0, f"{path}.max_grad_norm", "must be > 0")
        require(self.cnn in CNNS, f"{path}.cnn", f"unknown cnn {self.cnn!r}; allowed: {', '.join(CNNS)}")
        require(self.lstm_hidden >= 1, f"{path}.lstm_hidden", f"must be >= 1, got {self.lstm_hidden}")


@dataclass(frozen=True)
class CheckpointConfig:
    """When a run saves its full training state (oprl_cli/checkpoint.py); operational: not part of the
    config hash, so changing it neither reruns nor un-skips anything."""

    every_seconds: float = 60.0
    """Wall-clock seconds between checkpoints (0 = not by time). Metrics reach the store at checkpoints
    (and at the end), so the store never holds points a resumed run would log again."""
    every_steps: int = 0
    """Env steps between checkpoints (0 = not by steps); whichever of the two comes first."""
    keep: int = 2
    """Newest checkpoints kept (>= 2, so a corrupt newest one has a fallback)."""

    def validate(self, path: str) -> None:
        require(self.every_seconds >= 0, f"{path}.every_seconds", f"must be >= 0, got {self.every_seconds}")
        require(self.every_steps >= 0, f"{path}.every_steps", f"must be >= 0, got {self.every_steps}")
        require(self.keep >= 2, f"{path}.keep", f"must be >= 2, got {self.keep}")


@dataclass(frozen=True)
class DQNConfig:
    """Deep Q-learning (Sec. VI-B, Appendix C-A): MLP, target network, epsilon-greedy."""

    learning_rate: float = 1e-3
    """Adam step size."""
    buffer_size: int = 50_000
    """Replay capacity in transitions (reward vectors are stored, never scalars)."""
    batch_size: int = 64
    """Transitions per gradient step."""
    learning_starts: int = 1_000
    """Env steps collected before the first gradient step."""
    train_freq: int = 1
    """Env steps between gradient phases."""
    gradient_steps: int = 1
    """Gradient steps per phase."""
    target_update_interval: int = 500
    """Gradient steps between hard target-network copies."""
    exploration_initial_eps: float = 1.0
    """Epsilon at step 0."""
    exploration_final_eps: float = 0.05
    """Epsilon floor; > 0 so every action keeps a non-zero probability (condition 2, Sec. IV-D)."""
    exploration_fraction: float = 0.3
    """Share of the budget over which epsilon decays linearly."""
    hidden: tuple[int, ...] = (100, 50)
    """Hidden layer sizes; the paper's net is 4-100-50-4 (Appendix C-A)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip."""

    def validate(self, path: str) -> None:
        require(self.learning_rate > 0, f"{path}.learning_rate", f"must be > 0, got {self.learning_rate}")
        for name in ("buffer_size", "batch_size", "train_freq", "gradient_steps", "target_update_interval"):
            value = getattr(self, name)
            require(value >= 1, f"{path}.{name}", f"must be >= 1, got {value}")
        require(self.learning_starts >= 0, f"{path}.learning_starts", "must be >= 0")
        require(self.batch_size <= self.buffer_size, f"{path}.batch_size", "must be <= buffer_size")
        for name in ("exploration_initial_eps", "exploration_final_eps"):
            value = getattr(self, name)
            require(0 < value <= 1, f"{path}.{name}", f"must be in (0, 1], got {value}")
        require(0 < self.exploration_fraction <= 1, f"{path}.exploration_fraction", "must be in (0, 1]")
        require(len(self.hidden) >= 1 and min(self.hidden) >= 1, f"{path}.hidden", "needs sizes >= 1")
        require(self.max_grad_norm > 0, f"{path}.max_grad_norm", "must be > 0")


@dataclass(frozen=True)
class RunConfig:
    """One training run: environment, reward scheme, learner, budget and seed."""

    env: str = "delivery"
    """Environment name (see `oprl_cli.registry`)."""
    delivery: DeliveryConfig = field(default_factory=DeliveryConfig)
    """Settings of the charging & delivery game (env `delivery`)."""
    doom: DoomConfig = field(default_factory=DoomConfig)
    """Settings of the Doom scenario (env `doom`)."""
    mo: MOConfig = field(default_factory=MOConfig)
    """Settings of an MO-Gymnasium env (env `mo:<gymnasium id>`)."""
    scheme: SchemeConfig = field(default_factory=SchemeConfig)
    """The reward scheme."""
    learner: str = "dqn"
    """The learner; the environment's default when not given."""
    dqn: DQNConfig = field(default_factory=DQNConfig)
    """DQN settings."""
    a2c: A2CConfig = field(default_factory=A2CConfig)
    """A2C settings."""
    gamma: float = 0.95
    """Discount factor (0.95 in every OP-RL experiment of the paper)."""
    discount_ticks: bool = True
    """Time-consistent discounting for every scheme and learner: a step whose `info["ticks"]` says it took
    k time steps (a charge on charging & delivery: 1 + charge_ticks) discounts what follows by gamma^k
    (False: gamma per decision, whatever the time the action took). Envs that report no ticks: 1."""
    seed: int = 0
    """Seeds torch, numpy and the environments."""
    total_steps: int = 60_000
    """Training budget in env steps."""
    policy_start: int = 0
    """Env steps before the policy's first update, whatever the scheme (0: the learner's own schedule from
    the first step). Not in the paper: the control for OP-RL's `scheme.oprl.policy_waits` (issue 35), a
    main-only run held back as long as OP-RL's first WeightUpdate holds its policy, so that what OP-RL
    adds can be told apart from its late start."""
    n_envs: int = 1
    """Environments stepped in lock-step."""
    env_workers: int = 0
    """Worker processes stepping the envs, each pinned to a core (0 = step them in this process)."""
    eval_episodes: int = 1
    """Greedy evaluation episodes at the end of training (the delivery game is deterministic)."""
    torch_threads: int = 1
    """torch intra-op threads of the learner (operational: not in the config hash, but the numbers of a
    run depend on it, so a sweep never changes it: it places children by `cores` instead). Doom sets 2:
    the update runs while the env workers wait, so a second thread is free then (issue 8: 1,244 -> 1,621
    env steps/s with GOMP_SPINCOUNT lowered in oprl_cli/__init__.py)."""
    channels_last: bool = True
    """Convolution weights (and so their activations) in torch's channels-last layout: oneDNN's faster
    CPU path for the screen CNN (what it gains: `oprl bench --only doom`, docs/performance.md). Operational
    like `torch_threads`: the same arithmetic, summed in another order, so a run's numbers differ from a
    `false` run's in the last bits (and then diverge as training does); `false` reproduces the runs made
    before this setting, bit for bit."""
    double_buffer: bool = False
    """Double-buffered sampling (issue 36, item 2; Sample Factory's scheme), not the default: in a run
    alone whose envs step in >= 2 env worker processes, the policy acts on one worker's envs and sends
    them their actions, then acts on the next worker's while the first worker's engines step. Still
    on-policy: every action of a vector step comes from the same policy; the update waits for the whole
    rollout. On the 2-core machine it is slower than the serial loop (`oprl bench --only doom`, its
    speed-up row; docs/performance.md): both cores are already busy in each phase, the workers stepping
    side by side and the policy on 2 threads, so splitting a phase only loses that parallelism. It may
    pay where the cores outnumber what one phase uses. Operational like `torch_threads`: the actions
    are drawn from the same RNG in the same order, so a run takes the same actions as with `false`
    unless a forward pass on one worker's envs rounds otherwise than one on all (it may, for some batch
    sizes: then the nets agree to rounding, test_a2c). Elsewhere (no env workers, a population) it changes nothing."""
    log_interval: int = 1_000
    """Env steps between logged learner metrics (loss, epsilon, env steps per second)."""
    budget: str = "quick"
    """Name of the budget the run was resolved with (informational)."""
    grid: str = ""
    """The ablation grid a sweep ran this child for (a label: not in the config hash; experiments.expand
    sets it for grids outside `baselines`, whose runs differ by scheme and setting already). It names the
    run, since the ablation's grids all run OP-RL at one setting (`oprl train`, baselines: none)."""
    fail_at_step: int = 0
    """Testing aid: raise a RuntimeError once this many env steps are done (0 = never)."""
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    """Checkpoint schedule (operational: excluded from the config hash)."""

    @property
    def cores(self) -> int:
        """The cores this run keeps busy, what a sweep places it by: its torch threads or its env workers,
        whichever are more (the loop waits on the workers while it acts and updates, and they wait on it)."""
        return max(1, self.torch_threads, self.env_workers)

    def validate(self) -> None:
        require(known_env(self.env), "env", f"unknown env {self.env!r}; allowed: {ENV_CHOICES}")
        require(
            self.learner in LEARNER_NAMES,
            "learner",
            f"unknown learner {self.learner!r}; allowed: {', '.join(LEARNER_NAMES)}",
        )
        require(0 < self.gamma <= 1, "gamma", f"must be in (0, 1], got {self.gamma}")
        for name in ("total_steps", "n_envs", "eval_episodes", "torch_threads", "log_interval"):
            value = getattr(self, name)
            require(value >= 1, name, f"must be >= 1, got {value}")
        require(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        require(self.fail_at_step >= 0, "fail_at_step", f"must be >= 0, got {self.fail_at_step}")
        require(self.policy_start >= 0, "policy_start", f"must be >= 0, got {self.policy_start}")
        require(
            0 <= self.env_workers <= self.n_envs,
            "env_workers",
            f"must be in 0..n_envs ({self.n_envs}), got {self.env_workers}",
        )
        self.delivery.validate("delivery")
        self.doom.validate("doom")
        self.mo.validate("mo")
        self.a2c.validate("a2c")
        self.scheme.validate("scheme")
        self.dqn.validate("dqn")
        self.checkpoint.validate("checkpoint")

    @property
    def setting(self) -> str:
        """The swept setting: the scheme's, or the discount factor for main-only (Fig. 6a); a late policy
        start (`policy_start`, the control of issue 35) is part of it: its runs are named apart."""
        label = self.scheme.setting if self.scheme.name != "main" else f"gamma{self.gamma:g}"
        return f"{label}-start{self.policy_start}" if self.policy_start else label

    @property
    def run_name(self) -> str:
        """CleanRL-style name: `{env}__{scheme}__{setting}__s{seed}`; a child of a grid not named after its
        scheme (the ablation's) `{env}__{scheme}-{grid}__{setting}__s{seed}`."""
        label = self.scheme.name if self.grid in ("", self.scheme.name) else f"{self.scheme.name}-{self.grid}"
        return f"{self.env}__{label}__{self.setting}__s{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())

    def flat(self) -> dict[str, Any]:
        """Dotted-path view (`scheme.oprl.capacity`), used as MLflow params."""
        return flatten(self.to_dict())

    @property
    def unused(self) -> tuple[str, ...]:
        """Prefixes of the settings this run never reads (another scheme's, learner's or env's)."""
        scheme = {
            "oprl": ("scheme.oprl.",),
            "fixed": ("scheme.weights",),
            "dynamic": ("scheme.rule", "scheme.delta", "scheme.m"),
        }
        out = [p for name, prefixes in scheme.items() if name != self.scheme.name for p in prefixes]
        out += [f"{learner}." for learner in ("dqn", "a2c") if learner != self.learner]
        env = "mo" if is_mo(self.env) else self.env
        out += [] if env in TICKING_ENVS else ["discount_ticks"]
        return (*out, *(f"{e}." for e in ("delivery", "doom", "mo") if e != env))

    @property
    def config_hash(self) -> str:
        """Identity of the resolved settings (see `settings_hash`), against the fixed HASH_BASELINE. A
        setting this run never reads counts only where it differs from both the baseline and today's
        default: it changes nothing the run computes (a new OP-RL default moves no main-only hash), and
        counting it there keeps the hashes of the runs made when every setting counted (Doom's defaults
        set scheme.oprl.capacity = 500 for every Doom run)."""
        live = RunConfig().flat()
        unused = self.unused
        kept = {k: v for k, v in self.flat().items() if not (k.startswith(unused) and plain(v) == plain(live[k]))}
        return settings_hash(kept, HASH_BASELINE)


def settings_hash(flat: dict[str, Any], baseline: dict[str, Any]) -> str:
    """A hash of the settings whose value differs from `baseline` (the budget label and operational
    settings excluded; a setting missing from the baseline always counts). Against a fixed baseline,
    not the current defaults: a changed default changes the hash of the runs it affects, and a new
    setting at its old-behaviour value leaves existing hashes alone."""
    diff = {
        k: v
        for k, v in flat.items()
        if k != "budget" and not k.startswith(_OPERATIONAL) and (k not in baseline or plain(v) != baseline[k])
    }
    diff["__version__"] = HASH_VERSION
    return hashlib.sha256(json.dumps(diff, sort_keys=True).encode()).hexdigest()[:16]


def parse_set(item: str) -> tuple[str, Any]:
    """Parse one `--set path=value`; the value uses TOML syntax, a bare word is taken as a string."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected path=value, e.g. --set dqn.batch_size=128")
    path, raw = (part.strip() for part in item.split("=", 1))
    if not path or not raw:
        raise ConfigError(f"--set {item!r}: expected path=value, e.g. --set dqn.batch_size=128")
    if path not in field_paths(RunConfig):
        raise unknown_key(path, field_paths(RunConfig), "--set: ")
    try:
        return path, tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if raw.replace("_", "").replace("-", "").isalnum():
            return path, raw
        raise ConfigError(f"--set {item!r}: {raw!r} is not a TOML value") from None


def from_toml(text: str) -> RunConfig:
    """Rebuild a run's config from its `config.toml` artifact. A setting the file lacks was added after the
    run was made: it takes its HASH_BASELINE value (the behaviour the run had), not today's default."""
    data = tomllib.loads(text)
    stored = flatten(data)
    older = {k: v for k, v in HASH_BASELINE.items() if k not in stored}
    cfg = build(RunConfig, merge(nest(older), data))
    cfg.validate()
    return cfg
