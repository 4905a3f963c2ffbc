"""Pure tensor math of the thesis: one function per equation (no TorchRL, no TensorDict).

Shapes follow ``docs/DESIGN.md``: leading trial dims ``*B``, samples on dim −2 (θ) / −1 (scalars).
"""

from __future__ import annotations

from pgpe_rl.estimators.baselines import (
    advantage_coefficients,
    leave_one_out_weighted_mean_log_space,
    moving_average_baseline,
    optimal_constant_baseline,
    weighted_mean_log_space,
)
from pgpe_rl.estimators.bounds import (
    excess_variance,
    expected_sq_score_norm,
    inverse_variance_trace,
    iw_pgpe_ob_reduction_bounds,
    iw_pgpe_ob_variance_upper_bounds,
    iw_pgpe_variance_upper_bounds,
    ob_variance_upper_bounds,
    pgpe_ob_reduction_bounds,
    pgpe_variance_upper_bounds,
    reinforce_ob_reduction_bounds,
    reinforce_variance_bounds,
)
from pgpe_rl.estimators.importance import (
    effective_sample_size,
    iw_pgpe_gradient,
    iw_pgpe_ob_gradient,
    log_importance_weights,
    log_importance_weight_range,
    self_normalize_log_weights,
    truncate_log_weights,
)
from pgpe_rl.estimators.nac import DEFAULT_RIDGE, enac_gradient, enac_regression, flat_trajectory_scores
from pgpe_rl.estimators.pgpe import (
    RhoGradient,
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    score_gradient,
    symmetric_coefficients,
    symmetric_optimal_baseline,
    symmetric_pgpe_gradient,
    symmetric_split,
)
from pgpe_rl.estimators.reinforce import (
    PolicyGradient,
    reinforce_gradient,
    reinforce_optimal_baseline,
    trajectory_log_weights,
    trajectory_scores,
)
from pgpe_rl.estimators.rwr import RewardTransform, rwr_return_log_weights, rwr_update
from pgpe_rl.estimators.scores import (
    hyper_log_prob,
    hyper_log_prob_terms,
    hyper_score,
    policy_log_prob,
    policy_mean,
    policy_score,
)
from pgpe_rl.estimators.shaping import centered_ranks, natural_gradient_scale
from pgpe_rl.estimators.updates import (
    DEFAULT_TAU_FLOOR,
    adaptive_step,
    bound_relative_change,
    clamp_tau,
    fisher_normalized_step,
    normalized_step_size,
    plateau_tau_growth,
)

__all__ = [
    "DEFAULT_RIDGE",
    "DEFAULT_TAU_FLOOR",
    "PolicyGradient",
    "RewardTransform",
    "RhoGradient",
    "adaptive_step",
    "fisher_normalized_step",
    "plateau_tau_growth",
    "advantage_coefficients",
    "bound_relative_change",
    "centered_ranks",
    "clamp_tau",
    "effective_sample_size",
    "enac_gradient",
    "enac_regression",
    "excess_variance",
    "expected_sq_score_norm",
    "flat_trajectory_scores",
    "hyper_log_prob",
    "hyper_log_prob_terms",
    "hyper_score",
    "inverse_variance_trace",
    "iw_pgpe_gradient",
    "iw_pgpe_ob_gradient",
    "iw_pgpe_ob_reduction_bounds",
    "iw_pgpe_ob_variance_upper_bounds",
    "iw_pgpe_variance_upper_bounds",
    "leave_one_out_weighted_mean_log_space",
    "log_importance_weights",
    "log_importance_weight_range",
    "moving_average_baseline",
    "natural_gradient_scale",
    "normalized_step_size",
    "ob_variance_upper_bounds",
    "optimal_constant_baseline",
    "pgpe_gradient",
    "pgpe_ob_reduction_bounds",
    "pgpe_optimal_baseline",
    "pgpe_optimal_baseline_blockwise",
    "pgpe_optimal_baseline_per_coordinate",
    "pgpe_variance_upper_bounds",
    "policy_log_prob",
    "policy_mean",
    "policy_score",
    "reinforce_gradient",
    "reinforce_ob_reduction_bounds",
    "reinforce_optimal_baseline",
    "reinforce_variance_bounds",
    "rwr_return_log_weights",
    "rwr_update",
    "score_gradient",
    "self_normalize_log_weights",
    "symmetric_coefficients",
    "symmetric_optimal_baseline",
    "symmetric_pgpe_gradient",
    "symmetric_split",
    "trajectory_log_weights",
    "trajectory_scores",
    "truncate_log_weights",
    "weighted_mean_log_space",
]
