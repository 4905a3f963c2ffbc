"""Table 4.1: measured variance reduction by the optimal baseline vs the bounds of Thm 4.3.

    python recipes/table4_1.py             # thesis scale (100 trials)
    python recipes/table4_1.py quick=true  # smoke version
"""

from pgpe_rl.experiments.common import recipe_main
from pgpe_rl.experiments.table4_1 import Table41Config, run

main = recipe_main("table4_1", Table41Config, run)

if __name__ == "__main__":
    main()
