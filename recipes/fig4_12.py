"""Figs 4.12–4.13: 4-DoF humanoid reaching, four methods; a filmstrip and the joint order of IW-PGPE-OB.

    python recipes/fig4_12.py             # thesis scale
    python recipes/fig4_12.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_12 import Fig412Config, run

main = recipe_main("fig4_12", Fig412Config, run)

if __name__ == "__main__":
    main()
