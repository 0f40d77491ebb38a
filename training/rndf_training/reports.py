"""Human-readable reports (markdown) of datasets."""

from __future__ import annotations

from rndf_training.dataset import Dataset

__all__ = ["statistics_markdown"]


def statistics_markdown(dataset: Dataset, stats: dict) -> str:
    m = dataset.manifest
    lines = [
        f"# Dataset {dataset.root}",
        "",
        f"robot {m['robot']['name']} (URDF sha256 {m['robot']['urdf_sha256'][:12]}), seed {m['seed']}, "
        f"{stats['n_configs']} configurations x {m['points_per_config']} points = "
        f"{stats['n_samples']} samples",
        "",
        f"- inside the robot (min over links < 0): {stats['inside_fraction']:.3f}",
        f"- within 30 mm of the robot surface: {stats['within_30mm_fraction']:.3f}",
        f"- within 100 mm: {stats['within_100mm_fraction']:.3f}",
        "- point kinds: " + ", ".join(f"{k} {v}" for k, v in stats["kinds"].items()),
        f"- signed distance range: {stats['sdf_range_m'][0]:.3f} .. {stats['sdf_range_m'][1]:.3f} m",
        "",
        "| link | drawn for link | closest link | inside link | within 100 mm of link |",
        "|---|---|---|---|---|",
    ]
    for r in stats["per_link"]:
        lines.append(f"| {r['link']} | {r['drawn_for_link']} | {r['closest_link']} | {r['inside']} "
                     f"| {r['close_100mm']} |")
    lines += ["", "| joint | sampled range (rad) | min | max | emptiest / fullest of 10 bins |",
              "|---|---|---|---|---|"]
    for c in stats["joint_coverage"]:
        lo, hi = c["sampled_range"]
        lines.append(f"| {c['joint']} | {lo:.3f} .. {hi:.3f} | {c['min']:.3f} | {c['max']:.3f} "
                     f"| {c['bin_share_min']:.3f} / {c['bin_share_max']:.3f} |")
    return "\n".join(lines)
