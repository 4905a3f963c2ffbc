"""The thesis' experiments (``../shared/EXPERIMENTS.md``), one module per figure or table.

Each module defines a structured-config dataclass and ``run(cfg) -> dict``; the recipe
``recipes/<id>.py`` is the Hydra app that calls it. Every run writes ``<id>.csv`` (the numbers
behind the figure), ``<id>.png`` and ``<id>.json`` (wall time and headline numbers) into its
output directory. Trials are batched tensors, never Python loops.
"""
