"""Fig. 3.6: cart-pole swing-up learning curves of the seven Chapter 3 methods.

    python recipes/fig3_6.py             # thesis scale (10 trials, N = 100, 100 test episodes)
    python recipes/fig3_6.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig3_6 import Fig36Config, run

main = recipe_main("fig3_6", Fig36Config, run)

if __name__ == "__main__":
    main()
