#!/usr/bin/env python
"""sinroute's trace against Sionna RT's RadioMapSolver at equal accuracy, per grid size.

A coverage user who asks Sionna RT for a grid uses its RadioMapSolver: a Monte-Carlo estimate of
each cell's path gain averaged over the cell's area, its cost set by ``samples_per_tx``, not by
the cells. sinroute traces points; with ``[grid] samples_per_cell = k`` it averages k x k points
per cell (linear mean). Which is faster for the same accuracy depends on the grid, so both run on
the same case at each grid size and are scored against the same references.

The case: Sionna's ``munich``, the crosscheck's five transmitters 25 m above open ground
(``scripts/crosscheck_sionna.py``), 28 GHz, isotropic antennas, line of sight and specular
reflections to depth 2 (ground included), its 1 km square at ``--altitude-m`` (default 30 m) in
GRID x GRID cells (``--grids``, default 20, 100, 200, 500: 400 to 250,000 cells of 50 to 2 m).
sinroute's receivers are dual-polarised (``polarization = "VH"``): RadioMapSolver's path gain is
the power of the whole arriving field (docs/tracer.md, reflected power), so that is the quantity
both estimate.

Accuracy is per link (a transmitter and a cell): the absolute difference [dB] of the cell's mean
path gain from the reference, over the links whose reference path gain is at least
``LINK_FLOOR_DB`` (-130 dB: with the paper's 23 dBm sites, 22 dB below the receiver noise of
-85 dBm, so that weaker links change no SINR by more than 0.03 dB); a link an estimate gives no
power counts as an infinite error. Reported: the median and the 90th percentile. Two references,
because neither tracer's physics is the other's:

- **sinroute, fine**: sinroute's own cell averages over a fine sub-grid (``REFERENCE_K`` points per
  cell side: 0.5-3 m apart), traced in bands of rows;
- **RadioMapSolver, many samples**: ``--reference-samples`` per transmitter at 1 m cells,
  block-averaged to each grid (a cell's area mean is the mean of its sub-cells'), so the same run
  serves every grid size. Its rays leave on a Fibonacci lattice, so with specular reflection only
  the map does not depend on ``seed`` (checked: seeds 1 and 2 give the same map to 1e-13): its
  error is that of the lattice's discretisation, and more samples is the only way to lower it.

Timed: each configuration's warm call (the second in its process, after ``gc.collect()``; the
first loads the scene, builds the BVH or compiles Dr.Jit's kernels), each tracer in its own
process; sinroute at k = 1, 2, 3, 4 where k^2 x cells <= ``MAX_TIMED_POINTS``, RadioMapSolver at
``--samples``. At equal accuracy: for each sinroute configuration, the fewest samples with which
RadioMapSolver reaches its 90th percentile error, from the measured runs where one does, else
extrapolated by Monte-Carlo's law (error proportional to samples^-1/2 from its most-sampled run,
marked), and that run's time from a straight line fitted to RadioMapSolver's measured times;
the speed-up is that time over sinroute's.

Writes ``results.json``, ``table.md`` and ``accuracy_time.png`` (error against time per grid).
Run it alone on the machine (about 25 minutes at the defaults).

    python scripts/bench_radiomap.py [--grids 20,100,200,500] [--altitude-m 30] [--samples 1e6,1e7,1e8]
                                     [--reference-samples 4e8] [--out runs/bench_radiomap]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

SQUARE_M = 1000.0  # the crosscheck's square, centred on the scene's origin
TX_HEIGHT_M = 25.0
FREQUENCY_HZ = 28e9
LINK_FLOOR_DB = -130.0
MAX_TIMED_POINTS = 1_100_000  # receivers of one timed sinroute trace
REFERENCE_BAND_POINTS = 600_000  # receivers per band of the fine reference
REFERENCE_CELL_M = 1.0  # RadioMapSolver's reference grid: 1 m divides every grid's cell
#: sinroute's fine reference, points per cell side by cells per side (0.5 to 3.1 m apart)
REFERENCE_K = {20: 16, 100: 10, 200: 5, 500: 4}
DRJIT_LLVM = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _sites() -> list[list[float]]:
    from crosscheck_sionna import TARGETS, open_ground_sites

    from maps.sources import city_from_sources

    return open_ground_sites(city_from_sources(["sionna:munich"]), TARGETS).tolist()


def _scenario(sites, grid: int, altitude_m: float, k: int, rows: tuple[int, int] | None = None):
    """sinroute's scenario: GRID x GRID cells over the square (or rows [a, b) of it), k x k points per cell."""
    from raytrace.scenario import Grid, Scenario, TracerSettings, Transmitter

    cell = SQUARE_M / grid
    a, b = rows if rows is not None else (0, grid)
    return Scenario(
        grid=Grid(x0_m=-SQUARE_M / 2 + cell / 2, y0_m=-SQUARE_M / 2 + cell / 2 + a * cell, nx=grid, ny=b - a,
                  cell_m=cell, altitude_m=altitude_m, samples_per_cell=k, polarization="VH"),
        tx=tuple(Transmitter(f"t{i}", float(x), float(y), TX_HEIGHT_M, 0.0) for i, (x, y) in enumerate(sites)),
        tracer=TracerSettings(max_reflections=2, ground_reflection=True, combine="incoherent"))


def _gain(channel_map) -> np.ndarray:
    """Linear path gain [tx, ny, nx] of a one-layer map traced with 0 dBm transmitters."""
    power = np.asarray(channel_map.rx_power_dbm, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        gain = np.where(np.isfinite(power), 10 ** (power / 10), 0.0)
    return gain.reshape(power.shape[0], len(channel_map.y_m), len(channel_map.x_m))


def worker_sinroute(case: dict, folder: Path) -> dict:
    from maps.sources import city_from_sources
    from raytrace.tracer import trace, warm_up

    warm_up()
    city = city_from_sources(["sionna:munich"])
    grid, sites, altitude = case["grid"], case["sites"], case["altitude_m"]
    runs = []
    for k in case["ks"]:
        scenario = _scenario(sites, grid, altitude, k)
        trace(city, scenario, progress=False)  # cold: BVH, cached arrays
        gc.collect()
        started = time.perf_counter()
        channel_map = trace(city, scenario, progress=False)
        seconds = time.perf_counter() - started
        np.save(folder / f"sinroute_{grid}_k{k}.npy", _gain(channel_map).astype(np.float32))
        runs.append({"k": k, "points": grid * grid * k * k, "seconds": seconds, "peak_mb": _peak_mb()})
        del channel_map
        gc.collect()
    return {"runs": runs}


def worker_sinroute_reference(case: dict, folder: Path) -> dict:
    from maps.sources import city_from_sources
    from raytrace.tracer import trace, warm_up

    warm_up()
    city = city_from_sources(["sionna:munich"])
    grid, k = case["grid"], case["k"]
    rows_per_band = max(1, REFERENCE_BAND_POINTS // (grid * k * k))
    bands = []
    started = time.perf_counter()
    for a in range(0, grid, rows_per_band):
        scenario = _scenario(case["sites"], grid, case["altitude_m"], k, (a, min(grid, a + rows_per_band)))
        bands.append(_gain(trace(city, scenario, progress=False)))
    np.save(folder / f"reference_sinroute_{grid}.npy", np.concatenate(bands, axis=1))
    return {"k": k, "points": grid * grid * k * k, "seconds": time.perf_counter() - started, "peak_mb": _peak_mb()}


def _sionna_scene(sites):
    os.environ.setdefault("DRJIT_LIBLLVM_PATH", DRJIT_LLVM)
    try:
        import sionna.rt as rt
        from sionna.rt import PlanarArray, RadioMapSolver, Transmitter, load_scene
    except Exception as exc:  # noqa: BLE001 - any import failure: say what is needed
        raise SystemExit(f"Sionna RT does not load ({exc}); it needs the [sionna] extra and Debian's libllvm19") from None
    scene = load_scene(rt.scene.munich, merge_shapes=False)
    scene.frequency = FREQUENCY_HZ
    scene.tx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    scene.rx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    for i, (x, y) in enumerate(sites):
        scene.add(Transmitter(f"t{i}", position=[float(x), float(y), TX_HEIGHT_M]))
    return scene, RadioMapSolver()


def _radio_map(scene, solver, cell_m: float, altitude_m: float, samples: float, seed: int) -> np.ndarray:
    rm = solver(scene, center=[0.0, 0.0, altitude_m], orientation=[0.0, 0.0, 0.0], size=[SQUARE_M, SQUARE_M],
                cell_size=[cell_m, cell_m], samples_per_tx=int(samples), max_depth=2, los=True,
                specular_reflection=True, diffuse_reflection=False, refraction=False, diffraction=False, seed=seed)
    gain = np.array(rm.path_gain, dtype=np.float64)  # [tx, ny, nx]
    centres = np.array(rm.cell_centers)  # [ny, nx, 3]: rows along y, as sinroute's maps
    if centres[0, 0, 0] > centres[0, -1, 0]:
        gain = gain[:, :, ::-1]
    if centres[0, 0, 1] > centres[-1, 0, 1]:
        gain = gain[:, ::-1, :]
    return gain


def worker_sionna(case: dict, folder: Path) -> dict:
    scene, solver = _sionna_scene(case["sites"])
    grid = case["grid"]
    cell = SQUARE_M / grid
    _radio_map(scene, solver, cell, case["altitude_m"], min(case["samples"]), 1)  # cold: compiles
    runs = []
    for samples in case["samples"]:
        gc.collect()
        started = time.perf_counter()
        gain = _radio_map(scene, solver, cell, case["altitude_m"], samples, 1)
        seconds = time.perf_counter() - started
        np.save(folder / f"sionna_{grid}_{samples:.0e}.npy", gain.astype(np.float32))
        runs.append({"samples": samples, "seconds": seconds, "peak_mb": _peak_mb()})
    return {"runs": runs}


def worker_sionna_reference(case: dict, folder: Path) -> dict:
    scene, solver = _sionna_scene(case["sites"])
    started = time.perf_counter()
    gain = _radio_map(scene, solver, REFERENCE_CELL_M, case["altitude_m"], case["samples"], 1)
    np.save(folder / "reference_sionna_1m.npy", gain)
    return {"samples": case["samples"], "seconds": time.perf_counter() - started, "peak_mb": _peak_mb()}


WORKERS = {"sinroute": worker_sinroute, "sinroute-reference": worker_sinroute_reference,
           "sionna": worker_sionna, "sionna-reference": worker_sionna_reference}


def _run(kind: str, case: dict, folder: Path) -> dict:
    name = f"{kind}_{case.get('grid', 'all')}"
    (folder / f"{name}.case.json").write_text(json.dumps(case))
    result = folder / f"{name}.result.json"
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=os.environ.get("DRJIT_LIBLLVM_PATH", DRJIT_LLVM))
    subprocess.run([sys.executable, __file__, "--worker", kind, "--case", str(folder / f"{name}.case.json"),
                    "--result", str(result), "--out", str(folder)], check=True, env=env)
    return json.loads(result.read_text())


def block_mean(gain: np.ndarray, factor: int) -> np.ndarray:
    """Means of ``factor`` x ``factor`` blocks of the last two axes."""
    t, ny, nx = gain.shape
    return gain.reshape(t, ny // factor, factor, nx // factor, factor).mean(axis=(2, 4))


def errors_db(estimate: np.ndarray, reference: np.ndarray) -> dict:
    """Median and 90th percentile of |estimate / reference| [dB] over the links the reference
    gives at least LINK_FLOOR_DB; a link the estimate gives no power is an infinite error."""
    links = reference >= 10 ** (LINK_FLOOR_DB / 10)
    est, ref = estimate[links].astype(np.float64), reference[links]
    error = np.sort(np.where(est > 0, np.abs(10 * np.log10(np.where(est > 0, est, 1.0) / ref)), np.inf))

    def quantile(q: float) -> float:  # an order statistic, so that infinite errors count as such
        return float(error[min(len(error) - 1, int(np.ceil(q * len(error))) - 1)]) if len(error) else float("nan")

    return {"links": int(links.sum()), "median_db": quantile(0.5), "p90_db": quantile(0.9),
            "links_without_power": int((est <= 0).sum())}


def equal_accuracy(target_p90: float, sionna_runs: list[dict]) -> dict:
    """RadioMapSolver's samples and time to reach a 90th percentile error of ``target_p90`` [dB].

    Between measured runs, interpolated on log-log axes (samples and error; samples and time).
    Beyond them, extrapolated: the error along the slope of the two nearest runs with finite
    errors, taken no shallower than Monte-Carlo's 1/2 (one such run: 1/2), the time in proportion
    to the samples from the nearest run. Both choices give RadioMapSolver the benefit of the doubt
    (its Fibonacci lattice converges faster than random sampling; its fixed cost is not scaled
    down). Where no run has a finite error (more than a tenth of the links without power even at
    the most samples), only a bound: more samples and time than the most-sampled run's."""
    runs = sorted(sionna_runs, key=lambda r: r["samples"])
    log_n_all = np.log10([r["samples"] for r in runs])
    log_t_all = np.log10([r["seconds"] for r in runs])
    finite = [r for r in runs if np.isfinite(r["p90_db"]) and r["p90_db"] > 0]
    if not (np.isfinite(target_p90) and target_p90 > 0):
        return {"samples": None, "seconds": None, "extrapolated": False, "bound": False}
    if not finite:
        return {"samples": runs[-1]["samples"], "seconds": runs[-1]["seconds"], "extrapolated": False, "bound": True}
    log_n = np.log10([r["samples"] for r in finite])
    log_e = np.log10([r["p90_db"] for r in finite])
    target = np.log10(target_p90)
    if len(finite) >= 2 and log_e[-1] <= target <= log_e[0] and np.all(np.diff(log_e) < 0):
        needed = float(np.interp(target, log_e[::-1], log_n[::-1]))
        extrapolated = False
    else:
        beyond = target < log_e[-1]
        pair = slice(-2, None) if beyond else slice(0, 2)
        rate = 0.5
        if len(finite) >= 2:
            rate = max(0.5, -float(np.diff(log_e[pair])[0] / np.diff(log_n[pair])[0]))
        anchor = -1 if beyond else 0
        needed = float(log_n[anchor] + (log_e[anchor] - target) / rate)
        extrapolated = True
    if log_n_all[0] <= needed <= log_n_all[-1]:
        seconds = 10 ** float(np.interp(needed, log_n_all, log_t_all))
    else:
        anchor = -1 if needed > log_n_all[-1] else 0
        seconds = runs[anchor]["seconds"] * 10 ** (needed - log_n_all[anchor])
    return {"samples": 10 ** needed, "seconds": float(seconds), "extrapolated": extrapolated, "bound": False}


def score(folder: Path, grids: list[int], sinroute: dict, sionna: dict) -> list[dict]:
    sionna_ref = np.load(folder / "reference_sionna_1m.npy")
    rows = []
    for grid in grids:
        cell = SQUARE_M / grid
        references = {"sinroute": np.load(folder / f"reference_sinroute_{grid}.npy"),
                      "sionna": block_mean(sionna_ref, int(round(cell / REFERENCE_CELL_M)))}
        ours = [dict(run) for run in sinroute[grid]["runs"]]
        theirs = [dict(run) for run in sionna[grid]["runs"]]
        for reference_name, reference in references.items():
            scored_ours = [{**r, **errors_db(np.load(folder / f"sinroute_{grid}_k{r['k']}.npy"), reference)}
                           for r in ours]
            scored_theirs = [{**r, **errors_db(np.load(folder / f"sionna_{grid}_{r['samples']:.0e}.npy"), reference)}
                             for r in theirs]
            for run in scored_ours:
                peer = equal_accuracy(run["p90_db"], scored_theirs)
                run["radiomap_at_equal_p90"] = peer
                run["speedup"] = peer["seconds"] / run["seconds"] if peer["seconds"] else None
                run["speedup_is_lower_bound"] = peer["bound"]
            rows.append({"grid": grid, "cells": grid * grid, "cell_m": cell, "reference": reference_name,
                         "sinroute": scored_ours, "radiomap": scored_theirs})
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| cells (size) | reference | sinroute k | points | sinroute s | median / p90 error dB | "
             "RadioMapSolver samples at that p90 | its s | speed-up |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        for run in row["sinroute"]:
            peer = run["radiomap_at_equal_p90"]
            mark = " (extrapolated)" if peer["extrapolated"] else ""
            more = "> " if peer["bound"] else ""
            samples = f"{more}{peer['samples']:.1e}{mark}" if peer["samples"] else ""
            seconds = f"{more}{peer['seconds']:.1f}" if peer["seconds"] else ""
            speedup = f"{more}{run['speedup']:.0f}x" if run["speedup"] else ""
            lines.append(f"| {row['cells']:,} ({row['cell_m']:g} m) | {row['reference']} | {run['k']} | "
                         f"{run['points']:,} | {run['seconds']:.2f} | {run['median_db']:.3f} / {run['p90_db']:.3f} | "
                         f"{samples} | {seconds} | {speedup} |")
    lines += ["", "| cells (size) | reference | RadioMapSolver samples | s | median / p90 error dB | links without power |",
              "|---:|---|---:|---:|---:|---:|"]
    for row in rows:
        for run in row["radiomap"]:
            lines.append(f"| {row['cells']:,} ({row['cell_m']:g} m) | {row['reference']} | {run['samples']:.0e} | "
                         f"{run['seconds']:.2f} | {run['median_db']:.3f} / {run['p90_db']:.3f} | "
                         f"{run['links_without_power']:,} of {run['links']:,} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grids = sorted({row["grid"] for row in rows})
    fig, axes = plt.subplots(1, len(grids), figsize=(4.2 * len(grids), 4.2), squeeze=False)
    for ax, grid in zip(axes[0], grids):
        for row in (r for r in rows if r["grid"] == grid):
            style = "-" if row["reference"] == "sinroute" else "--"
            for tool, runs, marker in (("sinroute", row["sinroute"], "o"), ("RadioMapSolver", row["radiomap"], "s")):
                p90 = [min(r["p90_db"], 60.0) for r in runs]
                against = "sinroute's fine sub-grid" if row["reference"] == "sinroute" else "RadioMapSolver's most samples"
                ax.plot([r["seconds"] for r in runs], p90, style, marker=marker, label=f"{tool} against {against}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("seconds (warm)")
        ax.set_ylabel("90th percentile error [dB]")
        ax.set_title(f"{grid * grid:,} cells of {SQUARE_M / grid:g} m")
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, frameon=False)
    fig.suptitle("munich, 5 transmitters, depth 2: accuracy of the cell means against time "
                 "(60 dB: more than a tenth of the links without power)")
    fig.tight_layout(rect=(0, 0.12, 1, 0.95))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _floats(text: str, flag: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"{flag}: a comma-separated list of numbers, not {text!r}") from None
    if not values or not all(np.isfinite(v) and v > 0 for v in values):
        raise SystemExit(f"{flag}: positive finite numbers, not {text!r}")
    return values


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", default="20,100,200,500", help="cells per side of the 1 km square (of 20, 100, 200, 500)")
    parser.add_argument("--altitude-m", type=float, default=30.0)
    parser.add_argument("--samples", default="1e6,1e7,1e8", help="RadioMapSolver's samples_per_tx, timed")
    parser.add_argument("--reference-samples", type=float, default=4e8)
    parser.add_argument("--out", type=Path, default=Path("runs/bench_radiomap"))
    parser.add_argument("--rescore", action="store_true", help="score the runs already in --out again, tracing nothing")
    parser.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    parser.add_argument("--case", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        result = WORKERS[args.worker](json.loads(args.case.read_text()), args.out)
        args.result.write_text(json.dumps(result))
        return 0
    grids = [int(v) for v in _floats(args.grids, "--grids")]
    if any(g not in REFERENCE_K for g in grids):
        raise SystemExit(f"--grids: each of {sorted(REFERENCE_K)}, not {args.grids!r}")
    if not (np.isfinite(args.altitude_m) and 1.0 <= args.altitude_m <= 1000.0):
        raise SystemExit("--altitude-m: from 1 to 1000 m")
    samples = sorted(_floats(args.samples, "--samples"))
    reference_samples = _floats(str(args.reference_samples), "--reference-samples")[0]
    args.out.mkdir(parents=True, exist_ok=True)

    sites = _sites()
    base = {"sites": sites, "altitude_m": args.altitude_m}
    sinroute, sionna, references = {}, {}, {}
    if args.rescore:
        def load(name: str) -> dict:
            path = args.out / f"{name}.result.json"
            if not path.is_file():
                raise SystemExit(f"--rescore: {path} is missing; run without --rescore first")
            return json.loads(path.read_text())

        sinroute = {grid: load(f"sinroute_{grid}") for grid in grids}
        sionna = {grid: load(f"sionna_{grid}") for grid in grids}
        references = {**{grid: load(f"sinroute-reference_{grid}") for grid in grids}, "sionna": load("sionna-reference_all")}
    for grid in grids if not args.rescore else ():
        ks = [k for k in (1, 2, 3, 4) if grid * grid * k * k <= MAX_TIMED_POINTS]
        print(f"grid {grid} x {grid}: sinroute k = {ks}", flush=True)
        sinroute[grid] = _run("sinroute", {**base, "grid": grid, "ks": ks}, args.out)
        print(f"grid {grid} x {grid}: RadioMapSolver {samples}", flush=True)
        sionna[grid] = _run("sionna", {**base, "grid": grid, "samples": samples}, args.out)
        print(f"grid {grid} x {grid}: sinroute's fine reference (k = {REFERENCE_K[grid]})", flush=True)
        references[grid] = _run("sinroute-reference", {**base, "grid": grid, "k": REFERENCE_K[grid]}, args.out)
    if not args.rescore:
        print(f"RadioMapSolver's reference: {reference_samples:.0e} samples at 1 m", flush=True)
        references["sionna"] = _run("sionna-reference", {**base, "samples": reference_samples}, args.out)
    rows = score(args.out, grids, sinroute, sionna)
    settings = {"scene": "sionna:munich", "sites": sites, "tx_height_m": TX_HEIGHT_M, "altitude_m": args.altitude_m,
                "frequency_hz": FREQUENCY_HZ, "depth": 2, "rx_polarization": "VH", "link_floor_db": LINK_FLOOR_DB,
                "grids": grids, "samples": samples, "reference_samples": reference_samples,
                "reference_k": {g: REFERENCE_K[g] for g in grids}}
    (args.out / "results.json").write_text(json.dumps({"settings": settings, "references": references,
                                                       "rows": rows}, indent=1))
    text = table(rows)
    (args.out / "table.md").write_text(text)
    plot(rows, args.out / "accuracy_time.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
