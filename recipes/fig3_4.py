"""Fig. 3.4: return after 50 iterations against the number of episodes N (toy task).

    python recipes/fig3_4.py             # thesis scale (20 runs, 50 iterations, two init ranges)
    python recipes/fig3_4.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig3_4 import Fig34Config, run

main = recipe_main("fig3_4", Fig34Config, run)

if __name__ == "__main__":
    main()
