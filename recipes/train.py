"""Train one method on one task: the Hydra app over configs/ (same as the ``pgpe-train`` command).

    python recipes/train.py                                  # the main job: IW-PGPE-OB, mountain car
    python recipes/train.py algo=pgpe_ob env=toy episodes=10 iterations=50
    python recipes/train.py -m seed=0,1,2                   # one run per seed
    python recipes/train.py resume=outputs/<date>/<run>     # continue a killed run
"""

from pgpe_rl.train import main

if __name__ == "__main__":
    main()
