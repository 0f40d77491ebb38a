"""Write the iiwa-allegro composite description beside the bundled models.

    python scripts/make_composite.py                       # rndf/models/iiwa-allegro.composite.json
    python scripts/make_composite.py --arm iiwa-rndf-k128.safetensors --out DIR/iiwa-allegro.composite.json
    python scripts/make_composite.py --adapter 0.012       # a 12 mm adapter plate between flange and palm

The description names the arm checkpoint and the hand's chain checkpoints (chains/, relative to
the description's folder), the mount (rndf.arm_hand.default_mount: the palm's base face on the
flange face, plus --adapter metres) and every chain's mount in the hand frame; it is loaded and
checked here before it is written (rndf.composite.load_composite), so a missing or mismatched
checkpoint fails now, not in the server.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rndf.arm_hand import composite_description, default_mount
from rndf.bundled import bundled_model_dir
from rndf.checkpoint import CheckpointError, read_metadata
from rndf.composite import load_composite


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arm", default="iiwa-rndf-k64.safetensors",
                        help="the arm checkpoint, relative to the output's folder")
    parser.add_argument("--out", type=Path, default=bundled_model_dir() / "iiwa-allegro.composite.json")
    parser.add_argument("--adapter", type=float, default=0.0, help="adapter plate thickness (m)")
    parser.add_argument("--model-version", default="1.0.0")
    args = parser.parse_args()
    folder = args.out.parent
    arm_robot = read_metadata(folder / args.arm)["robot"]
    description = composite_description(arm_checkpoint=args.arm, arm_urdf_sha256=arm_robot["urdf_sha256"],
                                        model_version=args.model_version, mount=default_mount(args.adapter))
    scratch = args.out.with_name(args.out.name + ".check.composite.json")
    description.write(scratch)
    try:
        composite = load_composite(scratch)
    except CheckpointError as exc:
        print(f"make_composite: {exc}", file=sys.stderr)
        return 1
    finally:
        scratch.unlink(missing_ok=True)
    description.write(args.out)
    print(f"wrote {args.out}: {composite.n_joints} joints, {composite.n_links} links "
          f"({composite.architecture})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
