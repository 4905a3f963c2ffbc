"""Table 3.1: variance and bias of the gradient estimates of the seven Chapter 3 methods (toy task).

    python recipes/table3_1.py             # thesis scale (100 runs, N = 100, T ∈ {10, 50})
    python recipes/table3_1.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.table3_1 import Table31Config, run

main = recipe_main("table3_1", Table31Config, run)

if __name__ == "__main__":
    main()
