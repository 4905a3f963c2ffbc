"""Figure 4.3: trajectories of ρ = (η, τ) over the contour of J(η, τ), NIW-PGPE / IW-PGPE /
IW-PGPE-OB, N = 10 × 20 iterations and N = 1 × 200 iterations.

    python recipes/fig4_3.py             # thesis scale (plus 20 paths per start for the numbers)
    python recipes/fig4_3.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.fig4_3 import Fig43Config, run

main = recipe_main("fig4_3", Fig43Config, run)

if __name__ == "__main__":
    main()
