#!/usr/bin/env python
"""Where a trace's time goes, against the ray-query bound of the same Embree.

Traces one scene (default: Sionna RT's ``munich`` as ``scripts/crosscheck_sionna.py`` sets it up:
five transmitters 25 m above open ground, 20 x 20 receivers at 150 m, depth 2) with every stage of
the tracer timed:

- **candidates**: the candidate face sequences of each transmitter (rays shot and bounced);
- **image kernels**: the compiled image-method kernels (bounce points of every candidate and receiver);
- **visibility**: the obstruction tests of every segment (line of sight and the bounced paths' legs);
- **fields**: amplitudes, Fresnel and slab coefficients, antenna patterns;
- **rest**: everything else inside ``trace`` (the receivers' tree, bookkeeping, the channel map;
  what the trace derives from the city alone, its planar faces, is kept from the first trace,
  which also builds Embree's BVH: :meth:`maps.city.City.derived`).

Inside candidates and visibility, the time of Embree's own ray queries (``scene.run``, and the
occlusion queries of the obstruction tests) and the rays it answered are counted. Then the bound: Embree alone, on the same scene, answering as many
rays as the trace asked (random origins and directions from the transmitters), i.e. the time no
tracer that shoots those rays with this Embree can go under; and the issue's bound, the depth-2
candidate rays (``rays_per_tx`` x depth x transmitters) at that rate.

The split is of a trace with ``SINROUTE_TRACE_THREADS=1`` (one transmitter at a time, so that
each stage is timed alone; the compiled kernels still use every core); the trace as it runs by
default (the transmitters on every core at once) is timed beside it. The best of ``--repeats``
runs (kernels compiled and cached at install). Run it alone on the machine.

``--scene city-5km``: the procedural ``city-5km`` preset (25 km^2, 149,490 triangles) with its 25
sites and 200 x 200 cells of 25 m (``scripts/scenarios/city_5km.toml``); ``--altitudes`` traces
several layers at once (the UAV band: ``30,45,60,75,90,105,120``).

    python scripts/bench_trace_split.py [--scene munich|city-5km] [--depth 2] [--grid N] [--altitude-m H]
                                        [--altitudes H1,H2,...] [--repeats 3] [--out runs/bench_trace_split]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

STAGES = ("candidates", "image kernels", "visibility", "fields")


class StageClock:
    """Exclusive time per stage, and Embree's queries (time and rays) per stage they ran in."""

    def __init__(self):
        self.seconds = dict.fromkeys(STAGES, 0.0)
        self.embree_s = dict.fromkeys(STAGES + ("rest",), 0.0)
        self.embree_rays = dict.fromkeys(STAGES + ("rest",), 0)
        self.stack: list[str] = []

    @contextmanager
    def stage(self, name: str):
        if self.stack:  # a stage inside another (visibility inside candidates, say) counts as the outer
            yield
            return
        self.stack.append(name)
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - started
            self.stack.pop()

    def wrap(self, module, attribute: str, name: str) -> None:
        original = getattr(module, attribute)

        def timed(*args, **kwargs):
            with self.stage(name):
                return original(*args, **kwargs)

        setattr(module, attribute, timed)

    def wrap_embree(self, cls) -> None:
        original = cls.run
        clock = self

        def run(self, origins, directions, **kwargs):
            started = time.perf_counter()
            try:
                return original(self, origins, directions, **kwargs)
            finally:
                where = clock.stack[-1] if clock.stack else "rest"
                clock.embree_s[where] += time.perf_counter() - started
                clock.embree_rays[where] += len(origins)

        cls.run = run

    def wrap_query(self, module, attribute: str, rays_argument: int) -> None:
        """Count ``module.attribute``, a query that goes to the Embree scene past trimesh's wrapper
        (:func:`raytrace.rays.occluded_segments`, the occlusion queries; :func:`raytrace.rays.embree_first_triangles`,
        the candidate rays' first hits), as Embree's, its rays the length of argument ``rays_argument``."""
        original = getattr(module, attribute)
        clock = self

        def query(*args):
            started = time.perf_counter()
            try:
                return original(*args)
            finally:
                where = clock.stack[-1] if clock.stack else "rest"
                clock.embree_s[where] += time.perf_counter() - started
                clock.embree_rays[where] += len(args[rays_argument])

        setattr(module, attribute, query)


def _setup(scene: str, depth: int, rays: int, grid: int | None = None, altitude_m: float | None = None,
           altitudes_m: tuple[float, ...] | None = None):
    from dataclasses import replace

    if scene == "city-5km":
        from maps.procedural import procedural_city
        from raytrace.scenario import load_scenario

        scenario = load_scenario(Path(__file__).parent / "scenarios" / "city_5km.toml")
        scenario = replace(scenario, tracer=replace(scenario.tracer, max_reflections=depth, rays_per_tx=rays))
        if altitude_m is not None or altitudes_m is not None:
            scenario = replace(scenario, grid=replace(scenario.grid, altitudes_m=altitudes_m,
                                                      altitude_m=altitude_m or scenario.grid.altitude_m))
        return procedural_city("city-5km", seed=0), scenario
    from crosscheck_sionna import GRID_CELL_M, GRID_N, RX_ALTITUDE_M, TARGETS, open_ground_sites, sinroute_scenario

    from maps.sources import city_from_sources

    city = city_from_sources([f"sionna:{scene}"])
    scenario = sinroute_scenario(open_ground_sites(city, TARGETS), depth, rays,
                                 altitude_m=RX_ALTITUDE_M if altitude_m is None else altitude_m)
    if grid is not None:  # the crosscheck's square (20 x 50 m) in grid x grid cells
        size = GRID_N * GRID_CELL_M
        cell = size / grid
        scenario = replace(scenario, grid=replace(scenario.grid, nx=grid, ny=grid, cell_m=cell,
                                                  x0_m=-size / 2 + cell / 2, y0_m=-size / 2 + cell / 2))
    if altitudes_m is not None:
        scenario = replace(scenario, grid=replace(scenario.grid, altitudes_m=altitudes_m))
    return city, scenario


def embree_rate(city, tx_xyz_m: np.ndarray, num_rays: int, seed: int = 0) -> float:
    """Rays per second Embree answers on ``city`` (first hits of random rays from the transmitters)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(num_rays, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    origins = tx_xyz_m[rng.integers(0, len(tx_xyz_m), num_rays)]
    scene = city.mesh.ray._scene
    scene.run(origins[:1000], directions[:1000])  # warm
    started = time.perf_counter()
    scene.run(origins, directions)
    return num_rays / (time.perf_counter() - started)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="munich", help="a Sionna RT scene (default munich), or city-5km")
    parser.add_argument("--depth", type=int, default=2, choices=(0, 1, 2, 3))
    parser.add_argument("--rays", type=int, default=100_000, help="candidate rays per transmitter")
    parser.add_argument("--repeats", type=int, default=3, help="runs; the best is reported (1 to 20)")
    parser.add_argument("--grid", type=int, help="receivers: the crosscheck's 1 km square in GRID x GRID cells "
                                                  "(default its 20 x 20; 500 gives 250,000)")
    parser.add_argument("--altitude-m", type=float, help="the receivers' height (default the crosscheck's 150 m)")
    parser.add_argument("--altitudes", help="several receiver layers at once: heights [m], comma-separated, increasing")
    parser.add_argument("--out", default="runs/bench_trace_split")
    args = parser.parse_args(argv)
    altitudes = None
    if args.altitudes:
        try:
            altitudes = tuple(float(v) for v in args.altitudes.split(","))
        except ValueError:
            parser.error(f"--altitudes: comma-separated heights in metres, not {args.altitudes!r}")
        if not all(np.isfinite(altitudes)) or any(b <= a for a, b in zip(altitudes, altitudes[1:])) or min(altitudes) <= 0:
            parser.error("--altitudes: finite heights > 0, increasing")
    if args.grid is not None and args.scene == "city-5km":
        parser.error("--grid sets the crosscheck's square; city-5km has its own 200 x 200 grid")
    if args.grid is not None and not 1 <= args.grid <= 2000:
        parser.error("--grid must be from 1 to 2000")
    if not 1 <= args.repeats <= 20:
        parser.error("--repeats must be from 1 to 20")

    import trimesh.ray.ray_pyembree as embree

    from raytrace import rays, tracer
    from raytrace.tracer import warm_up

    warm_up()
    city, scenario = _setup(args.scene, args.depth, args.rays, args.grid, args.altitude_m, altitudes)
    tx_xyz = tracer.trace(city, scenario, progress=False).tx_xyz_m  # loads the scene into Embree, the kernels
    threaded = []
    for _ in range(args.repeats):
        started = time.perf_counter()
        tracer.trace(city, scenario, progress=False)
        threaded.append(time.perf_counter() - started)
    os.environ[tracer.THREADS_VARIABLE] = "1"
    best = None
    for _ in range(args.repeats):
        clock = StageClock()
        saved = {name: getattr(tracer, name) for name in
                 ("candidate_sequences", "image_paths", "segments_blocked", "path_field")}
        saved_rays = {name: getattr(rays, name) for name in ("occluded_segments", "embree_first_triangles")}
        saved_run = embree._EmbreeWrap.run
        try:
            for attribute, stage in (("candidate_sequences", "candidates"), ("image_paths", "image kernels"),
                                     ("segments_blocked", "visibility"), ("path_field", "fields")):
                clock.wrap(tracer, attribute, stage)
            clock.wrap_embree(embree._EmbreeWrap)
            clock.wrap_query(rays, "occluded_segments", 1)
            clock.wrap_query(rays, "embree_first_triangles", 1)
            started = time.perf_counter()
            tracer.trace(city, scenario, progress=False)
            total = time.perf_counter() - started
        finally:
            for name, function in saved.items():
                setattr(tracer, name, function)
            for name, function in saved_rays.items():
                setattr(rays, name, function)
            embree._EmbreeWrap.run = saved_run
        if best is None or total < best[0]:
            best = (total, clock)
    total, clock = best
    rays = sum(clock.embree_rays.values())
    rate = max(embree_rate(city, tx_xyz, max(rays, 100_000)) for _ in range(3))
    candidate_rays = args.rays * args.depth * len(scenario.tx) if args.depth >= 2 else 0
    rows = []
    for stage in STAGES:
        rows.append({"stage": stage, "seconds": round(clock.seconds[stage], 4),
                     "embree_seconds": round(clock.embree_s[stage], 4), "embree_rays": clock.embree_rays[stage]})
    rest = total - sum(clock.seconds.values())
    summary = {
        "scene": args.scene, "depth": args.depth, "rays_per_tx": args.rays, "transmitters": len(scenario.tx),
        "receivers": scenario.num_rx, "faces": city.num_faces, "trace_seconds": round(total, 4),
        "stages": rows, "rest_seconds": round(rest, 4), "embree_rays": rays,
        "embree_seconds": round(sum(clock.embree_s.values()), 4),
        "embree_rays_per_second": round(rate), "bound_seconds": round(rays / rate, 4),
        "candidate_rays": candidate_rays, "candidate_bound_seconds": round(candidate_rays / rate, 4),
        "repeats": args.repeats, "threaded_seconds": round(min(threaded), 4),
    }
    print(f"{args.scene}, depth {args.depth}: {len(scenario.tx)} tx x {scenario.num_rx} rx, "
          f"{city.num_faces} triangles; trace {min(threaded):.3f} s on every core, {total:.3f} s one transmitter at a time "
          f"(best of {args.repeats}); the split of the latter:")
    print(f"{'stage':15s} {'seconds':>8s} {'share':>6s} {'Embree s':>9s} {'rays':>10s}")
    for row in rows:
        print(f"{row['stage']:15s} {row['seconds']:8.3f} {100 * row['seconds'] / total:5.1f}% "
              f"{row['embree_seconds']:9.3f} {row['embree_rays']:10d}")
    print(f"{'rest':15s} {rest:8.3f} {100 * rest / total:5.1f}%")
    print(f"Embree alone on this scene: {rate / 1e6:.2f} M rays/s; the {rays} rays the trace asked: "
          f"{rays / rate:.3f} s (the bound); the depth-2 candidate rays alone ({candidate_rays}): "
          f"{candidate_rays / rate:.3f} s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
