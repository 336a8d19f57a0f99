#!/usr/bin/env python
"""Path by path against Wireless InSite: every path of an InSite ``paths`` p2m file matched to
sinroute's path to the same receiver with the same interactions (LOS, R, R-R, D, R-D, D-R) at the
same points, and the power and delay differences per mechanism.

sinroute traces the InSite project (its city, terrain, materials and transmitters) at the
receivers of the paths file (where each receiver's paths end), with two reflections and one
diffraction. An InSite path is matched when sinroute has a path of that receiver with the same
interaction sequence whose interaction points each lie within ``--tolerance-m`` (default 1 m) of
InSite's; the nearest such path is taken. Paths of mechanisms sinroute does not trace (diffuse
scattering DS, three or more interactions, two diffractions) are counted apart; so are paths
whose interaction points lie off the project's geometry (more than 5 cm from every face: objects
of another run, such as the Rosslyn export's cars, which its files do not hold).

Default: the 5gm-rwi Rosslyn project of ``../shared/data`` (60 GHz). Writes ``--out``
(default ``runs/compare_paths_insite``): ``paths.json`` (the table and every matched pair).

    python scripts/compare_paths_insite.py [--project DIR] [--paths FILE] [--out DIR]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ROSSLYN = (ROOT.parent / "shared" / "data" / "insite" / "lasseufpa__5gm-rwi-simulation" / "example"
           / "2018_02_04_insiteproject_ita")
TRACED = ("", "R", "R-R", "D", "R-D", "D-R")


def _off_geometry(city, points: np.ndarray, tolerance_m: float = 0.05) -> np.ndarray:
    """Whether each point lies farther than ``tolerance_m`` from every face of the city."""
    import trimesh

    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    _, distance, _ = trimesh.proximity.closest_point(city.mesh, points)
    return distance > tolerance_m


def compare(project: Path, paths_file: Path, tolerance_m: float) -> dict:
    from raytrace.insite_project import load_insite_project
    from raytrace.paths import read_paths_p2m
    from raytrace.scenario import RxPoint
    from raytrace.tracer import ground_elevation_m, trace

    city, scenario, _ = load_insite_project(project, max_reflections=2, max_diffractions=1)
    insite = read_paths_p2m(paths_file)
    num_rx = int(insite.rx.max()) + 1
    ends = np.array([insite.vertices(int(np.flatnonzero(insite.rx == r)[0]))[-1] for r in range(num_rx)])
    heights = ends[:, 2] - ground_elevation_m(city, ends[:, :2])
    scenario = replace(scenario, rx=tuple(RxPoint(float(x), float(y), float(h)) for (x, y, _), h in zip(ends, heights)))
    _, ours = trace(city, scenario, progress=False, return_paths=True)

    pairs, rows = [], collections.defaultdict(lambda: collections.Counter())
    for i in range(insite.num_paths):
        kind = str(insite.interactions[i])
        points = insite.vertices(i)[1:-1]
        label = kind or "LOS"
        rows[label]["insite"] += 1
        if kind not in TRACED:
            rows[label]["not traced by sinroute"] += 1
            continue
        if _off_geometry(city, points).any():
            rows[label]["off the project's geometry"] += 1
            continue
        candidates = np.flatnonzero((ours.rx == insite.rx[i]) & (ours.tx == insite.tx[i]) & (ours.interactions == kind))
        best, best_distance = None, np.inf
        for j in candidates:
            distance = float(np.max(np.linalg.norm(ours.vertices(int(j))[1:-1] - points, axis=1))) if len(points) else 0.0
            if distance < best_distance:
                best, best_distance = int(j), distance
        if best is None or best_distance > tolerance_m:
            rows[label]["missed by sinroute"] += 1
            continue
        rows[label]["matched"] += 1
        pairs.append({"kind": label, "rx": int(insite.rx[i]), "point_distance_m": best_distance,
                      "power_diff_db": float(ours.power_dbm[best] - insite.power_dbm[i]),
                      "delay_diff_ns": float((ours.delay_s[best] - insite.delay_s[i]) * 1e9)})
    table = []
    traced_labels = [k or "LOS" for k in TRACED]
    for label in sorted(rows, key=lambda k: (k not in traced_labels, traced_labels.index(k) if k in traced_labels
                                             else len(k.split("-")), k)):
        counts = rows[label]
        matched = [p for p in pairs if p["kind"] == label]
        power = np.array([p["power_diff_db"] for p in matched])
        delay = np.array([p["delay_diff_ns"] for p in matched])
        table.append({
            "mechanism": label, "insite_paths": counts["insite"], "matched": counts["matched"],
            "missed_by_sinroute": counts["missed by sinroute"], "off_geometry": counts["off the project's geometry"],
            "not_traced": counts["not traced by sinroute"],
            "max_point_distance_m": max((p["point_distance_m"] for p in matched), default=None),
            "power_diff_median_db": float(np.median(power)) if power.size else None,
            "power_abs_diff_p90_db": float(np.percentile(np.abs(power), 90)) if power.size else None,
            "delay_diff_median_ns": float(np.median(delay)) if delay.size else None,
            "delay_abs_diff_max_ns": float(np.abs(delay).max()) if delay.size else None,
        })
    extra = collections.Counter(str(k) or "LOS" for k in ours.interactions)
    return {"project": str(project), "paths_file": str(paths_file), "tolerance_m": tolerance_m,
            "receivers": num_rx, "table": table, "sinroute_paths_by_kind": dict(sorted(extra.items())),
            "pairs": pairs}



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--project", type=Path, default=ROSSLYN)
    parser.add_argument("--paths", type=Path, help="the paths p2m file (default: the project's model.paths.*.p2m)")
    parser.add_argument("--tolerance-m", type=float, default=1.0)
    parser.add_argument("--out", type=Path, default=Path("runs/compare_paths_insite"))
    args = parser.parse_args(argv)
    paths_file = args.paths or next(iter(sorted(args.project.rglob("*.paths.*.p2m"))), None)
    if paths_file is None:
        raise SystemExit(f"no paths p2m file under {args.project}; give --paths")
    result = compare(args.project, paths_file, args.tolerance_m)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "paths.json").write_text(json.dumps(result, indent=1))
    print("| mechanism | InSite paths | matched | missed by sinroute | off the geometry | not traced | power, sinroute - "
          "InSite: median (90th pct of abs) | delay difference: median (max abs) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for row in result["table"]:
        power = "-" if row["power_diff_median_db"] is None else \
            f"{row['power_diff_median_db']:+.2f} dB ({row['power_abs_diff_p90_db']:.2f} dB)"
        delay = "-" if row["delay_diff_median_ns"] is None else \
            f"{row['delay_diff_median_ns']:+.3f} ns ({row['delay_abs_diff_max_ns']:.3f} ns)"
        print(f"| {row['mechanism']} | {row['insite_paths']} | {row['matched']} | {row['missed_by_sinroute']} | "
              f"{row['off_geometry']} | {row['not_traced']} | {power} | {delay} |")
    print(f"sinroute's paths to the same receivers: {result['sinroute_paths_by_kind']}")
    print(f"wrote {args.out / 'paths.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
