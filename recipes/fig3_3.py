"""Fig. 3.3: (η, τ) paths of PGPE-MB and PGPE-OB over the contour of J(η, τ) (toy task).

    python recipes/fig3_3.py             # thesis scale (3 starts, 50 iterations; 20 paths per start)
    python recipes/fig3_3.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig3_3 import Fig33Config, run

main = recipe_main("fig3_3", Fig33Config, run)

if __name__ == "__main__":
    main()
