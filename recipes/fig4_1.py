"""Figure 4.1: variance and squared bias of the η-gradient of six PGPE methods under data reuse.

    python recipes/fig4_1.py             # thesis scale (M = 10 000 trials, 20 iterations)
    python recipes/fig4_1.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_1 import Fig41Config, run

main = recipe_main("fig4_1", Fig41Config, run)

if __name__ == "__main__":
    main()
