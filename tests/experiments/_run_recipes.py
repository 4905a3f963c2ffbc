"""Run several recipes' quick versions one after another in this one process, as
``python recipes/<id>.py quick=true hydra.run.dir=<out>/<id>`` would (``runpy``, ``sys.argv``);
write each one's outcome (exit status and, on failure, the traceback) to ``<out>/outcomes.json``.

    python tests/experiments/_run_recipes.py <out> <id> [<id> ...]

``tests/experiments/test_recipes.py`` uses it so that the suite pays for one interpreter and one
import of torch, not one per recipe; one recipe still runs as its own process there.
"""

from __future__ import annotations

import json
import os
import runpy
import sys
import traceback

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(out: str, ids: list[str]) -> None:
    outcomes = {}
    argv, cwd = sys.argv, os.getcwd()
    for rid in ids:
        path = os.path.join(REPO, "recipes", f"{rid}.py")
        sys.argv = [path, "quick=true", f"hydra.run.dir={os.path.join(out, rid)}"]
        code, error = 0, None
        try:
            runpy.run_path(path, run_name="__main__")
        except SystemExit as e:  # Hydra exits 1 on an error it has reported
            code = e.code if isinstance(e.code, int) else 1
            error = f"SystemExit({e.code!r})"
        except BaseException:  # noqa: BLE001 — recorded, and the next recipe still runs
            code, error = 1, traceback.format_exc()
        finally:
            sys.argv = argv
            os.chdir(cwd)
        outcomes[rid] = {"returncode": code, "error": error}
        with open(os.path.join(out, "outcomes.json"), "w") as f:
            json.dump(outcomes, f, indent=2)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
