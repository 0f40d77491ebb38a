"""Print the markdown table of docs/grasp/README.md from `rndf-grasp eval --summary` files.

python scripts/grasp_table.py docs/grasp/results/*.summary.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

COLUMNS = [
    ("grasp", lambda s: s["grasp_type"]),
    ("backend", lambda s: s["backend"]),
    ("scenes", lambda s: str(s["scenes"])),
    ("held (PyBullet)", lambda s: "not run" if s["held"] is None else f"{100 * s['held']:.0f} %"),
    ("collision-free (exact)", lambda s: f"{100 * s['collision_free']:.0f} %"),
    ("force closure (exact)", lambda s: f"{100 * s['force_closure']:.0f} %"),
    (
        "antipodal tips (exact, pinch)",
        lambda s: f"{100 * s['antipodal']:.0f} %" if s["grasp_type"] == "pinch" and "antipodal" in s else "-",
    ),
    ("all contacts within 5 mm", lambda s: f"{100 * s['all_contacts_within_5mm']:.0f} %"),
    ("contact links within 5 mm (mean)", lambda s: f"{100 * s['contacts_within_5mm_mean']:.0f} %"),
    ("penetration, mean (mm)", lambda s: f"{s['penetration_mm_mean']:.1f}"),
    ("plan time median / p90 (s)", lambda s: f"{s['plan_seconds_median']:.1f} / {s['plan_seconds_p90']:.1f}"),
    ("calls per grasp (median)", lambda s: f"{s['calls_median']:.0f}"),
]


def main(paths: list[str]) -> int:
    summaries = [json.loads(Path(p).read_text()) for p in paths]
    print("| " + " | ".join(name for name, _ in COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for summary in summaries:
        print("| " + " | ".join(cell(summary) for _, cell in COLUMNS) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
