"""Figs 4.14–4.15: 9-DoF humanoid reaching, five methods; a filmstrip of Truncated IW-PGPE-OB.

    python recipes/fig4_14.py             # thesis scale
    python recipes/fig4_14.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_14 import Fig414Config, run

main = recipe_main("fig4_14", Fig414Config, run)

if __name__ == "__main__":
    main()
