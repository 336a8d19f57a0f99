#!/usr/bin/env python
"""Which is right about reflected power over a coverage grid: sinroute's image method or Sionna
RT's RadioMapSolver, judged by the closed form of mirror images.

Two scenes of perfectly conducting planes (ITU-R P.2040 metal, 1e7 S/m; |Gamma| = 1 to 1e-4 for
either polarisation, so that the closed form needs no material model), 28 GHz, an isotropic
V-polarised transmitter (a vertical dipole's image in a conducting plane, horizontal or vertical,
is a dipole of the same orientation: the reflected power of an image path is (lambda / 4 pi d)^2
with d the image's distance, exactly, in geometrical optics):

- ``ground``: one 4 km square ground plane, the transmitter 10 m above it, a 400 x 400 m grid of
  10 m cells 30 m above it: line of sight and first order (the ground bounce);
- ``canyon``: two walls 30 m apart (y = +-15 m, 4 km long, 200 m high), no ground, the
  transmitter between them 10 m up, a 400 x 28 m grid of 4 m cells at its height 20 to 420 m down
  the street: line of sight, first order (each wall) and second order (wall to wall, both ways).

Per order, the power of that order alone (the map with it minus the map without it, linear),
averaged over each cell's area (8 x 8 points per cell for the closed form and for sinroute's
``samples_per_cell``; RadioMapSolver averages over the cell by construction), and compared as the
ratio of the grid's total power [dB] (unbiased for RadioMapSolver's Monte-Carlo estimate: its
noise averages out) and the median over cells of the per-cell ratio. RadioMapSolver runs with
``samples_per_tx`` 1e7 (``--samples``) and a fixed seed; each tracer in its own process.

    python scripts/judge_reflection.py [--samples 10000000] [--out runs/judge_reflection]

And ``munich`` (no closed form): Sionna's scene, the crosscheck's five transmitters 25 m above open
ground, 20 x 20 cells of 50 m at 150 m, orders 0-2, both tracers against each other, sinroute with
its receivers V-polarised (its maps) and also H-polarised: RadioMapSolver's path gain is the power
of the whole arriving field, both polarisations, so that its match is sinroute's V + H.

Writes ``results.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))
from judge_shadow import add_worker_arguments, ran_as_worker, write_meshes  # noqa: E402 - the script beside this one

FREQUENCY_HZ = 28e9
WAVELENGTH_M = 299_792_458.0 / FREQUENCY_HZ
SUB = 8  # points per cell side for the cell averages

SCENES = {
    "ground": {"tx": [0.0, 0.0, 10.0], "centre": [0.0, 0.0, 30.0], "size": [400.0, 400.0], "cell": 10.0,
               "orders": (0, 1), "material": "metal"},
    "canyon": {"tx": [0.0, 0.0, 10.0], "centre": [220.0, 0.0, 14.0], "size": [400.0, 28.0], "cell": 4.0,
               "orders": (0, 1, 2), "material": "metal"},
    "plate": {"tx": [0.0, 0.0, 10.0], "centre": [-70.0, 0.0, 14.0], "size": [220.0, 200.0], "cell": 5.0,
              "orders": (0, 1), "material": "metal"},
    "ground-concrete": {"tx": [0.0, 0.0, 10.0], "centre": [0.0, 0.0, 30.0], "size": [400.0, 400.0], "cell": 10.0,
                         "orders": (0, 1), "material": "concrete"},
    **{f"ground-{m}": {"tx": [0.0, 0.0, 10.0], "centre": [0.0, 0.0, 30.0], "size": [400.0, 400.0], "cell": 10.0,
                        "orders": (0, 1), "material": m} for m in ("marble", "brick", "wood")},
    "canyon-concrete": {"tx": [0.0, 0.0, 10.0], "centre": [220.0, 0.0, 14.0], "size": [400.0, 28.0], "cell": 4.0,
                         "orders": (0, 1, 2), "material": "concrete"},
}
#: ITU-R P.2040-3 Table 3 (a, b, c, d): eta' = a f^b, sigma = c f^d [S/m], f in GHz; and the
#: thickness of the scenes' slabs [m]
ITU = {"metal": (1.0, 0.0, 1e7, 0.0), "concrete": (5.24, 0.0, 0.0462, 0.7822), "marble": (7.074, 0.0, 0.0055, 0.9262),
       "brick": (3.91, 0.0, 0.0238, 0.16), "wood": (1.99, 0.0, 0.0047, 1.0718)}
THICKNESS_M = 0.1
WALL_Y_M = 15.0
#: the finite plate: its front face on x = PLATE_X_M, |y| <= PLATE_HALF_WIDTH_M, 0 <= z <= PLATE_HEIGHT_M
PLATE_X_M, PLATE_HALF_WIDTH_M, PLATE_HEIGHT_M = 40.0, 15.0, 20.0


def _meshes(name: str) -> dict:
    import trimesh

    if name.startswith("ground"):
        plane = trimesh.Trimesh(vertices=[[-2000, -2000, 0], [2000, -2000, 0], [2000, 2000, 0], [-2000, 2000, 0]],
                                faces=[[0, 1, 2], [0, 2, 3]])
        return {"ground": plane}
    if name == "plate":
        plate = trimesh.creation.box([0.2, 2 * PLATE_HALF_WIDTH_M, PLATE_HEIGHT_M])
        plate.apply_translation([PLATE_X_M + 0.1, 0.0, PLATE_HEIGHT_M / 2])
        return {"plate": plate}
    walls = {}
    for side, y in (("north", WALL_Y_M), ("south", -WALL_Y_M)):
        box = trimesh.creation.box([4000.0, 2.0, 200.0])
        box.apply_translation([0.0, y + np.sign(y) * 1.0, 100.0])  # the inner face at |y| = 15 m
        walls[side] = box
    return walls


def _cell_points(spec: dict, sub: int) -> np.ndarray:
    """(ny, nx, sub * sub, 3) points: ``sub`` x ``sub`` per cell, at the cell's sub-cell centres."""
    (cx, cy, z), (sx, sy), c = spec["centre"], spec["size"], spec["cell"]
    nx, ny = int(round(sx / c)), int(round(sy / c))
    xs = cx - sx / 2 + c * (np.arange(nx)[:, None] + (np.arange(sub)[None, :] + 0.5) / sub)  # (nx, sub)
    ys = cy - sy / 2 + c * (np.arange(ny)[:, None] + (np.arange(sub)[None, :] + 0.5) / sub)
    gx = np.broadcast_to(xs[None, :, None, :], (ny, nx, sub, sub))
    gy = np.broadcast_to(ys[:, None, :, None], (ny, nx, sub, sub))
    return np.stack([gx.reshape(ny, nx, -1), gy.reshape(ny, nx, -1), np.full((ny, nx, sub * sub), z)], axis=-1)


def _eta(material: str) -> complex:
    a, b, c, d = ITU[material]
    f_ghz = FREQUENCY_HZ / 1e9
    return complex(a * f_ghz ** b, -17.98 * c * f_ghz ** d / f_ghz)


def slab_reflection(eta: complex, cos_theta: np.ndarray, thickness_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(R_TE, R_TM) of a single-layer slab, ITU-R P.2040-3 section 3.4 (eq. 43-46):
    R = r (1 - e^{-j2q}) / (1 - r^2 e^{-j2q}), q = 2 pi d / lambda sqrt(eta - sin^2 theta), with the
    half-space Fresnel coefficients r (eq. 31-32)."""
    sin2 = 1.0 - cos_theta ** 2
    root = np.sqrt(eta - sin2 + 0j)
    r_te = (cos_theta - root) / (cos_theta + root)
    r_tm = (eta * cos_theta - root) / (eta * cos_theta + root)
    phase = np.exp(-2j * (2 * np.pi * thickness_m / WAVELENGTH_M) * root)
    return tuple(r * (1 - phase) / (1 - r ** 2 * phase) for r in (r_te, r_tm))


def _planes(name: str) -> dict:
    """The scene's reflecting planes: (point, unit normal towards the transmitter's side)."""
    if name.startswith("ground"):
        return {"g": (np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))}
    if name == "plate":
        return {"p": (np.array([PLATE_X_M, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))}
    return {"n": (np.array([0.0, WALL_Y_M, 0.0]), np.array([0.0, -1.0, 0.0])),
            "s": (np.array([0.0, -WALL_Y_M, 0.0]), np.array([0.0, 1.0, 0.0]))}


def _mirror(points: np.ndarray, plane) -> np.ndarray:
    point, normal = plane
    return points - 2 * ((points - point) @ normal)[..., None] * normal


def image_path_gain(tx: np.ndarray, rx: np.ndarray, sequence: list, eta: complex, within=None) -> np.ndarray:
    """Power gain (rx,) of the mirror-image path tx -> planes of ``sequence`` -> rx, with a
    vertical (theta-polarised) isotropic source: the field's vector carried through each
    reflection (TE and TM parts with :func:`slab_reflection`), (lambda / 4 pi d)^2 over the
    unfolded length d; the total power of the arriving field (both polarisations)."""
    images = [tx]
    for plane in sequence:
        images.append(_mirror(images[-1], plane))
    points = [rx]
    for k in range(len(sequence) - 1, -1, -1):  # back from the receiver: where each segment meets its plane
        point, normal = sequence[k]
        a, b = points[0], images[k + 1]
        t = ((point - a) @ normal) / ((b - a) @ normal)
        points.insert(0, a + t[..., None] * (b - a))
    points.insert(0, np.broadcast_to(tx, rx.shape))
    first = points[1] - points[0]
    k_in = first / np.linalg.norm(first, axis=-1, keepdims=True)
    # a vertical dipole's field: theta-hat of the departure direction
    horizontal = np.linalg.norm(k_in[..., :2], axis=-1, keepdims=True)
    phi_hat = np.where(horizontal > 1e-12, np.stack([-k_in[..., 1], k_in[..., 0], 0 * k_in[..., 0]], -1)
                       / np.maximum(horizontal, 1e-12), np.array([0.0, 1.0, 0.0]))
    field = np.cross(phi_hat, k_in).astype(complex)  # theta-hat
    for k, (_, normal) in enumerate(sequence):
        out = points[k + 2] - points[k + 1]
        k_out = out / np.linalg.norm(out, axis=-1, keepdims=True)
        perp = np.cross(k_in, normal)
        perp = perp / np.linalg.norm(perp, axis=-1, keepdims=True)
        par_in, par_out = np.cross(perp, k_in), np.cross(perp, k_out)
        cos_theta = np.abs(k_in @ normal)
        r_te, r_tm = slab_reflection(eta, cos_theta, THICKNESS_M)
        e_perp, e_par = np.sum(field * perp, -1), np.sum(field * par_in, -1)
        field = (r_te * e_perp)[..., None] * perp + (r_tm * e_par)[..., None] * par_out
        k_in = k_out
    length = sum(np.linalg.norm(points[k + 1] - points[k], axis=-1) for k in range(len(points) - 1))
    gain = np.sum(np.abs(field) ** 2, -1) * (WAVELENGTH_M / (4 * np.pi * length)) ** 2
    if within is not None:  # a finite face: the path exists where its reflection point lies on it
        for point in points[1:-1]:
            gain = np.where(within(point), gain, 0.0)
    return gain


def closed_form(name: str, spec: dict) -> dict:
    """Per order, the cell-averaged power of the mirror-image paths (linear, (ny, nx))."""
    points = _cell_points(spec, SUB)
    tx, eta, planes = np.asarray(spec["tx"]), _eta(spec["material"]), _planes(name)
    sequences = {0: [[]], 1: [[p] for p in planes]}
    sequences[2] = [[a, b] for a in planes for b in planes if a != b]
    within = None
    if name == "plate":
        def within(q):
            return (np.abs(q[..., 1]) <= PLATE_HALF_WIDTH_M) & (q[..., 2] >= 0.0) & (q[..., 2] <= PLATE_HEIGHT_M)
    return {order: sum(image_path_gain(tx, points, [planes[p] for p in seq], eta, within).mean(axis=-1)
                       for seq in sequences[order]).tolist() for order in spec["orders"]}


def worker_sinroute(case: dict) -> dict:
    from maps.sources import city_from_sources
    from raytrace.scenario import Grid, Scenario, TracerSettings, Transmitter
    from raytrace.tracer import trace

    spec = case["spec"]
    city = city_from_sources([case["scene"]])
    txs = spec.get("txs") or [spec["tx"]]
    (cx, cy, z), (sx, sy), c = spec["centre"], spec["size"], spec["cell"]
    nx, ny = int(round(sx / c)), int(round(sy / c))
    ground = float(city.mesh.bounds[0, 2])
    maps = {}
    for order, polarization in ((o, p) for p in case.get("rx_polarizations", ["V"]) for o in spec["orders"]):
        scenario = Scenario(
            grid=Grid(x0_m=cx - sx / 2 + c / 2, y0_m=cy - sy / 2 + c / 2, nx=nx, ny=ny, cell_m=c,
                      altitude_m=z - ground, samples_per_cell=SUB, polarization=polarization),
            tx=tuple(Transmitter(f"t{i}", *t[:2], t[2] - ground, 0.0) for i, t in enumerate(txs)),
            tracer=TracerSettings(max_reflections=order, ground_reflection=True, combine="incoherent"))
        channel_map = trace(city, scenario, progress=False)
        power = (10 ** (channel_map.rx_power_dbm / 10)).sum(axis=0)  # over the transmitters
        key = order if polarization == "V" else f"{order}{polarization}"
        maps[key] = power.tolist()
    return {"cumulative": maps}


def worker_sionna(case: dict) -> dict:
    from sionna.rt import PlanarArray, RadioMapSolver, Transmitter, load_scene

    spec = case["spec"]
    if case["scene"].startswith("sionna:"):
        import sionna.rt as rt

        scene = load_scene(getattr(rt.scene, case["scene"][len("sionna:"):]), merge_shapes=False)
    else:
        scene = load_scene(case["scene"], merge_shapes=False)
    scene.frequency = FREQUENCY_HZ
    scene.tx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    scene.rx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    for i, t in enumerate(spec.get("txs") or [spec["tx"]]):
        scene.add(Transmitter(f"t{i}", position=[float(v) for v in t]))
    solver = RadioMapSolver()
    maps = {}
    for order in spec["orders"]:
        rm = solver(scene, center=[float(v) for v in spec["centre"]], orientation=[0.0, 0.0, 0.0],
                    size=[float(v) for v in spec["size"]], cell_size=[spec["cell"], spec["cell"]],
                    samples_per_tx=int(case["samples"]), max_depth=max(order, 1), los=True,
                    specular_reflection=order > 0, diffuse_reflection=False, refraction=False, diffraction=False,
                    seed=1)
        maps[order] = np.array(rm.path_gain).sum(axis=0).tolist()  # over the transmitters
    return {"cumulative": maps}


def _run(kind: str, case: dict, folder: Path) -> dict:
    (folder / "case.json").write_text(json.dumps(case))
    result = folder / f"{kind}.json"
    subprocess.run([sys.executable, __file__, "--worker", kind, "--case", str(folder / "case.json"),
                    "--result", str(result)], check=True)
    return json.loads(result.read_text())


def _orders(cumulative: dict) -> dict:
    """Power of each order alone: the cumulative maps' differences (linear)."""
    keys = sorted(int(k) for k in cumulative)
    maps = {k: np.asarray(cumulative[str(k)] if str(k) in cumulative else cumulative[k]) for k in keys}
    return {k: maps[k] - (maps[keys[i - 1]] if i else 0.0) for i, k in enumerate(keys)}


def judge(name: str, exact: dict, found: dict) -> list[dict]:
    rows = []
    for tracer, result in found.items():
        orders = _orders(result["cumulative"])
        for order, power in orders.items():
            truth = np.asarray(exact[str(order)] if str(order) in exact else exact[order])
            with np.errstate(divide="ignore", invalid="ignore"):
                per_cell = 10 * np.log10(power / truth)
            finite = np.isfinite(per_cell)
            rows.append({"scene": name, "material": SCENES[name]["material"], "tracer": tracer, "order": order, "cells": int(truth.size),
                         "total_ratio_db": float(10 * np.log10(power.sum() / truth.sum())),
                         "median_cell_ratio_db": float(np.median(per_cell[finite])) if finite.any() else None,
                         "p90_abs_cell_ratio_db": float(np.percentile(np.abs(per_cell[finite]), 90))
                         if finite.any() else None,
                         "cells_without_power": int((~finite).sum())})
    return rows


def munich_case(samples: float) -> dict:
    """Sionna's munich with the crosscheck's five transmitters (25 m above open ground), its
    20 x 20 grid of 50 m cells at 150 m: no closed form; the two tracers against each other."""
    from crosscheck_sionna import (
        GRID_CELL_M,
        GRID_N,
        RX_ALTITUDE_M,
        TARGETS,
        TX_HEIGHT_M,
        open_ground_sites,
    )

    from maps.sources import city_from_sources

    city = city_from_sources(["sionna:munich"])
    ground = float(city.mesh.bounds[0, 2])
    sites = open_ground_sites(city, TARGETS)
    size = GRID_N * GRID_CELL_M
    spec = {"txs": [[float(x), float(y), ground + TX_HEIGHT_M] for x, y in sites], "tx": None,
            "centre": [0.0, 0.0, ground + RX_ALTITUDE_M], "size": [size, size], "cell": GRID_CELL_M,
            "orders": (0, 1, 2), "material": "the scene's"}
    return {"scene": "sionna:munich", "spec": spec, "samples": samples, "rx_polarizations": ["V", "H"]}


def compare_tracers(found: dict) -> list[dict]:
    """Per order: Sionna's total over the grid against sinroute's with a V receiver and with the
    whole field (V + H) [dB], and the median over the cells both give power of the per-cell ratio
    to sinroute's V + H."""
    cumulative = found["sinroute"]["cumulative"]
    ours_v = _orders({k: v for k, v in cumulative.items() if not str(k).endswith("H")})
    ours_h = _orders({str(k)[:-1]: v for k, v in cumulative.items() if str(k).endswith("H")})
    theirs = _orders(found["sionna"]["cumulative"])
    rows = []
    for order in ours_v:
        v, b = np.asarray(ours_v[order]), np.asarray(theirs[order])
        both_pol = v + np.asarray(ours_h[order])
        both = (both_pol > 0) & (b > 0)
        rows.append({"scene": "munich", "order": order, "cells": int(v.size),
                     "sionna_over_sinroute_v_total_db": float(10 * np.log10(b.sum() / v.sum())),
                     "sionna_over_sinroute_v_plus_h_total_db": float(10 * np.log10(b.sum() / both_pol.sum())),
                     "median_cell_db_over_v_plus_h": float(np.median(10 * np.log10(b[both] / both_pol[both])))
                     if both.any() else None,
                     "cells_sinroute_only": int(((both_pol > 0) & (b <= 0)).sum()),
                     "cells_sionna_only": int(((b > 0) & (both_pol <= 0)).sum())})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=float, default=1e7, help="RadioMapSolver's samples_per_tx")
    parser.add_argument("--out", type=Path, default=Path("runs/judge_reflection"))
    parser.add_argument("--scenes", default=",".join([*SCENES, "munich"]),
                        help=f"comma-separated, of {', '.join(SCENES)}, munich")
    add_worker_arguments(parser)
    args = parser.parse_args(argv)
    if ran_as_worker(args, {"sinroute": worker_sinroute, "sionna": worker_sionna}):
        return 0
    rows = []
    names = [n.strip() for n in args.scenes.split(",") if n.strip()]
    unknown = sorted(set(names) - set(SCENES) - {"munich"})
    if unknown:
        raise SystemExit(f"unknown scenes {unknown}; allowed: {', '.join(SCENES)}")
    for name in names:
        if name == "munich":
            folder = args.out / "munich"
            folder.mkdir(parents=True, exist_ok=True)
            case = munich_case(args.samples)
            found = {kind: _run(kind, case, folder) for kind in ("sinroute", "sionna")}
            for row in compare_tracers(found):
                rows.append(row)
                print(json.dumps(row), flush=True)
            continue
        spec = SCENES[name]
        folder = args.out / name.replace(", ", "_")
        xml = write_meshes(_meshes(name), spec["material"], folder.with_name(folder.name.replace(", ", "_")))
        case = {"scene": str(xml), "spec": spec, "samples": args.samples}
        exact = closed_form(name, spec)
        found = {kind: _run(kind, case, folder) for kind in ("sinroute", "sionna")}
        for row in judge(name, exact, found):
            rows.append(row)
            print(json.dumps(row), flush=True)
    (args.out / "results.json").write_text(json.dumps({"frequency_hz": FREQUENCY_HZ,
                                                       "scenes": {n: SCENES[n] for n in names if n in SCENES},
                                                       "samples_per_tx": args.samples, "rows": rows}, indent=1))
    print(f"wrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
