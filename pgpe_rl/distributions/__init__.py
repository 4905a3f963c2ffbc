"""The hyper-policy p(θ|ρ) of PGPE and the parameters of the Gaussian policy of REINFORCE."""

from __future__ import annotations

from pgpe_rl.distributions.gaussian import GaussianHyperPolicy, LinearGaussianPolicyParams

__all__ = ["GaussianHyperPolicy", "LinearGaussianPolicyParams"]
