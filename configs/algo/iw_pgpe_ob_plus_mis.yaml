# IW-PGPE-OB+ with multiple importance weights: every record of the window weighed against the
# mixture of the window's samplers (the balance heuristic, Veach & Guibas 1995; Jie & Abbeel
# 2010) instead of its own sampler alone (pgpe_rl.estimators.mixture_log_prob). Beyond the
# thesis; a measured variant (docs/gym.md), not the shipped default.
defaults:
  - iw_pgpe_ob_plus
  - _self_
name: IW-PGPE-OB+-MIS  # hyphens, no spaces: the name is part of the run directory (hydra.run.dir)
proposal: mixture
