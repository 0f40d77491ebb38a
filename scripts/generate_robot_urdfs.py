"""Write the generated robot URDFs in rndf/robots/ (the Allegro chain models, iiwa-allegro).

    python scripts/generate_robot_urdfs.py            # rewrite them
    python scripts/generate_robot_urdfs.py --check    # exit 1 if one is not current
"""

from __future__ import annotations

import argparse
import sys

from rndf.arm_hand import generated_urdfs
from rndf.assets import ROBOTS_DIR, resolve_preset


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check that the files are current")
    args = parser.parse_args()
    files = generated_urdfs(resolve_preset("iiwa").urdf_path, resolve_preset("allegro").urdf_path)
    stale = [name for name, text in files.items()
             if not (ROBOTS_DIR / name).is_file() or (ROBOTS_DIR / name).read_text() != text]
    if args.check:
        for name in stale:
            print(f"rndf/robots/{name} is not current: run python scripts/generate_robot_urdfs.py",
                  file=sys.stderr)
        return 1 if stale else 0
    ROBOTS_DIR.mkdir(exist_ok=True)
    for name, text in files.items():
        (ROBOTS_DIR / name).write_text(text)
        print(f"wrote rndf/robots/{name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
