"""The options of the training loop beyond the thesis, each a small piece of its own.

The thesis' iteration (``pgpe_rl.train``) is collect → store → loss → step → evaluate → log →
checkpoint. Each option below is off by default and adds one thing to it:

* :class:`TauBounds` — after every optimizer step, τ (σ) back to its floor (§4.3.1, the thesis')
  and, with ``algo.optim.tau_max_change``, |Δτ/τ| bounded over the whole iteration.
* :class:`ReweightedSteps` — ``algo.optim.updates_per_iteration`` = K > 1 steps on the same
  window, each re-weighted at the ρ it starts from; a trial stops once its ESS < ``min_ess``·n.
* :class:`PlateauGrowth` — ``algo.explore.growth``: τ widened where every return used is equal.
* :class:`Restarts` — ``algo.restart.*``: a stagnant trial's τ widened again, optionally from a
  fresh η, optionally ending the run on the best search (its state is checkpointed).

The last three are :class:`IterationOption`\\ s: after the iteration's first step the loop calls
each one's :meth:`~IterationOption.after_step` in the order :func:`iteration_options` gives and
merges what it returns into the iteration's diagnostics. The rules themselves are the pure
functions of ``pgpe_rl.estimators.updates`` (``plateau_tau_growth``, ``stagnation_restart``,
``keep_best_search``); the pieces here only hold their settings and state.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Protocol

import torch
from tensordict import TensorDictBase

from pgpe_rl._seeding import derived_generator
from pgpe_rl.config import explore_start, ties_are_progress
from pgpe_rl.distributions import GaussianHyperPolicy, LinearGaussianPolicyParams

if TYPE_CHECKING:
    from omegaconf import DictConfig

__all__ = [
    "Stepper",
    "IterationOption",
    "TauBounds",
    "ReweightedSteps",
    "PlateauGrowth",
    "Restarts",
    "iteration_options",
]


class Stepper(Protocol):
    """What an option sees of the run: ρ and the thesis' loss → step on a window."""

    params: GaussianHyperPolicy | LinearGaussianPolicyParams

    def gradient(self, window: TensorDictBase) -> dict[str, torch.Tensor]:
        """The loss of ``window`` at the current ρ, backpropagated; its diagnostics."""

    def step(self, active: torch.Tensor | None = None) -> torch.Tensor:
        """One step of ρ (bounded by :class:`TauBounds`), only for the trials where ``active``
        [M] is True; the τ clamps per trial."""


class IterationOption(Protocol):
    """A piece that acts once per iteration, after the first step of ρ."""

    name: str  # its key in the checkpoint's "options"

    def after_step(self, run: Stepper, records: TensorDictBase, window: TensorDictBase,
                   out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Act on ``run`` given this iteration's fresh ``records`` ``[M, N]``, the ``window`` the
        loss read and the diagnostics ``out`` so far; returns entries to add to (or replace in)
        those diagnostics."""

    def state_dict(self) -> dict[str, Any]:
        """Tensors a resumed run needs to continue bit for bit (empty: none)."""

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class TauBounds:
    """τ (σ) after every optimizer step: the floor (§4.3.1; ``algo.explore.tau_floor``, held by
    the distribution) and, beyond the thesis, with ``max_change`` (``algo.optim.tau_max_change``)
    the relative change from the τ the iteration began with bounded, however many steps the
    iteration takes (with one step: per update, as evotorch's ``stdev_max_change``). The bound
    applies to the PGPE family's τ; the Gaussian policy's σ gets the floor only."""

    def __init__(self, max_change: float | None = None):
        if max_change is not None and not max_change > 0:
            raise ValueError(f"max_change must be > 0 or None; got {max_change!r}")
        self.max_change = max_change
        self.start: torch.Tensor | None = None

    def begin(self, params: GaussianHyperPolicy | LinearGaussianPolicyParams) -> None:
        """Remember τ at the start of the iteration (only needed for the bound)."""
        self.start = None
        if self.max_change is not None and isinstance(params, GaussianHyperPolicy):
            self.start = params.tau.detach().clone()

    def clamp(self, params: GaussianHyperPolicy | LinearGaussianPolicyParams) -> torch.Tensor:
        """Apply the bounds in place; returns the coordinates raised to the floor per trial."""
        if isinstance(params, GaussianHyperPolicy):
            return params.clamp_tau_(self.start, self.max_change)
        return params.clamp_sigma_()


class ReweightedSteps:
    """``algo.optim.updates_per_iteration`` = K, beyond the thesis: importance weights make the
    estimate consistent at any ρ, not only at the ρ′ that drew the records, so the same window
    supports K − 1 further steps, each re-weighted at the ρ it starts from (as PPO's epochs do for
    a policy). With ``min_ess`` a trial stops once its ESS falls below ``min_ess``·n (the window
    no longer carries information about its new ρ); its ρ and optimizer state are kept as they
    were. Needs ``algo.weighting=importance`` (checked by ``validate``)."""

    name = "reweighted_steps"

    def __init__(self, steps: int, min_ess: float | None = None):
        if steps < 2:
            raise ValueError(f"steps must be ≥ 2 (one step is the thesis' iteration); got {steps!r}")
        if min_ess is not None and not 0 < min_ess <= 1:
            raise ValueError(f"min_ess must be in (0, 1] or None; got {min_ess!r}")
        self.steps, self.min_ess = steps, min_ess

    def after_step(self, run: Stepper, records: TensorDictBase, window: TensorDictBase,
                   out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        clamped = out["clamped"]
        for _ in range(1, self.steps):
            inner = run.gradient(window)
            active = torch.ones(clamped.shape, dtype=torch.bool)
            if self.min_ess is not None:
                active = inner["ess"].reshape(clamped.shape) >= self.min_ess * float(inner["n_records"])
            if not bool(active.any()):
                break
            clamped = clamped + run.step(None if bool(active.all()) else active)
        return {"clamped": clamped}  # the τ clamps of all the iteration's steps

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class PlateauGrowth:
    """``algo.explore.growth``, beyond the thesis: on a plateau of equal returns the gradient is
    exactly zero and PGPE would sample the same p(θ|ρ) again; there τ ← min(growth·τ, tau_max)
    instead (``plateau_tau_growth``), after the iteration's steps. The returns judged are those
    the estimator used: the window, or this iteration's records for an on-policy method.

    Only a plateau at the lowest return the trial has sampled counts: equal returns above it are
    a maximum the search climbed to (a return cap), which widening would throw it off.

    State (checkpointed): per trial the lowest return judged so far (none before the first
    iteration, and in a checkpoint from before it was kept: the next window sets it)."""

    name = "plateau_growth"

    def __init__(self, growth: float, tau_max: float, on_policy: bool = False):
        if not growth > 1:
            raise ValueError(f"growth must be > 1; got {growth!r}")
        if not tau_max > 0:
            raise ValueError(f"tau_max must be > 0; got {tau_max!r}")
        self.growth, self.tau_max, self.on_policy = growth, tau_max, on_policy
        self.low: torch.Tensor | None = None

    def after_step(self, run: Stepper, records: TensorDictBase, window: TensorDictBase,
                   out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        from pgpe_rl.estimators import plateau_tau_growth

        used = records if self.on_policy else window
        with torch.no_grad():
            tau = run.params.tau.detach()
            returns = used["return"].reshape(*tau.shape[:-1], -1).to(tau.dtype)
            lowest = returns.amin(-1)
            self.low = lowest if self.low is None else torch.minimum(self.low, lowest)
            grown, plateau = plateau_tau_growth(tau, returns, self.growth, self.tau_max, low=self.low)
            run.params.tau.copy_(grown)
        return {"plateau": plateau}

    def state_dict(self) -> dict[str, Any]:
        return {} if self.low is None else {"low": self.low.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.low = state["low"].clone() if "low" in state else None


class Restarts:
    """``algo.restart.*``, beyond the thesis: where a trial's best sampled return has not risen
    for ``patience`` iterations, τ ← max(τ, tau0) around its η (``stagnation_restart``). With
    ``fresh_eta`` the restart also re-draws η ~ N(0, eta0_std²) from the run's ``"restart"``
    stream (a new search, judged against its own best); with ``keep_best`` the best ended search
    (η, τ and the mean return of the iteration it ended at, ``keep_best_search``) is kept, and the
    last iteration (``last_iteration``) ends each trial on it where it scored strictly higher than
    the last search (on a tie the trial stays on its last search).

    With ``ties_are_progress`` an iteration that samples the search's best return again, where
    that best is above the lowest return the search has sampled, counts as a rise
    (``stagnation_restart``'s ``low``): a search on a return cap (InvertedPendulum-v5 balancing
    for the whole horizon) is not restarted off it; a search that never left its floor (mountain
    car before the goal) still is.

    With ``skip_late`` no trial restarts where fewer than ``patience`` iterations are left after
    the iteration (``last_iteration − it < patience``): a search started then could not stagnate
    for ``patience`` iterations, the rule's own test of a search, before the run ends.

    State (checkpointed): per trial the best return, the lowest return of the present search and
    the iterations since the best rose, and with ``keep_best`` the incumbent (score, η, τ), score
    −∞ while there is none. A checkpoint from before the lowest return was kept takes the best
    for it (a tie is then not a rise until a lower return is sampled).

    ``normalizer`` (an :class:`~pgpe_rl.envs.ObservationNormalizer` of the linear policy's
    observations, ``action_dim`` k and ``bias`` as the features): the incumbent also keeps the
    observation map it was learned under, and the last iteration's return to it expresses its
    (η, τ) in the present map (:func:`~pgpe_rl.envs.remap_linear_theta`), so that θ = η acts as it
    did when the search ended. Without it the stored η would mean another policy once the map
    has moved (on InvertedPendulum-v5 a kept search that balanced for 1000 steps scored 26).
    """

    name = "restart"

    def __init__(self, params: GaussianHyperPolicy, *, patience: int, tau0: float | torch.Tensor, fresh_eta: bool = False,
                 keep_best: bool = False, eta0_std: float = 1.0, seed: int = 0, last_iteration: int | None = None,
                 normalizer: Any = None, action_dim: int | None = None, bias: bool = True,
                 ties_are_progress: bool = False, skip_late: bool = False):
        if patience < 1:
            raise ValueError(f"patience must be ≥ 1; got {patience!r}")
        if normalizer is not None and action_dim is None:
            raise ValueError("a normalizer needs the policy's action_dim to remap the kept search")
        self.normalizer, self.action_dim, self.bias = normalizer, action_dim, bias
        self.incumbent_map: tuple[torch.Tensor, torch.Tensor] | None = None  # (loc, scale) [M, o]
        self.patience, self.tau0, self.fresh_eta, self.keep_best = patience, tau0, fresh_eta, keep_best
        self.eta0_std, self.seed, self.last_iteration = eta0_std, seed, last_iteration
        self.ties_are_progress, self.skip_late = ties_are_progress, skip_late
        if skip_late and last_iteration is None:
            raise ValueError("skip_late needs the run's last_iteration")
        batch, dtype = params.eta.shape[:-1], params.eta.dtype
        self.best_return = torch.full(batch, -math.inf, dtype=dtype)
        self.low = torch.full(batch, math.inf, dtype=dtype)  # the present search's lowest sampled return
        self.stale = torch.zeros(batch, dtype=torch.int64)
        self.incumbent: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        # with keep_best, the search as it was at the last iteration before the run ended on the best:
        # (iteration, η, τ), which a run resumed with more iterations continues (as the longer run would)
        self.live: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._params = params
        if keep_best:
            self.incumbent = (torch.full(batch, -math.inf, dtype=dtype), params.eta.detach().clone(), params.tau.detach().clone())

    def after_step(self, run: Stepper, records: TensorDictBase, window: TensorDictBase,
                   out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        from pgpe_rl.estimators import keep_best_search, stagnation_restart

        hp = run.params
        returns = records["return"].reshape(*self.best_return.shape, -1)  # this iteration's fresh episodes
        it = int(records["iteration"].reshape(-1)[0])
        diag: dict[str, torch.Tensor] = {}
        with torch.no_grad():
            # ρ as the search ends, before a restart replaces it (kept with keep_best only)
            ended = (returns.mean(-1), hp.eta.detach().clone(), hp.tau.detach().clone()) if self.keep_best else None
            self.low = torch.minimum(self.low, returns.amin(-1).to(self.low.dtype))
            tau, self.best_return, self.stale, restarted = stagnation_restart(
                hp.tau.detach(), self.best_return, self.stale, returns, self.patience, self.tau0, reset_best=self.fresh_eta,
                low=self.low if self.ties_are_progress else None,
                allow=not (self.skip_late and self.last_iteration - it < self.patience))
            hp.tau.copy_(tau)
            if self.fresh_eta:  # a new search: its own lowest return, as its own best
                self.low = torch.where(restarted, torch.full_like(self.low, math.inf), self.low)
            if self.fresh_eta and bool(restarted.any()):
                fresh = self.eta0_std * torch.randn(hp.eta.shape, generator=derived_generator(self.seed, "restart", it), dtype=hp.eta.dtype)
                hp.eta.copy_(torch.where(restarted.unsqueeze(-1), fresh, hp.eta.detach()))
            if self.keep_best:
                previous = self.incumbent[0]
                self.incumbent = keep_best_search(self.incumbent, ended, restarted)
                if self.normalizer is not None:
                    self._keep_map(self.incumbent[0] != previous)
                if it == self.last_iteration:  # the last update: end on the best search
                    self.live = (torch.tensor(it), hp.eta.detach().clone(), hp.tau.detach().clone())
                    last = torch.where(restarted, torch.full_like(ended[0], -math.inf), ended[0])
                    back = self.incumbent[0] > last
                    best_eta, best_tau = self._in_present_map(self.incumbent[1], self.incumbent[2])
                    hp.eta.copy_(torch.where(back.unsqueeze(-1), best_eta, hp.eta.detach()))
                    hp.tau.copy_(torch.where(back.unsqueeze(-1), best_tau, hp.tau.detach()))
                    diag["ended_on_best"] = back  # trials sent back to their best search
        return {"restarted": restarted, **diag}

    def _present_map(self) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.normalizer
        shape = (*self.best_return.shape, n.obs_dim)
        return (n.loc.to(self.best_return.dtype).expand(shape).clone(), n.scale.to(self.best_return.dtype).expand(shape).clone())

    def _keep_map(self, taken: torch.Tensor) -> None:
        """The observation map of each trial whose incumbent was just replaced (all on first use)."""
        now = self._present_map()
        if self.incumbent_map is None:
            self.incumbent_map = now
            return
        self.incumbent_map = tuple(torch.where(taken.unsqueeze(-1), b, a) for a, b in zip(self.incumbent_map, now))

    def _in_present_map(self, eta: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.normalizer is None or self.incumbent_map is None:
            return eta, tau
        from pgpe_rl.envs import remap_linear_tau, remap_linear_theta

        (loc, scale), (loc_now, scale_now) = self.incumbent_map, self._present_map()
        eta_now = remap_linear_theta(eta, loc, scale, loc_now, scale_now, self.action_dim, bias=self.bias)[0]
        return eta_now, remap_linear_tau(tau, loc, scale, loc_now, scale_now, self.action_dim, bias=self.bias)

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"best_return": self.best_return.clone(), "low": self.low.clone(), "stale": self.stale.clone()}
        if self.incumbent is not None:
            state["incumbent"] = [t.clone() for t in self.incumbent]
        if self.incumbent_map is not None:
            state["incumbent_map"] = [t.clone() for t in self.incumbent_map]
        if self.live is not None:
            state["live"] = [t.clone() for t in self.live]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.best_return = state["best_return"].clone()
        self.low = state["low"].clone() if "low" in state else self.best_return.clone()
        self.stale = state["stale"].clone()
        # a checkpoint written before the options were pieces always held an incumbent
        if self.keep_best and "incumbent" in state:
            self.incumbent = tuple(t.clone() for t in state["incumbent"])
        # a checkpoint from before the maps were kept: the next replacement sets them (until then
        # the kept η is taken as of the present map, as it was before)
        self.incumbent_map = tuple(t.clone() for t in state["incumbent_map"]) if "incumbent_map" in state else None
        # a finished run resumed with more iterations (pgpe-train resume=<dir> iterations=N): it goes on
        # from the search as it was, not from the best one it ended on, as a run started with N does
        # (before session 44 it went on from the best: other steps from there on). The checkpoint's own
        # ρ stays the best search's, for load_policy.
        self.live = tuple(t.clone() for t in state["live"]) if "live" in state else None
        if self.live is not None and self.last_iteration is not None and self.last_iteration > int(self.live[0]):
            with torch.no_grad():
                self._params.eta.copy_(self.live[1])
                self._params.tau.copy_(self.live[2])
            self.live = None


def iteration_options(cfg: DictConfig, params: GaussianHyperPolicy | LinearGaussianPolicyParams,
                      normalizer: Any = None, action_dim: int | None = None,
                      tau0: float | torch.Tensor | None = None) -> list[IterationOption]:
    """The options ``cfg`` switches on, in the order they act: the further steps first, then τ's
    growth on a plateau, then the restarts (which judge the iteration's fresh returns).
    ``normalizer``/``action_dim``: the linear policy's observation normaliser, for the restarts'
    kept search (:class:`Restarts`); ``tau0``: the run's τ₀ where it is not the config's scalar
    (``env.tau0_action_fraction``: one per coordinate), which a restart widens τ back to."""
    a = cfg.algo
    opts: list[IterationOption] = []
    if a.optim.updates_per_iteration > 1:
        opts.append(ReweightedSteps(a.optim.updates_per_iteration, a.optim.min_ess))
    pgpe = isinstance(params, GaussianHyperPolicy)  # validate refuses the two below for REINFORCE
    if pgpe and a.explore.growth is not None:
        opts.append(PlateauGrowth(a.explore.growth, a.explore.tau_max, on_policy=a.weighting == "none"))
    if pgpe and a.restart.patience is not None:
        r = a.restart
        scalar_tau0, eta0_std = explore_start(cfg)
        tau0 = scalar_tau0 if tau0 is None else tau0
        opts.append(Restarts(params, patience=r.patience, tau0=tau0, fresh_eta=r.fresh_eta, keep_best=r.keep_best,
                             eta0_std=eta0_std, seed=cfg.seed, last_iteration=cfg.iterations - 1,
                             normalizer=normalizer if r.keep_best else None, action_dim=action_dim,
                             bias=cfg.env.features != "identity", ties_are_progress=ties_are_progress(cfg),
                             skip_late=r.skip_late))
    return opts
