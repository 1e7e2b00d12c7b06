"""Training/validation scenario sets and the tuning objective.

Per-scenario cost (all terms differentiable through the smoothed law, dimensionless):

    J = mse / (1 mm)²                                   tracking
      + w_tv · u_tv / (n_samples · u_max)               chattering: mean current jump per sample
      + w_u  · u_over_ms / u_max²                       commanded current beyond the limit
      + w_p  · x3_over_ms                               |x3| above pressure_margin·Ps (0.9 Ps)

Aggregates over scenarios: ``mean`` (default), ``cvar`` (mean of the worst α fraction),
``mean_cvar`` (their sum: the mean plus the tail, for batches of drawn plants) and ``max``
(smooth max, τ·log-mean-exp(J/τ) with τ relative to the batch mean).

A chattering budget b [A/s] is a constraint on the batch mean of Σ|Δu| per second, r, handled
by a log barrier, relative to the aggregate A (so its pull does not depend on the cost's scale):

    A·(1 − μ·log(1 − r/b))   for r < b,   +inf otherwise   (μ = 0.05: +12 % at r = 0.9 b).

A barrier, not a penalty, because the tuner's steps are accepted only where the objective does
not get worse: every accepted θ then meets the budget on the training batch.  Two things were
measured first: a quadratic penalty on the excess (weight 100) let adam sit on the boundary with
every step rejected; an absolute barrier (μ = 3e-3 added, not relative) let the first line
search land at r = 0.9999 b from a cost of 500, after which no step was accepted.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import ehajax as eh

__all__ = ["Weights", "scenario_set", "costs", "cvar", "aggregate_costs", "chattering_rate", "barrier", "Objective", "evaluate", "spread",
           "AGGREGATES"]

AGGREGATES = ("mean", "cvar", "mean_cvar", "max")


@dataclasses.dataclass(frozen=True)
class Weights:
    """Penalty weights of the per-scenario cost (module docstring)."""

    tv: float = 0.01
    u_over: float = 1.0
    x3_over: float = 100.0

    def __post_init__(self):
        for k in ("tv", "u_over", "x3_over"):
            if not (np.isfinite(getattr(self, k)) and getattr(self, k) >= 0):
                raise ValueError(f"weight {k} must be finite and >= 0, got {getattr(self, k)!r}")


def scenario_set(n_segments: int, seed: int, split: str, M_values, dtype=jnp.float32,
                 plant: eh.PlantParams = eh.PlantParams(), friction: eh.FrictionParams = eh.FrictionParams(),
                 chen: eh.ChenParams = eh.ChenParams()) -> tuple[eh.Scenario, dict]:
    """Every segment on every axis (x, y, z) at every M: n_segments·3·len(M) scenarios.

    Returns the batched scenario and a description (starts, axes, M per scenario) for the log.
    """
    M_values = np.atleast_1d(np.asarray(M_values, np.float64))
    if n_segments < 1 or M_values.size < 1:
        raise ValueError("need at least one segment and one M value")
    X = eh.sample_segments(n_segments, seed=seed, split=split, p=chen)
    seg, ax, m = np.meshgrid(np.arange(n_segments), np.arange(3), np.arange(M_values.size), indexing="ij")
    seg, ax, m = seg.ravel(), ax.ravel(), m.ravel()
    fields = {f.name: getattr(plant, f.name) for f in dataclasses.fields(plant)}
    sc = eh.Scenario(
        chen0=jnp.asarray(X[seg], dtype), axis=jnp.asarray(ax, jnp.int32),
        plant=eh.PlantParams(**{**fields, "M": jnp.asarray(M_values[m], dtype)}),
        friction=friction, chen=chen,
    )
    info = {"split": split, "seed": int(seed), "n_segments": int(n_segments), "M_values": M_values.tolist(),
            "chen0": X.tolist(), "segment": seg.tolist(), "axis": ax.tolist(), "M": M_values[m].tolist()}
    return sc, info


def costs(m: eh.Metrics, cfg: eh.SimConfig, w: Weights):
    """Per-scenario cost J (module docstring), shape (B,)."""
    u_max = cfg.u_max if cfg.u_max is not None else 0.01
    n_samples = cfg.n_steps // cfg.control_every
    return (
        m.mse / 1e-6
        + w.tv * m.u_tv / (n_samples * u_max)
        + w.u_over * m.u_over_ms / u_max**2
        + w.x3_over * m.x3_over_ms
    )


def chattering_rate(m: eh.Metrics, cfg: eh.SimConfig):
    """Σ|Δu| per second [A/s] of each scenario, shape (B,)."""
    return m.u_tv / cfg.T


def barrier(rate, budget, mu: float):
    """Relative log barrier factor of the chattering budget (module docstring): 1 − μ·log(1 − r/b)
    below the budget, +inf above it; 1 for ``budget = inf``.  ``budget`` may be traced, so rows
    that differ only in their budget share one compiled program (:func:`evaluate`)."""
    # r·(1/b), not r/b: XLA rewrites a division by a constant as that product, so a traced budget
    # gives the constant budget's value bit for bit (tests/test_tuning.py)
    x = rate * (1.0 / jnp.asarray(budget, jnp.result_type(rate)))
    # jnp.minimum keeps the untaken branch finite, so where() does not leak a NaN gradient.
    inside = jnp.where(x < 1.0, 1.0 - mu * jnp.log1p(-jnp.minimum(x, 1.0 - 1e-6)), jnp.inf)
    return jnp.where(budget == jnp.inf, 1.0, inside)  # no budget: 1 even where r is not finite


def cvar(J, alpha: float):
    """Conditional value at risk of costs J (B,): the mean of the ⌈α·B⌉ largest."""
    if not 0 < alpha <= 1:
        raise ValueError(f"CVaR fraction must be in (0, 1], got {alpha!r}")
    k = max(1, int(np.ceil(alpha * J.shape[0])))
    return jnp.mean(jax.lax.top_k(J, k)[0])


def aggregate_costs(J, kind: str = "mean", alpha: float = 0.2, tau: float = 0.1):
    """Batch objective from per-scenario costs J (B,)."""
    if kind == "mean":
        return jnp.mean(J)
    if kind == "cvar":
        return cvar(J, alpha)
    if kind == "mean_cvar":
        return jnp.mean(J) + cvar(J, alpha)
    if kind == "max":
        t = tau * jax.lax.stop_gradient(jnp.mean(J)) + 1e-12
        return t * (jax.nn.logsumexp(J / t) - jnp.log(J.shape[0]))
    raise ValueError(f"objective must be one of {AGGREGATES}, got {kind!r}")


@eh.pytree_dataclass
class Objective:
    """θ ↦ aggregated cost over a fixed scenario batch (pure; jit it, or use :func:`evaluate`).

    The gains are broadcast to the scenario batch before ``simulate_batch``, so reverse mode
    keeps per-scenario cotangents and reduces once (not at every step) and a population of θ
    (shape (P, 5)) runs as one batch of P·B scenarios.

    A pytree: the scenario batch and the budget are its leaves, everything else is static, so
    :func:`evaluate` and the descent's jitted functions compile once for all rows that differ
    only in their budget or batch (the three tanh rows of a default ``eha tune``).
    """

    space: object = eh.static_field()
    scenarios: eh.Scenario
    config: eh.SimConfig = eh.static_field()
    weights: Weights = eh.static_field(default=Weights())
    kind: str = eh.static_field(default="mean")
    switch: str = eh.static_field(default="tanh")
    branch: float = eh.static_field(default=0.0)
    budget: float = float("inf")
    mu: float = eh.static_field(default=0.05)
    alpha: float = eh.static_field(default=0.2)  # the tail fraction of ``cvar`` and ``mean_cvar``
    #: The last ``n_budget`` scenarios of the batch only measure the chattering budget; the cost
    #: aggregates the others.  0: every scenario counts for both (robust tuning: the budget on a
    #: fixed nominal batch, the cost on the step's drawn plants).
    n_budget: int = eh.static_field(default=0)

    def __post_init__(self):
        if self.kind not in AGGREGATES:
            raise ValueError(f"objective must be one of {AGGREGATES}, got {self.kind!r}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"CVaR fraction must be in (0, 1], got {self.alpha!r}")
        if not 0 <= self.n_budget < self.n:
            raise ValueError(f"n_budget must leave scenarios for the cost: {self.n_budget} of {self.n}")
        if not (self.budget > 0 and self.mu > 0):
            raise ValueError(f"chattering budget and barrier weight must be > 0, got {self.budget!r}, {self.mu!r}")

    @property
    def n(self) -> int:
        return int(self.scenarios.chen0.shape[0])

    def per_scenario(self, theta, phi=None, scenarios=None):
        """(J (…, B), metrics) for θ of shape (n,) or a population (P, n) on ``scenarios``
        (default: the objective's own batch); ``phi`` is used only when θ has no log φ entry."""
        sc = self.scenarios if scenarios is None else scenarios
        n = int(sc.chen0.shape[0])
        theta = jnp.asarray(theta)
        pop = theta.shape[:-1]
        P = int(np.prod(pop)) if pop else 1
        g = self.space.gains(theta.reshape(P, -1), phi, self.switch, self.branch)
        # Scenario-major: trajectory s·P + p is scenario s under θ_p.  A batch sharded over the
        # scenario axis then stays sharded (each device runs its scenarios for the whole
        # population); θ-major (the batch tiled P times) could not be split like its input, so XLA
        # replicated it and every device ran the whole population (a CEM generation, a smoothing
        # estimate) on its own.
        g = jax.tree_util.tree_map(lambda a: jnp.tile(jnp.broadcast_to(a, (P,)), n), g)
        sc = jax.tree_util.tree_map(lambda a, ax: a if ax is None else jnp.repeat(a, P, axis=0),
                                    sc, eh.batch_in_axes(sc), is_leaf=lambda a: a is None)
        m = eh.simulate_batch(g, sc, self.config).metrics
        J = costs(m, self.config, self.weights)  # on the flat batch: fused as for one θ
        return jax.tree_util.tree_map(lambda a: a.reshape(n, P).T.reshape(pop + (n,)), (J, m))

    def of_scenarios(self, theta, phi, scenarios):
        """``self(θ, φ)`` on another batch (same as ``self(θ, φ, scenarios)``)."""
        return self(theta, phi, scenarios)

    def from_metrics(self, m: eh.Metrics):
        """The objective of one batch from its metrics (leaves of shape (B,)): what ``self(θ)``
        returns when the run at θ gave ``m``."""
        rate = chattering_rate(m, self.config)
        J = costs(m, self.config, self.weights)
        if self.n_budget:
            rate, J = rate[-self.n_budget:], J[: -self.n_budget]
        return aggregate_costs(J, self.kind, self.alpha) * barrier(jnp.mean(rate), self.budget, self.mu)

    def __call__(self, theta, phi=None, scenarios=None):
        J, m = self.per_scenario(theta, phi, scenarios)
        if jnp.ndim(J) == 1:
            return self.from_metrics(m)
        flat = jax.tree_util.tree_map(lambda a: a.reshape(-1, J.shape[-1]), m)
        return jax.vmap(self.from_metrics)(flat).reshape(J.shape[:-1])


@jax.jit
def evaluate(objective, theta, phi, scenarios):
    """Jitted ``objective.of_scenarios(θ, φ, scenarios)``.

    ``objective`` is an argument, not a closure: an :class:`Objective` is a pytree whose budget
    and batch are traced, so one compiled program serves every objective of the same structure
    (each new closure compiled again: the 3 budget rows of a default ``eha tune`` compiled 62 s
    together).  A sharded batch stays sharded.  Any other objective must be a pytree too
    (``jax.tree_util.register_static`` for one with no array data).
    """
    return objective.of_scenarios(theta, phi, scenarios)


def spread(scenarios: eh.Scenario) -> eh.Scenario:
    """The batch sharded over every device when it splits evenly, else unchanged (padding
    would count the repeated scenario twice in a mean)."""
    n_dev, n = jax.device_count(), int(scenarios.chen0.shape[0])
    return eh.shard_batch(scenarios) if n_dev > 1 and n % n_dev == 0 else scenarios
