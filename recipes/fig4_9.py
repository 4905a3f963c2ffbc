"""Figs 4.9–4.11: 2-DoF humanoid reaching, four methods; traces and a filmstrip of IW-PGPE-OB.

    python recipes/fig4_9.py             # thesis scale (10 trials, 50 iterations)
    python recipes/fig4_9.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_9 import Fig49Config, run

main = recipe_main("fig4_9", Fig49Config, run)

if __name__ == "__main__":
    main()
