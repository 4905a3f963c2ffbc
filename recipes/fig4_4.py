"""Figure 4.4: directions of gradients estimated from N′ = 10 off-policy samples vs the true
gradient (NIW-PGPE, IW-PGPE, IW-PGPE-OB; 20 seeds).

    python recipes/fig4_4.py             # thesis scale
    python recipes/fig4_4.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_4 import Fig44Config, run

main = recipe_main("fig4_4", Fig44Config, run)

if __name__ == "__main__":
    main()
