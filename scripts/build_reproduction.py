"""Assemble REPRODUCTION.md from docs/reproduction/: the summary, then one section per experiment
id in the order of EXPERIMENTS.md.

    python scripts/build_reproduction.py

Each ``docs/reproduction/<id>.md`` is written next to the recipe's numbers (claim, measurement,
verdict, command, wall time); this script only concatenates them and fixes relative links, so that
the sections and REPRODUCTION.md cannot drift apart.
"""

from __future__ import annotations

import os
import re
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ORDER = [
    "table3_1", "fig3_1", "fig3_2", "fig3_3", "fig3_4", "fig3_6",
    "fig4_1", "fig4_2", "table4_1", "fig4_3", "fig4_4", "fig4_5", "fig4_7",
    "fig4_9", "fig4_12", "fig4_14",
]


def _relink(text: str) -> str:
    text = text.replace("](../figures/", "](docs/figures/")
    # links between sections ("[T3.1](table3_1.md)") become links into docs/reproduction/
    return re.sub(r"\]\(([a-z0-9_]+\.md)\)", r"](docs/reproduction/\1)", text)


def build() -> str:
    """The text of REPRODUCTION.md; ``FileNotFoundError`` naming the missing sections."""
    src = os.path.join(REPO, "docs", "reproduction")
    missing = [i for i in ORDER if not os.path.exists(os.path.join(src, f"{i}.md"))]
    if missing:
        raise FileNotFoundError(f"missing sections in docs/reproduction: {missing}")
    with open(os.path.join(src, "_summary.md")) as f:
        parts = [_relink(f.read()).rstrip() + "\n"]
    for rid in ORDER:
        with open(os.path.join(src, f"{rid}.md")) as f:
            body = f.read().rstrip() + "\n"
        # every heading one level down, under the document's title
        body = re.sub(r"^(#+) ", r"#\1 ", body, flags=re.M)
        parts.append(_relink(body))
    return "\n".join(parts)


def main() -> int:
    try:
        text = build()
    except FileNotFoundError as exc:
        print(exc, file=sys.stderr)
        return 1
    with open(os.path.join(REPO, "REPRODUCTION.md"), "w") as f:
        f.write(text)
    print(f"wrote REPRODUCTION.md ({len(ORDER)} sections)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
