"""Fig. 3.2: variance of the mean-parameter gradient along the policy-update iterations (toy task).

    python recipes/fig3_2.py             # thesis scale (20 repetitions × 50 probes, 50 iterations)
    python recipes/fig3_2.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig3_2 import Fig32Config, run

main = recipe_main("fig3_2", Fig32Config, run)

if __name__ == "__main__":
    main()
