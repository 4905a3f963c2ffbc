"""Fig. 3.1: variance of the mean-parameter gradient against the discount factor γ (toy task).

    python recipes/fig3_1.py             # thesis scale (100 runs, N = 100)
    python recipes/fig3_1.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig3_1 import Fig31Config, run

main = recipe_main("fig3_1", Fig31Config, run)

if __name__ == "__main__":
    main()
