"""The reward schemes' settings (`scheme.*` of RunConfig): the scheme, its weights or rule, and OP-RL's
balancer (Sec. IV-V, Algorithm 1). Re-exported by config.py, which holds RunConfig and the config hash."""

from __future__ import annotations

from dataclasses import dataclass, field

from oprl_cli.names import DYNAMIC_RULES, SCHEME_NAMES
from oprl_cli.settings_io import require

CNNS = ("small", "nature")
CLAUSES = ("op-pareto", "absolute", "pareto-only")
"""`scheme.oprl.clauses`: which clauses of OP-Pareto (Definition 2) order the pairs WeightUpdate fits."""
OPTIMIZERS = ("adam", "lbfgs")
"""`scheme.oprl.optimizer`: how WeightUpdate minimises eq. (9) (the paper fixes the loss, not its optimiser)."""


@dataclass(frozen=True)
class OPRLConfig:
    """The learned balancer (Sec. IV-V, Algorithm 1)."""

    capacity: int = 300
    """M: trajectories in the buffer at each WeightUpdate phase (Appendix C-A)."""
    retain: int = 150
    """K: top "preference optimal" trajectories kept from one iteration to the next (Sec. V-A)."""
    weight_updates: int = 200
    """WeightUpdate steps per iteration (Algorithm 1, lines 9-12)."""
    pair_batch: int = 64
    """Strictly OP-Pareto-ordered pairs per WeightUpdate step."""
    learning_rate: float = 1e-3
    """Adam step size of the weight network."""
    optimizer: str = "adam"
    """How WeightUpdate minimises eq. (9): "adam", `weight_updates` Adam steps on batches of `pair_batch`
    pairs (the paper's SGD-style fit); "lbfgs", full-batch L-BFGS (strong Wolfe line search) on every
    fitted pair for at most `weight_updates` iterations (`learning_rate` and `pair_batch` unused). Measured
    on the committed Doom buffer (results/doom/buffers/README.md): Adam stalls 13% above eq. (9)'s convex
    reference from every start; L-BFGS with `logit_bound` 4 from uniform weights (`initial_main_weight`
    1/d), 40 iterations, ends 1.5% below / 0.1% above it (Doom's `oprl-lbfgs` grid), from a random start
    3% below for one seed, 3% above for the other. Not in the paper, which fixes eq. (9) but not its
    optimiser."""
    fit_evaluations: int = 0
    """L-BFGS only: the most loss evaluations of one step() (its line searches included); 0: torch's
    default, 1.25 x `weight_updates` (50 at 40 iterations). In the loop on charging & delivery most of
    the `lbfgs` grid's fits that ended above eq. (9)'s reference had used all 50 (results/fit-medium/)."""
    fit_restarts: int = 0
    """L-BFGS only: after the fit stops (its iterations, evaluations or tolerances spent), start it again
    from where it stopped with an empty curvature memory, this many times at most, while a restart still
    lowers the loss. The rest of the `lbfgs` grid's misses had stopped early (17-43 evaluations): a line
    search that found no step along a stale quasi-Newton direction."""
    hidden: tuple[int, ...] = (100, 50)
    """Hidden sizes: shaped like the policy net, with the action appended to the input (Appendix C)."""
    initial_main_weight: float = 0.0
    """If in (0, 1): the weight net starts at w_main = this value in every state (the rest shared
    equally); 0 keeps PyTorch's random init (about 1/d each). Not in the paper."""
    cnn: str = "small"
    """Screen encoder of the weight net on image observations (the policy's by default)."""
    policy_waits: bool = True
    """No PolicyUpdate before the first WeightUpdate: Algorithm 1 runs WeightUpdate (lines 9-12) before
    PolicyUpdate (lines 13-16) in every iteration, so the policy never learns from an untrained net's
    w ~ 1/d (False: the learner's own schedule from its first step, as before)."""
    label_noise: float = 0.0
    """eps of eq. (9) with a uniform response mixed in, P = (1 - eps) sigmoid + eps / 2 (Christiano et al.
    2017 assume 0.1); 0 is the paper's eq. (9)."""
    weight_decay: float = 0.0
    """Adam's L2 weight decay on the weight net's parameters."""
    refit: bool = True
    """Re-initialise the weight net (and its optimiser) at every WeightUpdate instead of warm-starting:
    chosen by measurement (docs/balancer.md, "The fixes"): warm-started, the logit gaps grew to 27 and the
    weights collapsed to main-only; refitted they stayed at 5-8 (label noise 0.1 and held-out early
    stopping did not bound them; weight decay 0.01 did, with slower learning). False: warm start."""
    logit_bound: float = 0.0
    """If > 0: each pre-softmax output of the weight net is squashed to (-b, b) by b * tanh(z / b), so the
    logit gap between objectives stays below 2b in every iteration by construction (issue 16 asks for < 8:
    b = 4); 0: unbounded, the paper's softmax. Not in the paper."""
    holdout: float = 0.0
    """Share of the ordered pairs held out to stop each WeightUpdate early once their loss stops
    improving (0: always `weight_updates` steps)."""
    clauses: str = "op-pareto"
    """Which strictly ordered pairs WeightUpdate fits: "op-pareto" (both clauses of Definition 2, the
    paper), "absolute" (only pairs with a larger main return) or "pareto-only" (only pairs tied on the
    main return that Pareto dominance orders). Not in the paper: the two one-clause settings are the
    controlled test of which clause moves which weight (`balancer/contrast_*` metrics)."""

    def validate(self, path: str) -> None:
        require(0 <= self.label_noise < 1, f"{path}.label_noise", f"must be in [0, 1), got {self.label_noise}")
        require(self.weight_decay >= 0, f"{path}.weight_decay", f"must be >= 0, got {self.weight_decay}")
        require(self.logit_bound >= 0, f"{path}.logit_bound", f"must be >= 0 (0: unbounded), got {self.logit_bound}")
        require(0 <= self.holdout < 1, f"{path}.holdout", f"must be in [0, 1), got {self.holdout}")
        require(
            self.optimizer in OPTIMIZERS,
            f"{path}.optimizer",
            f"unknown optimizer {self.optimizer!r}; allowed: {', '.join(OPTIMIZERS)}",
        )
        require(self.fit_evaluations >= 0, f"{path}.fit_evaluations", f"must be >= 0, got {self.fit_evaluations}")
        require(self.fit_restarts >= 0, f"{path}.fit_restarts", f"must be >= 0, got {self.fit_restarts}")
        if self.optimizer != "lbfgs":
            for name in ("fit_evaluations", "fit_restarts"):
                require(
                    getattr(self, name) == 0, f"{path}.{name}", f"an lbfgs setting: must be 0 with {self.optimizer!r}"
                )
        if self.optimizer == "lbfgs":
            require(self.holdout == 0, f"{path}.holdout", "lbfgs fits every pair: holdout must be 0")
            require(self.weight_decay == 0, f"{path}.weight_decay", "lbfgs has no weight decay: must be 0")
        require(
            self.clauses in CLAUSES,
            f"{path}.clauses",
            f"unknown clauses {self.clauses!r}; allowed: {', '.join(CLAUSES)}",
        )
        require(
            self.initial_main_weight == 0 or 0 < self.initial_main_weight < 1,
            f"{path}.initial_main_weight",
            f"must be 0 (random init) or in (0, 1), got {self.initial_main_weight}",
        )
        for name in ("capacity", "retain", "weight_updates", "pair_batch"):
            value = getattr(self, name)
            require(value >= 1, f"{path}.{name}", f"must be >= 1, got {value}")
        require(
            self.retain < self.capacity,
            f"{path}.retain",
            f"K must be < M (capacity), got K={self.retain} M={self.capacity}",
        )
        require(self.learning_rate > 0, f"{path}.learning_rate", "must be > 0")
        require(len(self.hidden) >= 1 and min(self.hidden) >= 1, f"{path}.hidden", "needs sizes >= 1")
        require(self.cnn in CNNS, f"{path}.cnn", f"unknown cnn {self.cnn!r}; allowed: {', '.join(CNNS)}")


@dataclass(frozen=True)
class SchemeConfig:
    """How reward vectors become the scalar the learner optimises."""

    name: str = "main"
    """One of main, fixed, dynamic, oprl."""
    weights: tuple[float, ...] = ()
    """`fixed` only: one weight per objective, main objective first."""
    rule: str = "eq10"
    """`dynamic` only: which hand-designed rule: eq10 (charging & delivery), eq11 or eq12 (Doom)."""
    delta: float = 9.0
    """`dynamic` only: the threshold delta of the rule."""
    m: float = 1.0
    """`dynamic` with eq12 only: the kill weight M of eq. (12)."""
    oprl: OPRLConfig = field(default_factory=OPRLConfig)
    """`oprl` only: the balancer's settings."""

    def validate(self, path: str) -> None:
        require(
            self.name in SCHEME_NAMES,
            f"{path}.name",
            f"unknown scheme {self.name!r}; allowed: {', '.join(SCHEME_NAMES)}",
        )
        require(
            self.rule in DYNAMIC_RULES,
            f"{path}.rule",
            f"unknown rule {self.rule!r}; allowed: {', '.join(DYNAMIC_RULES)}",
        )
        require(self.delta >= 0, f"{path}.delta", f"must be >= 0, got {self.delta}")
        if self.name == "fixed":
            require(len(self.weights) > 0, f"{path}.weights", "the fixed scheme needs weights, e.g. --weights 0.7,0.3")
        self.oprl.validate(f"{path}.oprl")

    @property
    def setting(self) -> str:
        """Short label of the swept setting, used in run names."""
        if self.name == "fixed":
            return "w" + "-".join(f"{w:g}" for w in self.weights)
        if self.name == "dynamic" and self.rule == "eq12":
            return f"{self.rule}-M{self.m:g}-delta{self.delta:g}"
        if self.name == "dynamic":
            return f"{self.rule}-delta{self.delta:g}"
        if self.name == "oprl":  # the fit's optimiser when it is not the paper's SGD-style Adam (issue 35)
            return f"M{self.oprl.capacity}-K{self.oprl.retain}" + ("-lbfgs" if self.oprl.optimizer == "lbfgs" else "")
        return "main"
