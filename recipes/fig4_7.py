"""Figure 4.7: mountain car, 7 methods, expected return over iterations (10 trials).

    python recipes/fig4_7.py             # thesis scale (10 trials, 100 iterations)
    python recipes/fig4_7.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_7 import Fig47Config, run

main = recipe_main("fig4_7", Fig47Config, run)

if __name__ == "__main__":
    main()
