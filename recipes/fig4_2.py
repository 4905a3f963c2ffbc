"""Figure 4.2: the largest importance weight among the reused samples over iterations (20 runs).

    python recipes/fig4_2.py             # thesis scale (20 runs, 20 iterations)
    python recipes/fig4_2.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_2 import Fig42Config, run

main = recipe_main("fig4_2", Fig42Config, run)

if __name__ == "__main__":
    main()
