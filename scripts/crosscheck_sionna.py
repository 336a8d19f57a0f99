#!/usr/bin/env python
"""Trace the same scene with sinroute and with Sionna RT's PathSolver, side by side.

Sionna's ``munich`` scene at 28 GHz; five transmitters 25 m above open ground (the open points
nearest to five spread-out targets); 20 x 20 receivers at 150 m with 50 m spacing; isotropic
vertically polarised antennas at both ends; the scene's own ITU-R P.2040 slab materials (0.1 m);
line of sight plus specular reflection (ground included), no refraction or scattering, at each
depth asked (default 1 and 2). Sionna runs with ``max_num_paths_per_src=1e7`` (fewer silently
drops paths with 400 receivers) and ``samples_per_src`` 1e6.

With edge diffraction (``--diffraction-altitudes``, default 150 and 30 m): depth 2 with
diffraction on in both tracers (sinroute's ``[tracer] diffraction = true``: D, R-D, D-R; Sionna's
``diffraction=True``, first order on wedges, lit region included, no free edges), with the
receivers at each altitude, beside the same depth without diffraction at that altitude, so that
the links diffraction fills (no path without it, a path with it) are counted for each tracer.
First (unless ``--no-wedge``), the coefficient alone: the diffracted path's gain in both tracers
around Sionna's ``simple_wedge`` (a right-angled concrete wedge), lit region, both boundaries and
the shadow.

Each tracer runs in its own process, so wall time and peak memory (ru_maxrss) are each its own;
each timed call follows a ``gc.collect()``, so that no collection of earlier garbage falls inside it.
Both tracers are timed twice on the scene loaded: Sionna's first call includes Dr.Jit's kernel
compilation, sinroute's the building of Embree's BVH of the scene and of the planar faces and
edges it keeps with the city (``City.derived``; its numba kernels are compiled at install and
cached); the second calls are warm. The speed-up is quoted warm against warm, and cold against
cold beside it.

Printed per case: the median, 90th and 99th percentile of |path gain difference| (dB) over links
both tracers reach (path gain = sum of |a|^2 over a link's paths, i.e. incoherent), the share of
links where exactly one tracer finds no path, paths found by each (by interactions), both wall
times, both peak memories and the ratio; with diffraction, the shadowed links it fills. Targets
(issue "ray tracer"): median <= 0.3 dB, 90th percentile <= 1.5 dB, sinroute's depth-2 trace at
least 10x faster than Sionna's PathSolver and under 1 GB; with diffraction (issue 13): median
<= 1 dB.

Sionna's results stay in ``--out``; ``--reuse-sionna`` reads them instead of running Sionna again
(sinroute's side is traced every time). Needs the ``[sionna]`` extra and Debian's ``libllvm19``
(``apt-get install libllvm19``; LLVM 14 is refused, and 15 cannot compile Sionna's diffraction
kernels: "LLVM ERROR: Cannot select ... fmaximum").

    python scripts/crosscheck_sionna.py [--depths 1,2] [--diffraction-altitudes 150,30] [--scene munich]
                                        [--out runs/crosscheck_sionna]
"""

from __future__ import annotations

import argparse
import collections
import gc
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


def _receivers(altitude_m: float = RX_ALTITUDE_M) -> np.ndarray:
    start = -GRID_CELL_M * (GRID_N - 1) / 2
    xs = start + GRID_CELL_M * np.arange(GRID_N)
    gx, gy = np.meshgrid(xs, xs)
    return np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude_m)])


def _sionna_interactions(codes) -> str:
    """sinroute's interaction string ("R-D") of a Sionna path's interaction codes (1 specular, 8 diffraction)."""
    return "-".join({1: "R", 8: "D"}.get(int(c), "?") for c in codes)


def sinroute_scenario(sites: np.ndarray, depth: int, rays: int, altitude_m: float = RX_ALTITUDE_M,
                      diffraction: bool = False):
    """sinroute's scenario of the comparison: the transmitters at ``sites`` (x, y) [m], ``TX_HEIGHT_M``
    above the ground, the receivers of :func:`_receivers` at ``altitude_m``, LoS, ``depth``
    reflections (ground included), ``rays`` candidate rays per transmitter, incoherent sums."""
    from raytrace.scenario import Grid, Scenario, TracerSettings, Transmitter

    rx = _receivers(altitude_m)
    return Scenario(
        grid=Grid(x0_m=float(rx[0, 0]), y0_m=float(rx[0, 1]), nx=GRID_N, ny=GRID_N, cell_m=GRID_CELL_M,
                  altitude_m=altitude_m),
        tx=tuple(Transmitter(f"t{i}", float(x), float(y), TX_HEIGHT_M, 0.0) for i, (x, y) in enumerate(sites)),
        tracer=TracerSettings(max_reflections=depth, ground_reflection=True, combine="incoherent", rays_per_tx=rays,
                              diffraction=diffraction),
    )


def worker_sinroute(scene: str, sites: np.ndarray, depth: int, rays: int, altitude_m: float = RX_ALTITUDE_M,
                    diffraction: bool = False) -> dict:
    from maps.sources import city_from_sources
    from raytrace.tracer import warm_up
    from raytrace.tracer import trace

    warm_up()  # loads the cached kernels (compiles them if the cache is cold)
    city = city_from_sources([f"sionna:{scene}"])
    scenario = sinroute_scenario(sites, depth, rays, altitude_m, diffraction)
    times = []
    for _ in range(2):  # the first trace of the loaded scene, then again, as Sionna is timed
        gc.collect()  # pending garbage is collected before the timed call, not during it (both tracers)
        started = time.perf_counter()
        channel_map, paths = trace(city, scenario, progress=False, return_paths=True)
        times.append(time.perf_counter() - started)
    gain_db = channel_map.rx_power_dbm.reshape(len(sites), -1)  # 0 dBm transmitters: power = path gain
    records = [[int(paths.tx[i]), int(paths.rx[i]), float(paths.power_dbm[i]),
                paths.vertices(i)[1:-1].ravel().tolist(), str(paths.interactions[i])] for i in range(paths.num_paths)]
    kinds = collections.Counter(str(k) for k in paths.interactions)
    return {"seconds": times[1], "seconds_cold": times[0], "peak_mb": _peak_mb(), "gain_db": gain_db.tolist(),
            "paths_by_depth": np.bincount(paths.num_interactions, minlength=depth + 1).tolist(),
            "paths_by_kind": dict(sorted(kinds.items())), "num_paths": paths.num_paths, "paths": records}


def worker_sionna(scene: str, sites: np.ndarray, depth: int, samples: int, altitude_m: float = RX_ALTITUDE_M,
                  diffraction: bool = False) -> dict:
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
    for j, (x, y, z) in enumerate(_receivers(altitude_m)):
        scene_obj.add(Receiver(f"r{j}", position=[float(x), float(y), float(z)]))
    solver = PathSolver()
    options = dict(max_depth=depth, los=True, specular_reflection=True, diffuse_reflection=False, refraction=False,
                   diffraction=diffraction, edge_diffraction=False, diffraction_lit_region=True,
                   samples_per_src=samples, max_num_paths_per_src=int(1e7))
    times = []
    for _ in range(2):  # cold (compiles), then warm
        gc.collect()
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
                        vertices[:n, r, t, k].ravel().astype(float).tolist(),
                        _sionna_interactions(interactions[:n, r, t, k])])
    kinds = collections.Counter(record[4] for record in records)
    return {"seconds": times[1], "seconds_cold": times[0], "peak_mb": _peak_mb(), "gain_db": gain_db.tolist(),
            "paths_by_depth": by_depth.tolist(), "paths_by_kind": dict(sorted(kinds.items())),
            "num_paths": int(by_depth.sum()), "paths": records}


# The coefficient alone: Sionna's ``simple_wedge`` (two 0.1 m concrete slabs at right angles, the
# edge along z through the origin), transmitter 15 m from the edge at phi' = 45 deg, receivers
# 20 m from it every 10 deg from phi = 5 to 265 deg (the shadow beyond 225 deg), both at z = 0.
WEDGE_PHI_DEG = np.arange(5.0, 266.0, 10.0)
WEDGE_TX_M = (15.0 * np.cos(np.radians(45.0)), 15.0 * np.sin(np.radians(45.0)), 0.0)


def _wedge_receivers() -> np.ndarray:
    phi = np.radians(WEDGE_PHI_DEG)
    return np.column_stack([20.0 * np.cos(phi), 20.0 * np.sin(phi), np.zeros(len(phi))])


def wedge_sinroute(polarization: str) -> dict:
    """Gain [dB] of sinroute's diffracted path to each wedge receiver (no ground: the scene is
    lifted 20 m, since heights are above the ground)."""
    from maps.city import City
    from maps.sources import city_from_sources
    from raytrace.scenario import Grid, RxPoint, Scenario, TracerSettings, Transmitter
    from raytrace.tracer import trace

    city = city_from_sources(["sionna:simple_wedge"])
    mesh = city.mesh.copy()
    mesh.apply_translation([0.0, 0.0, 20.0])
    city = City(mesh=mesh, face_material=city.face_material, materials=city.materials,
                face_building=city.face_building, building_height_m=city.building_height_m,
                custom_materials=city.custom_materials)
    x, y, z = WEDGE_TX_M
    scenario = Scenario(grid=Grid(polarization=polarization),
                        tx=(Transmitter("t", x, y, z + 20.0, 0.0, polarization=polarization),),
                        rx=tuple(RxPoint(float(a), float(b), float(c) + 20.0) for a, b, c in _wedge_receivers()),
                        tracer=TracerSettings(max_reflections=1, diffraction=True))
    _, paths = trace(city, scenario, progress=False, return_paths=True)
    gain = np.full(len(WEDGE_PHI_DEG), -np.inf)
    pick = paths.interactions == "D"
    gain[paths.rx[pick]] = paths.power_dbm[pick]
    return {"gain_db": gain.tolist()}


def wedge_sionna(polarization: str) -> dict:
    """Gain [dB] of Sionna's diffracted path to each wedge receiver."""
    import sionna.rt as rt
    from sionna.rt import PathSolver, PlanarArray, Receiver, Transmitter, load_scene

    scene = load_scene(rt.scene.simple_wedge, merge_shapes=False)
    scene.frequency = FREQUENCY_HZ
    scene.tx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization=polarization)
    scene.rx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization=polarization)
    scene.add(Transmitter("t", position=[float(v) for v in WEDGE_TX_M]))
    for j, point in enumerate(_wedge_receivers()):
        scene.add(Receiver(f"r{j}", position=[float(v) for v in point]))
    paths = PathSolver()(scene, max_depth=1, los=True, specular_reflection=True, refraction=False, diffraction=True,
                         samples_per_src=int(1e6), max_num_paths_per_src=int(1e6))
    a = np.array(paths.a[0]) + 1j * np.array(paths.a[1])  # [rx, rx_ant, tx, tx_ant, paths]
    interactions, valid = np.array(paths.interactions), np.array(paths.valid)  # [depth, rx, tx, paths], [rx, tx, paths]
    gain = np.full(len(WEDGE_PHI_DEG), -np.inf)
    for r in range(len(WEDGE_PHI_DEG)):
        for k in np.flatnonzero(valid[r, 0] & (interactions[0, r, 0] == 8)):
            gain[r] = 20 * np.log10(np.abs(a[r, 0, 0, 0, k]))
    return {"gain_db": gain.tolist()}


def compare_wedge(ours: dict, theirs: dict) -> dict:
    """|difference| of the diffracted path's gain [dB], near the shadow and reflection boundaries
    (within 15 deg of phi = 135 and 225 deg), in the shadow (beyond 225 deg) and in the lit region."""
    a, b = np.asarray(ours["gain_db"]), np.asarray(theirs["gain_db"])
    phi = WEDGE_PHI_DEG
    regions = {"boundaries": (np.abs(phi - 135) < 15) | (np.abs(phi - 225) < 15), "shadow": phi > 225,
               "lit": (phi < 225) & (np.abs(phi - 135) >= 15) & (np.abs(phi - 225) >= 15)}
    out = {"phi_deg": phi.tolist(), "sinroute_db": a.tolist(), "sionna_db": b.tolist()}
    for name, pick in regions.items():
        d = np.abs(a[pick] - b[pick])
        out[name] = {"median_abs_db": float(np.median(d)), "max_abs_db": float(d.max())}
    return out


def _run_worker(kind: str, args, case: tuple, sites: np.ndarray, out: Path) -> dict:
    depth, diffraction, altitude = case
    result_path = out / f"{kind}_{_case_name(case)}.json"
    command = [sys.executable, __file__, "--worker", kind, "--depth", str(depth), "--scene", args.scene,
               "--sites", json.dumps(sites.tolist()), "--rays", str(args.rays), "--samples", str(args.samples),
               "--altitude", str(altitude), "--result", str(result_path)] + (["--diffraction"] if diffraction else [])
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


def lit_and_shadowed(without: dict, ours: dict, theirs: dict) -> dict:
    """The links both tracers reach with diffraction, split into lit ones (both reach them without
    diffraction too) and shadowed ones (neither does: only diffraction reaches them); per part the
    signed difference sinroute - Sionna [dB]: median, 90th percentile, |diff| median, and the
    share where sinroute is below Sionna."""
    a, b = np.asarray(ours["gain_db"]), np.asarray(theirs["gain_db"])
    lit_a, lit_b = np.isfinite(np.asarray(without["sinroute"]["gain_db"])), np.isfinite(np.asarray(without["sionna"]["gain_db"]))
    both = np.isfinite(a) & np.isfinite(b)
    out = {}
    for name, pick in (("lit", both & lit_a & lit_b), ("shadowed", both & ~lit_a & ~lit_b)):
        d = (a - b)[pick]
        out[name] = {"links": int(pick.sum()),
                     "median_db": float(np.median(d)) if d.size else None,
                     "p90_db": float(np.percentile(d, 90)) if d.size else None,
                     "median_abs_db": float(np.median(np.abs(d))) if d.size else None,
                     "share_below": float(np.mean(d < 0)) if d.size else None}
    return out


def _case_name(case: tuple) -> str:
    depth, diffraction, altitude = case
    return f"depth{depth}{'_diffraction' if diffraction else ''}_{altitude:g}m"


def filled(specular: dict, diffracted: dict) -> int:
    """Links a tracer reaches with diffraction and not without it."""
    a, b = np.asarray(specular["gain_db"]), np.asarray(diffracted["gain_db"])
    return int((~np.isfinite(a) & np.isfinite(b)).sum())


def match_paths(ours: list, theirs: list, tolerance_m: float = 0.1) -> dict:
    """Pair the two tracers' paths of each link by their interactions and their points (all within
    ``tolerance_m``).

    Counts paths only one finds, and paths a tracer reports twice or more (the same points).
    """
    def index(records):
        table = {}
        for t, r, power, points, kind in records:
            table.setdefault((t, r, kind), []).append((np.asarray(points).reshape(-1, 3), power))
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
    by_kind = {}
    for key in set(mine) | set(other):
        by_kind.setdefault(key[2], [0, 0])
        by_kind[key[2]][0] += len(mine.get(key, []))
        by_kind[key[2]][1] += len(other.get(key, []))
    return {"matched": len(differences), "matched_median_abs_db": float(np.median(d)),
            "paths_by_kind_sinroute_sionna": dict(sorted(by_kind.items())),
            "matched_max_abs_db": float(d.max()), "only_sinroute": only_ours, "only_sionna": only_theirs,
            "repeated_sinroute": duplicates(mine), "repeated_sionna": duplicates(other)}


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(results)
    fig, axes = plt.subplots(1, len(cases) + 1, figsize=(4.5 * (len(cases) + 1), 4.2))
    for ax, case in zip(axes, cases):
        a, b = np.asarray(results[case]["sinroute"]["gain_db"]), np.asarray(results[case]["sionna"]["gain_db"])
        both = np.isfinite(a) & np.isfinite(b)
        ax.scatter(b[both], a[both], s=4, alpha=0.5)
        lo, hi = np.min(b[both]), np.max(b[both])
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set(xlabel="Sionna RT path gain [dB]", ylabel="sinroute path gain [dB]", title=_case_name(case))
        diff = np.sort(np.abs(a[both] - b[both]))
        axes[-1].plot(diff, np.linspace(0, 1, len(diff)), label=_case_name(case))
    axes[-1].set(xscale="symlog", xlabel="|difference| [dB]", ylabel="share of links", title="CDF")
    axes[-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _cases(args) -> list[tuple[int, bool, float]]:
    """(depth, diffraction, receiver altitude [m]) of every run: the specular depths at 150 m, then
    for each diffraction altitude depth 2 without (if not already there) and with diffraction."""
    cases = [(int(d), False, RX_ALTITUDE_M) for d in args.depths.split(",") if d.strip()]
    for altitude in [float(a) for a in args.diffraction_altitudes.split(",") if a.strip()]:
        for case in ((2, False, altitude), (2, True, altitude)):
            if case not in cases:
                cases.append(case)
    return cases


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--depths", default="1,2", help="comma-separated reflection depths at 150 m (default 1,2)")
    parser.add_argument("--diffraction-altitudes", default="150,30",
                        help="receiver altitudes [m] of the depth-2 runs with diffraction (default 150,30; '' for none)")
    parser.add_argument("--scene", default="munich", help="Sionna scene (default munich)")
    parser.add_argument("--rays", type=int, default=100_000, help="sinroute rays_per_tx (default 100000)")
    parser.add_argument("--samples", type=int, default=1_000_000, help="Sionna samples_per_src (default 1e6)")
    parser.add_argument("--out", type=Path, default=Path("runs/crosscheck_sionna"))
    parser.add_argument("--no-wedge", action="store_true", help="skip the single-wedge comparison of the coefficient")
    parser.add_argument("--reuse-sionna", action="store_true",
                        help="read Sionna's results of an earlier run from --out instead of running it again")
    parser.add_argument("--worker", choices=["sinroute", "sionna", "sinroute-wedge", "sionna-wedge"],
                        help=argparse.SUPPRESS)
    parser.add_argument("--depth", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--altitude", type=float, default=RX_ALTITUDE_M, help=argparse.SUPPRESS)
    parser.add_argument("--diffraction", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--sites", help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker in ("sinroute-wedge", "sionna-wedge"):
        run = wedge_sinroute if args.worker == "sinroute-wedge" else wedge_sionna
        args.result.write_text(json.dumps({p: run(p) for p in ("V", "H")}))
        return 0
    if args.worker:
        sites = np.asarray(json.loads(args.sites))
        run = worker_sinroute if args.worker == "sinroute" else worker_sionna
        result = run(args.scene, sites, args.depth, args.rays if args.worker == "sinroute" else args.samples,
                     args.altitude, args.diffraction)
        args.result.write_text(json.dumps(result))
        return 0

    from maps.sources import city_from_sources

    args.out.mkdir(parents=True, exist_ok=True)
    sites = open_ground_sites(city_from_sources([f"sionna:{args.scene}"]), TARGETS)
    print(f"scene {args.scene}: transmitters at {np.round(sites, 1).tolist()} ({TX_HEIGHT_M:g} m), "
          f"{GRID_N} x {GRID_N} receivers, {FREQUENCY_HZ / 1e9:g} GHz", flush=True)
    wedge = {}
    if not args.no_wedge:
        runs = {}
        for kind in ("sinroute-wedge", "sionna-wedge"):
            path = args.out / f"{kind}.json"
            if not (args.reuse_sionna and kind == "sionna-wedge" and path.is_file()):
                subprocess.run([sys.executable, __file__, "--worker", kind, "--result", str(path)], check=True)
            runs[kind] = json.loads(path.read_text())
        for polarization in ("V", "H"):
            wedge[polarization] = w = compare_wedge(runs["sinroute-wedge"][polarization],
                                                    runs["sionna-wedge"][polarization])
            print(f"simple_wedge, {polarization}: diffracted path |diff| median near the boundaries "
                  f"{w['boundaries']['median_abs_db']:.2f} dB (max {w['boundaries']['max_abs_db']:.2f}), in the shadow "
                  f"{w['shadow']['median_abs_db']:.2f} dB (max {w['shadow']['max_abs_db']:.2f}), in the lit region "
                  f"{w['lit']['median_abs_db']:.2f} dB", flush=True)
    results = {}
    for case in _cases(args):
        depth, diffraction, altitude = case
        ours = _run_worker("sinroute", args, case, sites, args.out)
        kept = args.out / f"sionna_{_case_name(case)}.json"
        theirs = json.loads(kept.read_text()) if args.reuse_sionna and kept.is_file() else _run_worker(
            "sionna", args, case, sites, args.out)
        metrics = compare(ours, theirs)
        metrics.update({
            "depth": depth, "diffraction": diffraction, "rx_altitude_m": altitude,
            "sinroute_seconds": ours["seconds"], "sionna_seconds": theirs["seconds"],
            "sinroute_seconds_cold": ours["seconds_cold"], "sionna_seconds_cold": theirs["seconds_cold"],
            "speedup": theirs["seconds"] / ours["seconds"],
            "speedup_cold": theirs["seconds_cold"] / ours["seconds_cold"],
            "sinroute_peak_mb": ours["peak_mb"], "sionna_peak_mb": theirs["peak_mb"],
            "sinroute_paths_by_depth": ours["paths_by_depth"], "sionna_paths_by_depth": theirs["paths_by_depth"],
            "sinroute_paths_by_kind": ours["paths_by_kind"], "sionna_paths_by_kind": theirs["paths_by_kind"],
            "paths": match_paths(ours.pop("paths"), theirs.pop("paths")),
        })
        without = results.get((depth, False, altitude))
        if diffraction and without is not None:
            metrics["filled_sinroute"] = filled(without["sinroute"], ours)
            metrics["filled_sionna"] = filled(without["sionna"], theirs)
            metrics["shadowed_sinroute"] = int((~np.isfinite(np.asarray(without["sinroute"]["gain_db"]))).sum())
            metrics["shadowed_sionna"] = int((~np.isfinite(np.asarray(without["sionna"]["gain_db"]))).sum())
            metrics["lit_and_shadowed"] = lit_and_shadowed(without, ours, theirs)
        results[case] = {"sinroute": ours, "sionna": theirs, "metrics": metrics}
        m = metrics
        print(f"{_case_name(case)}: |diff| median {m['median_abs_db']:.3f} dB, p90 {m['p90_abs_db']:.3f} dB, "
              f"p99 {m['p99_abs_db']:.3f} dB, bias {m['bias_db']:+.3f} dB over {m['links_both_reach']} links; "
              f"one-sided {100 * m['share_only_one_reaches']:.1f} % (sinroute only {m['only_sinroute']}, "
              f"Sionna only {m['only_sionna']}); paths sinroute {m['sinroute_paths_by_kind']}, "
              f"Sionna {m['sionna_paths_by_kind']}", flush=True)
        if "filled_sinroute" in m:
            print(f"         links without a path before diffraction: sinroute {m['shadowed_sinroute']}, Sionna "
                  f"{m['shadowed_sionna']}; diffraction fills sinroute {m['filled_sinroute']}, Sionna "
                  f"{m['filled_sionna']}", flush=True)
        if "lit_and_shadowed" in m:
            for part, v in m["lit_and_shadowed"].items():
                if v["links"]:
                    print(f"         {part} links ({v['links']} both reach): sinroute - Sionna median {v['median_db']:+.2f} dB, "
                          f"90th pct {v['p90_db']:+.2f} dB, |diff| median {v['median_abs_db']:.2f} dB; "
                          f"below Sionna in {v['share_below']:.0%}", flush=True)
        pm = m["paths"]
        print(f"         paths matched by interactions and points: {pm['matched']} (power |diff| median "
              f"{pm['matched_median_abs_db']:.4f} dB, max {pm['matched_max_abs_db']:.3f} dB); only sinroute "
              f"{pm['only_sinroute']}, only Sionna {pm['only_sionna']}; reported twice or more: sinroute "
              f"{pm['repeated_sinroute']}, Sionna {pm['repeated_sionna']}", flush=True)
        print(f"         time sinroute {m['sinroute_seconds']:.2f} s, Sionna {m['sionna_seconds']:.2f} s warm "
              f"({m['sinroute_seconds_cold']:.2f} s and {m['sionna_seconds_cold']:.2f} s cold): {m['speedup']:.1f}x "
              f"warm, {m['speedup_cold']:.1f}x cold; peak memory sinroute "
              f"{m['sinroute_peak_mb']:.0f} MB, Sionna {m['sionna_peak_mb']:.0f} MB", flush=True)
    summary = {"scene": args.scene, "sites_m": sites.tolist(), "frequency_hz": FREQUENCY_HZ,
               "tx_height_m": TX_HEIGHT_M, "grid": [GRID_N, GRID_N, GRID_CELL_M],
               "sinroute_rays_per_tx": args.rays, "sionna_samples_per_src": args.samples,
               "cases": {_case_name(c): r["metrics"] for c, r in results.items()}, "simple_wedge": wedge}
    (args.out / "crosscheck.json").write_text(json.dumps(summary, indent=2))
    if results:
        _plot(results, args.out / "crosscheck.png")
    print(f"wrote {args.out / 'crosscheck.json'} and {args.out / 'crosscheck.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
