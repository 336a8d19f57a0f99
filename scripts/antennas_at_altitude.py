#!/usr/bin/env python
"""How much the base-station antenna matters to a UAV: isotropic against 3GPP sectors, by altitude.

The default scenario (pisa-like city, five sites) traced with two reflections, once with
isotropic antennas (sinroute's default; the paper does not say which it used) and once with each site split into three TR 38.901
sectors (8 dBi, 65 degree beams, azimuths 30, 150 and 270 degrees, mechanical downtilt
``--downtilt``, the power split evenly so that a site radiates the same total), at several
altitudes. Printed per case: the median and 10th percentile of SINR, the median received power of
the serving station, and the share of cells a sector serves from outside its half-power beam
(more than 3 dB below its 8 dBi peak towards the cell; TR 38.901's element has no separate
sidelobes, only a main lobe falling to a 30 dB floor). Writes ``antennas.json`` and one SINR map per case.

    python scripts/antennas_at_altitude.py [--altitudes 30,150] [--downtilt 10] [--out runs/antennas]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def off_beam_share(channel_map, scenario) -> float:
    """Share of covered cells whose serving sector sees the cell more than 3 dB below its peak."""
    if scenario.tx[0].antenna != "tr38901":
        return 0.0
    gx, gy = np.meshgrid(channel_map.x_m, channel_map.y_m)
    cells = np.column_stack([gx.ravel(), gy.ravel(), np.broadcast_to(channel_map.z_m, gx.shape).ravel()])
    serving = channel_map.serving.ravel()
    side = []
    for k in np.flatnonzero(serving >= 0):
        tx = scenario.tx[serving[k]]
        d = cells[k] - channel_map.tx_xyz_m[serving[k]]
        gain_db = 10 * np.log10(tx.tx_antenna.gain((d / np.linalg.norm(d))[None])[0])
        side.append(gain_db < 8.0 - 3.0)
    return float(np.mean(side)) if side else 0.0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--altitudes", default="30,150", help="comma-separated altitudes [m] (default 30,150)")
    parser.add_argument("--downtilt", type=float, default=10.0, help="mechanical downtilt of the sectors [deg]")
    parser.add_argument("--out", type=Path, default=Path("runs/antennas"))
    args = parser.parse_args(argv)

    from maps.procedural import procedural_city
    from planner.plots import plot_sinr_paths
    from raytrace.scenario import default_scenario, sectorised
    from raytrace.tracer import trace

    args.out.mkdir(parents=True, exist_ok=True)
    city = procedural_city("pisa-like", seed=0)
    base = default_scenario()
    cases = {"isotropic": base, f"3 sectors, {args.downtilt:g} deg downtilt": sectorised(base, args.downtilt)}
    rows = []
    print(f"{'antennas':<28} {'altitude':>8} {'median SINR':>11} {'p10 SINR':>9} {'median P_serv':>13} {'off-beam':>8}")
    for name, scenario in cases.items():
        for altitude in [float(a) for a in args.altitudes.split(",")]:
            s = replace(scenario, grid=replace(scenario.grid, altitude_m=altitude))
            cm = trace(city, s, progress=False)
            sinr = cm.sinr_db[np.isfinite(cm.sinr_db)]
            serving_power = np.take_along_axis(cm.rx_power_dbm, np.maximum(cm.serving, 0)[None], axis=0)[0]
            row = {"antennas": name, "altitude_m": altitude, "median_sinr_db": float(np.median(sinr)),
                   "p10_sinr_db": float(np.percentile(sinr, 10)),
                   "median_serving_power_dbm": float(np.median(serving_power[cm.serving >= 0])),
                   "off_beam_served_share": off_beam_share(cm, s)}
            rows.append(row)
            stem = f"{'iso' if name == 'isotropic' else 'sectors'}_{altitude:g}m"
            plot_sinr_paths(cm, {}, args.out / f"{stem}.png", title=f"{name}, {altitude:g} m")
            print(f"{name:<28} {altitude:>7g}m {row['median_sinr_db']:>9.2f}dB {row['p10_sinr_db']:>7.2f}dB "
                  f"{row['median_serving_power_dbm']:>10.1f}dBm {100 * row['off_beam_served_share']:>7.0f}%", flush=True)
    (args.out / "antennas.json").write_text(json.dumps({"downtilt_deg": args.downtilt, "rows": rows}, indent=2) + "\n")
    print(f"antennas.json and the SINR maps in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
