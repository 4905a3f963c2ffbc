"""``python -m tests.training._submitit_local ARGS``: the Hydra app ``pgpe-train`` with submitit's
``AutoExecutor`` told to use its local executor, so that ``hydra/launcher=slurm`` runs through the
plugin's *SLURM* launcher (its parameter names, its job array) without a SLURM cluster: the
executor checks every ``slurm_*`` parameter against submitit's SlurmExecutor, then runs the jobs
as local processes."""

from __future__ import annotations

import sys

import submitit


class LocalInsteadOfSlurm(submitit.AutoExecutor):
    def __init__(self, folder, cluster=None, **kwargs):
        assert cluster == "slurm", cluster  # the launcher under test is the SLURM one
        super().__init__(folder, cluster="local", **kwargs)
        print(f"submitit executor: {type(self._executor).__name__} for cluster={cluster!r}", flush=True)


submitit.AutoExecutor = LocalInsteadOfSlurm

if __name__ == "__main__":
    from pgpe_rl.train import main

    sys.argv = ["pgpe-train", *sys.argv[1:]]
    main()
