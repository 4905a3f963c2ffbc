"""Figure 4.5: expected return over iterations on the toy task, six PGPE methods, 20 runs.

    python recipes/fig4_5.py             # thesis scale (20 runs, 100 test episodes)
    python recipes/fig4_5.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_5 import Fig45Config, run

main = recipe_main("fig4_5", Fig45Config, run)

if __name__ == "__main__":
    main()
