#!/usr/bin/env python
"""Trace the same scene with sinroute and with Sionna RT's PathSolver, side by side.

Sionna's ``munich`` scene at 28 GHz; five transmitters 25 m above open ground (the open points
nearest to five spread-out targets); 20 x 20 receivers at 150 m with 50 m spacing; isotropic
vertically polarised antennas at both ends; the scene's own ITU-R P.2040 slab materials (0.1 m);
line of sight plus specular reflection (ground included), no refraction, diffraction or
scattering, at each depth asked (default 1 and 2). Sionna runs with ``max_num_paths_per_src=1e7``
(fewer silently drops paths with 400 receivers) and ``samples_per_src`` 1e6.

Each tracer runs in its own process, so wall time and peak memory (ru_maxrss) are each its own.
Sionna is timed twice: the first call includes Dr.Jit's kernel compilation, the second is warm;
the speed-up is quoted against the warm one. sinroute's time is the trace alone (its numba
kernels are compiled at install and cached).

Printed per depth: the median, 90th and 99th percentile of |path gain difference| (dB) over links
both tracers reach (path gain = sum of |a|^2 over a link's paths, i.e. incoherent), the share of
links where exactly one tracer finds no path, paths found by each, both wall times, both peak
memories and the ratio. Targets (issue "ray tracer"): median <= 0.3 dB, 90th percentile <= 1.5 dB,
sinroute's depth-2 trace at least 10x faster than Sionna's PathSolver and under 1 GB.

Needs the ``[sionna]`` extra and Debian's ``libllvm19`` (``apt-get install libllvm19``; LLVM 14 is
refused and 15 crashes on scene load).

    python scripts/crosscheck_sionna.py [--depths 1,2] [--scene munich] [--out runs/crosscheck_sionna]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

TARGETS = [(-300.0, -300.0), (300.0, -300.0), (0.0, 0.0), (-300.0, 300.0), (300.0, 300.0)]
FREQUENCY_HZ = 28e9
TX_HEIGHT_M, RX_ALTITUDE_M = 25.0, 150.0
GRID_N, GRID_CELL_M = 20, 50.0


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def open_ground_sites(city, targets, clearance_m: float = 15.0) -> np.ndarray:
    """For each target (x, y), the nearest point of a 5 m lattice with no building face within
    ``clearance_m`` horizontally (nothing above it, nothing beside it): (n, 2) [m]."""
    from scipy.spatial import cKDTree

    building = city.face_building >= 0
    centres = city.mesh.triangles_center[building][:, :2]
    # sample the building faces densely enough: their vertices and centres
    vertices = city.mesh.vertices[np.unique(city.mesh.faces[building])][:, :2]
    tree = cKDTree(np.vstack([centres, vertices]))
    sites = []
    for x, y in targets:
        gx, gy = np.meshgrid(np.arange(-150, 151, 5.0) + x, np.arange(-150, 151, 5.0) + y)
        points = np.column_stack([gx.ravel(), gy.ravel()])
        free = tree.query(points)[0] > clearance_m
        # and nothing overhead: a vertical ray from 1 m hits no building
        candidates = points[free]
        origins = np.column_stack([candidates, np.full(len(candidates), 1.0)])
        hits = city.mesh.ray.intersects_any(origins, np.tile([0.0, 0.0, 1.0], (len(candidates), 1)))
        candidates = candidates[~hits]
        if len(candidates) == 0:
            raise SystemExit(f"no open ground within 150 m of {(x, y)}")
        sites.append(candidates[np.argmin(np.hypot(candidates[:, 0] - x, candidates[:, 1] - y))])
    return np.asarray(sites)


def _receivers() -> np.ndarray:
    start = -GRID_CELL_M * (GRID_N - 1) / 2
    xs = start + GRID_CELL_M * np.arange(GRID_N)
    gx, gy = np.meshgrid(xs, xs)
    return np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, RX_ALTITUDE_M)])


def worker_sinroute(scene: str, sites: np.ndarray, depth: int, rays: int) -> dict:
    from maps.sources import city_from_sources
    from raytrace.scenario import Grid, Scenario, TracerSettings, Transmitter
    from raytrace.specular import warm_up
    from raytrace.tracer import trace

    warm_up()  # loads the cached kernels (compiles them if the cache is cold)
    city = city_from_sources([f"sionna:{scene}"])
    rx = _receivers()
    scenario = Scenario(
        grid=Grid(x0_m=float(rx[0, 0]), y0_m=float(rx[0, 1]), nx=GRID_N, ny=GRID_N, cell_m=GRID_CELL_M,
                  altitude_m=RX_ALTITUDE_M),
        tx=tuple(Transmitter(f"t{i}", float(x), float(y), TX_HEIGHT_M, 0.0) for i, (x, y) in enumerate(sites)),
        tracer=TracerSettings(max_reflections=depth, ground_reflection=True, combine="incoherent", rays_per_tx=rays),
    )
    started = time.perf_counter()
    channel_map, paths = trace(city, scenario, progress=False, return_paths=True)
    seconds = time.perf_counter() - started
    gain_db = channel_map.rx_power_dbm.reshape(len(sites), -1)  # 0 dBm transmitters: power = path gain
    records = [[int(paths.tx[i]), int(paths.rx[i]), float(paths.power_dbm[i]),
                paths.vertices(i)[1:-1].ravel().tolist()] for i in range(paths.num_paths)]
    return {"seconds": seconds, "peak_mb": _peak_mb(), "gain_db": gain_db.tolist(),
            "paths_by_depth": np.bincount(paths.num_interactions, minlength=depth + 1).tolist(),
            "num_paths": paths.num_paths, "paths": records}


def worker_sionna(scene: str, sites: np.ndarray, depth: int, samples: int) -> dict:
    try:
        import sionna.rt as rt
        from sionna.rt import PathSolver, PlanarArray, Receiver, Transmitter, load_scene
    except Exception as exc:  # noqa: BLE001 - any import failure: say what is needed
        raise SystemExit(f"Sionna RT does not load ({exc}); it needs the [sionna] extra and Debian's libllvm19") from None
    scene_obj = load_scene(getattr(rt.scene, scene), merge_shapes=False)
    scene_obj.frequency = FREQUENCY_HZ
    scene_obj.tx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    scene_obj.rx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    for i, (x, y) in enumerate(sites):
        scene_obj.add(Transmitter(f"t{i}", position=[float(x), float(y), TX_HEIGHT_M]))
    for j, (x, y, z) in enumerate(_receivers()):
        scene_obj.add(Receiver(f"r{j}", position=[float(x), float(y), float(z)]))
    solver = PathSolver()
    options = dict(max_depth=depth, los=True, specular_reflection=True, diffuse_reflection=False, refraction=False,
                   diffraction=False, samples_per_src=samples, max_num_paths_per_src=int(1e7))
    times = []
    for _ in range(2):  # cold (compiles), then warm
        started = time.perf_counter()
        paths = solver(scene_obj, **options)
        a_re, a_im = paths.a
        a = np.array(a_re) + 1j * np.array(a_im)  # [rx, rx_ant, tx, tx_ant, paths]
        times.append(time.perf_counter() - started)
    power = (np.abs(a) ** 2).reshape(a.shape[0], a.shape[1], a.shape[2], a.shape[3], -1).sum(axis=(1, 3, 4))  # [rx, tx]
    with np.errstate(divide="ignore"):
        gain_db = 10 * np.log10(power.T)
    valid = np.array(paths.valid)  # [rx, tx, paths]
    interactions = np.array(paths.interactions)  # [depth, rx, tx, paths]
    depth_of_path = (interactions != 0).sum(axis=0)
    keep = valid & (np.abs(a[:, 0, :, 0]) > 0)
    by_depth = np.bincount(depth_of_path[keep].ravel(), minlength=depth + 1)
    vertices = np.array(paths.vertices)  # [depth, rx, tx, paths, 3]
    records = []
    for r, t, k in zip(*np.nonzero(keep)):
        n = int(depth_of_path[r, t, k])
        records.append([int(t), int(r), float(20 * np.log10(np.abs(a[r, 0, t, 0, k]))),
                        vertices[:n, r, t, k].ravel().astype(float).tolist()])
    return {"seconds": times[1], "seconds_cold": times[0], "peak_mb": _peak_mb(), "gain_db": gain_db.tolist(),
            "paths_by_depth": by_depth.tolist(), "num_paths": int(by_depth.sum()), "paths": records}


def _run_worker(kind: str, args, depth: int, sites: np.ndarray, out: Path) -> dict:
    result_path = out / f"{kind}_depth{depth}.json"
    command = [sys.executable, __file__, "--worker", kind, "--depth", str(depth), "--scene", args.scene,
               "--sites", json.dumps(sites.tolist()), "--rays", str(args.rays), "--samples", str(args.samples),
               "--result", str(result_path)]
    started = time.perf_counter()
    subprocess.run(command, check=True)
    result = json.loads(result_path.read_text())
    result["process_seconds"] = time.perf_counter() - started
    return result


def compare(ours: dict, theirs: dict) -> dict:
    a, b = np.asarray(ours["gain_db"]), np.asarray(theirs["gain_db"])
    both = np.isfinite(a) & np.isfinite(b)
    diff = np.abs(a[both] - b[both])
    return {
        "links": int(a.size), "links_both_reach": int(both.sum()),
        "median_abs_db": float(np.median(diff)), "p90_abs_db": float(np.percentile(diff, 90)),
        "p99_abs_db": float(np.percentile(diff, 99)), "bias_db": float(np.mean(a[both] - b[both])),
        "share_only_one_reaches": float(np.mean(np.isfinite(a) != np.isfinite(b))),
        "only_sinroute": int((np.isfinite(a) & ~np.isfinite(b)).sum()),
        "only_sionna": int((~np.isfinite(a) & np.isfinite(b)).sum()),
    }


def match_paths(ours: list, theirs: list, tolerance_m: float = 0.1) -> dict:
    """Pair the two tracers' paths of each link by their bounce points (all within ``tolerance_m``).

    Counts paths only one finds, and paths a tracer reports twice or more (the same bounce points).
    """
    def index(records):
        table = {}
        for t, r, power, points in records:
            table.setdefault((t, r, len(points) // 3), []).append((np.asarray(points).reshape(-1, 3), power))
        return table

    mine, other = index(ours), index(theirs)

    def duplicates(table):
        count = 0
        for items in table.values():
            for i, (p, _) in enumerate(items):
                count += any(len(p) == len(q) and np.all(np.linalg.norm(p - q, axis=1) < tolerance_m)
                             for q, _ in items[:i])
        return count

    differences, only_ours, only_theirs = [], 0, 0
    for key in set(mine) | set(other):
        a, b = mine.get(key, []), other.get(key, [])
        used = set()
        for p, power in a:
            match = next((j for j, (q, _) in enumerate(b) if j not in used
                          and np.all(np.linalg.norm(p - q, axis=1) < tolerance_m)), None)
            if match is None:
                only_ours += 1 if not any(np.all(np.linalg.norm(p - q, axis=1) < tolerance_m) for q, _ in b) else 0
            else:
                used.add(match)
                differences.append(power - b[match][1])
        only_theirs += sum(1 for j, (q, _) in enumerate(b) if j not in used
                           and not any(np.all(np.linalg.norm(p - q, axis=1) < tolerance_m) for p, _ in a))
    d = np.abs(np.asarray(differences)) if differences else np.zeros(1)
    return {"matched": len(differences), "matched_median_abs_db": float(np.median(d)),
            "matched_max_abs_db": float(d.max()), "only_sinroute": only_ours, "only_sionna": only_theirs,
            "repeated_sinroute": duplicates(mine), "repeated_sionna": duplicates(other)}


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depths = sorted(results)
    fig, axes = plt.subplots(1, len(depths) + 1, figsize=(4.5 * (len(depths) + 1), 4.2))
    for ax, depth in zip(axes, depths):
        a, b = np.asarray(results[depth]["sinroute"]["gain_db"]), np.asarray(results[depth]["sionna"]["gain_db"])
        both = np.isfinite(a) & np.isfinite(b)
        ax.scatter(b[both], a[both], s=4, alpha=0.5)
        lo, hi = np.min(b[both]), np.max(b[both])
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set(xlabel="Sionna RT path gain [dB]", ylabel="sinroute path gain [dB]", title=f"depth {depth}")
        diff = np.sort(np.abs(a[both] - b[both]))
        axes[-1].plot(diff, np.linspace(0, 1, len(diff)), label=f"depth {depth}")
    axes[-1].set(xscale="symlog", xlabel="|difference| [dB]", ylabel="share of links", title="CDF")
    axes[-1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--depths", default="1,2", help="comma-separated reflection depths (default 1,2)")
    parser.add_argument("--scene", default="munich", help="Sionna scene (default munich)")
    parser.add_argument("--rays", type=int, default=100_000, help="sinroute rays_per_tx (default 100000)")
    parser.add_argument("--samples", type=int, default=1_000_000, help="Sionna samples_per_src (default 1e6)")
    parser.add_argument("--out", type=Path, default=Path("runs/crosscheck_sionna"))
    parser.add_argument("--worker", choices=["sinroute", "sionna"], help=argparse.SUPPRESS)
    parser.add_argument("--depth", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--sites", help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        sites = np.asarray(json.loads(args.sites))
        run = worker_sinroute if args.worker == "sinroute" else worker_sionna
        result = run(args.scene, sites, args.depth, args.rays if args.worker == "sinroute" else args.samples)
        args.result.write_text(json.dumps(result))
        return 0

    from maps.sources import city_from_sources

    args.out.mkdir(parents=True, exist_ok=True)
    sites = open_ground_sites(city_from_sources([f"sionna:{args.scene}"]), TARGETS)
    print(f"scene {args.scene}: transmitters at {np.round(sites, 1).tolist()} ({TX_HEIGHT_M:g} m), "
          f"{GRID_N} x {GRID_N} receivers at {RX_ALTITUDE_M:g} m, {FREQUENCY_HZ / 1e9:g} GHz", flush=True)
    results = {}
    for depth in [int(d) for d in args.depths.split(",")]:
        ours = _run_worker("sinroute", args, depth, sites, args.out)
        theirs = _run_worker("sionna", args, depth, sites, args.out)
        metrics = compare(ours, theirs)
        metrics.update({
            "sinroute_seconds": ours["seconds"], "sionna_seconds": theirs["seconds"],
            "sionna_seconds_cold": theirs["seconds_cold"], "speedup": theirs["seconds"] / ours["seconds"],
            "sinroute_peak_mb": ours["peak_mb"], "sionna_peak_mb": theirs["peak_mb"],
            "sinroute_paths_by_depth": ours["paths_by_depth"], "sionna_paths_by_depth": theirs["paths_by_depth"],
            "paths": match_paths(ours.pop("paths"), theirs.pop("paths")),
        })
        results[depth] = {"sinroute": ours, "sionna": theirs, "metrics": metrics}
        m = metrics
        print(f"depth {depth}: |diff| median {m['median_abs_db']:.3f} dB, p90 {m['p90_abs_db']:.3f} dB, "
              f"p99 {m['p99_abs_db']:.3f} dB, bias {m['bias_db']:+.3f} dB over {m['links_both_reach']} links; "
              f"one-sided {100 * m['share_only_one_reaches']:.1f} % (sinroute only {m['only_sinroute']}, "
              f"Sionna only {m['only_sionna']}); paths by depth sinroute {m['sinroute_paths_by_depth']}, "
              f"Sionna {m['sionna_paths_by_depth']}", flush=True)
        pm = m["paths"]
        print(f"         paths matched by bounce points: {pm['matched']} (power |diff| median "
              f"{pm['matched_median_abs_db']:.4f} dB, max {pm['matched_max_abs_db']:.3f} dB); only sinroute "
              f"{pm['only_sinroute']}, only Sionna {pm['only_sionna']}; reported twice or more: sinroute "
              f"{pm['repeated_sinroute']}, Sionna {pm['repeated_sionna']}", flush=True)
        print(f"         time sinroute {m['sinroute_seconds']:.2f} s, Sionna {m['sionna_seconds']:.2f} s warm "
              f"({m['sionna_seconds_cold']:.2f} s cold): {m['speedup']:.1f}x; peak memory sinroute "
              f"{m['sinroute_peak_mb']:.0f} MB, Sionna {m['sionna_peak_mb']:.0f} MB", flush=True)
    summary = {"scene": args.scene, "sites_m": sites.tolist(), "frequency_hz": FREQUENCY_HZ,
               "tx_height_m": TX_HEIGHT_M, "rx_altitude_m": RX_ALTITUDE_M, "grid": [GRID_N, GRID_N, GRID_CELL_M],
               "sinroute_rays_per_tx": args.rays, "sionna_samples_per_src": args.samples,
               "depths": {str(d): r["metrics"] for d, r in results.items()}}
    (args.out / "crosscheck.json").write_text(json.dumps(summary, indent=2))
    _plot(results, args.out / "crosscheck.png")
    print(f"wrote {args.out / 'crosscheck.json'} and {args.out / 'crosscheck.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
