#!/usr/bin/env python
"""Which tracer is right in the shadow: sinroute and Sionna RT's PathSolver against ITU-R P.526's
closed forms, on building profiles where those apply.

Profiles, each a set of buildings 600 m long (along y) standing on flat ground, the transmitter
200 m before the first building at 20 m, receivers in the vertical plane y = 0 behind the last one
(150, 300 and 600 m beyond it; 2 to 28 m above the ground, below every roof, so every receiver
is in the deep shadow):

- ``ridge``: one knife-like building, a gabled prism 30 m high on a 2 m base (a 3.8 deg wedge,
  n = 1.98): P.526's single knife edge J(nu), which in the paraxial region (every diffraction
  angle here is under 15 deg) is the exact half-plane solution for either polarisation;
- ``two``: a 25 m ridge 40 m before a 30 m one, so that the second dominates: P.526's Deygout,
  Epstein-Peterson and Bullington methods, which here collapse to nearly the one edge;
- ``row``: three equal 30 m ridges 40 m apart, every one obstructing: only paths over two or
  three edges reach the receivers;
- ``thick``: one 20 m deep flat-roofed block, 30 m high: only paths over both roof edges reach.

Every face of a profile is of one ITU-R P.2040 material: metal (conductivity 1e7 S/m, a perfect
conductor) or concrete, the material of most city walls (in the paraxial shadow the knife edge's
loss hardly depends on the screen's material: Kirchhoff's J(nu) holds for any); 28 GHz, vertical
polarisation, isotropic antennas. Both tracers read the
same Mitsuba XML + PLY scene the script writes; both trace line of sight, one reflection and one
diffraction (sinroute ``diffraction = true``; Sionna ``diffraction=True``, lit region included,
``samples_per_src`` 1e6). Compared per receiver: the loss of the diffracted path D (the strongest
single-diffraction path) against free space over the direct distance, beside the closed form.
Each tracer runs in its own process.

    python scripts/judge_shadow.py [--out runs/judge_shadow] [--reuse-sionna]

Writes ``results.json`` (per profile and receiver: nu, the diffraction angle, each method's loss,
each tracer's loss or null where it finds no D path) and ``judge_shadow.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

FREQUENCY_HZ = 28e9
WAVELENGTH_M = 299_792_458.0 / FREQUENCY_HZ
TX = (-200.0, 20.0)  # (x, height) [m], y = 0
BEYOND_M = (150.0, 300.0, 600.0)
RX_HEIGHTS_M = (2.0, 5.0, 10.0, 15.0, 20.0, 25.0, 28.0)
LENGTH_M = 600.0

#: building profiles: ("ridge", x, height, half base) or ("block", x0, x1, height), and the ITU-R
#: P.2040 material of every face
PROFILES = {
    "ridge": ([("ridge", 0.0, 30.0, 1.0)], "metal"),
    "ridge, concrete": ([("ridge", 0.0, 30.0, 1.0)], "concrete"),
    "two": ([("ridge", 0.0, 25.0, 1.0), ("ridge", 40.0, 30.0, 1.0)], "metal"),
    "two, concrete": ([("ridge", 0.0, 25.0, 1.0), ("ridge", 40.0, 30.0, 1.0)], "concrete"),
    "row": ([("ridge", 0.0, 30.0, 1.0), ("ridge", 40.0, 30.0, 1.0), ("ridge", 80.0, 30.0, 1.0)], "metal"),
    "thick": ([("block", -10.0, 10.0, 30.0)], "concrete"),
}


def edges_of(profile) -> list[tuple[float, float]]:
    """The profile's diffracting edges (x, height) in the plane y = 0."""
    edges = []
    for part in profile:
        if part[0] == "ridge":
            edges.append((part[1], part[2]))
        else:
            edges += [(part[1], part[3]), (part[2], part[3])]
    return edges


def receivers(profile) -> np.ndarray:
    """(n, 3) receivers behind the profile's last building."""
    last = max(x for x, _ in edges_of(profile))
    return np.array([(last + b, 0.0, h) for b in BEYOND_M for h in RX_HEIGHTS_M])


def _mesh(profile):
    import trimesh
    from shapely.geometry import Polygon

    parts = []
    for part in profile:
        if part[0] == "ridge":
            _, x, h, w = part
            outline = Polygon([(x - w, 0.0), (x + w, 0.0), (x, h)])
        else:
            _, x0, x1, h = part
            outline = Polygon([(x0, 0.0), (x1, 0.0), (x1, h), (x0, h)])
        prism = trimesh.creation.extrude_polygon(outline, LENGTH_M)  # in (x, y) then up z: turn y into z
        prism.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        prism.apply_translation([0.0, LENGTH_M / 2, 0.0])
        parts.append(prism)
    buildings = trimesh.util.concatenate(parts)
    buildings.fix_normals()
    ground = trimesh.Trimesh(vertices=[[-1500, -1500, 0], [1500, -1500, 0], [1500, 1500, 0], [-1500, 1500, 0]],
                             faces=[[0, 1, 2], [0, 2, 3]])
    return buildings, ground


def write_meshes(meshes: dict, material: str, folder: Path) -> Path:
    """A Mitsuba scene both tracers read: each mesh of ``meshes`` (name: trimesh) as a PLY shape of
    ``material`` (an ITU-R P.2040 type)."""
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    shapes = []
    for name, mesh in meshes.items():
        mesh.export(folder / "meshes" / f"{name}.ply", encoding="binary")
        shapes.append(f"""    <shape type="ply" id="mesh-{name}">
        <string name="filename" value="meshes/{name}.ply"/>
        <boolean name="face_normals" value="true"/>
        <ref id="material" name="bsdf"/>
    </shape>""")
    xml = folder / "scene.xml"
    xml.write_text(f"""<scene version="2.1.0">
    <bsdf type="itu-radio-material" id="material">
        <string name="type" value="{material}"/>
        <float name="thickness" value="0.1"/>
    </bsdf>
{chr(10).join(shapes)}
</scene>
""")
    return xml


def write_scene(profile, material: str, folder: Path) -> Path:
    """The profile as a Mitsuba scene both tracers read: buildings and ground of ``material``."""
    buildings, ground = _mesh(profile)
    return write_meshes({"buildings": buildings, "ground": ground}, material, folder)


def _strongest_d(num_rx: int, rx, power_db, kinds, points, edge_xy) -> list:
    """Per receiver the gain [dB] of its strongest single-diffraction path (with ``edge_xy``, only
    those diffracted within 1 m of that vertical edge), None where there is none."""
    best = [None] * num_rx
    for r, p, k, q in zip(rx, power_db, kinds, points):
        if k != "D" or (edge_xy is not None and math.hypot(q[0] - edge_xy[0], q[1] - edge_xy[1]) > 1.0):
            continue
        if best[r] is None or p > best[r]:
            best[r] = float(p)
    return best


def worker_sinroute(case: dict) -> dict:
    from maps.sources import city_from_sources
    from raytrace.scenario import Grid, RxPoint, Scenario, TracerSettings, Transmitter
    from raytrace.tracer import trace

    city = city_from_sources([case["scene"]])
    pol, (x, y, z) = case["polarization"], case["tx"]
    scenario = Scenario(grid=Grid(polarization=pol), tx=(Transmitter("t", x, y, z, 0.0, polarization=pol),),
                        rx=tuple(RxPoint(*map(float, point)) for point in case["rx"]),
                        tracer=TracerSettings(max_reflections=1, diffraction=True, ground_reflection=True))
    _, paths = trace(city, scenario, progress=False, return_paths=True)
    kinds = [str(k) for k in paths.interactions]
    points = [paths.vertices(i)[1] if paths.num_interactions[i] else (0.0, 0.0, 0.0) for i in range(paths.num_paths)]
    return {"d_gain_db": _strongest_d(len(case["rx"]), paths.rx, paths.power_dbm, kinds, points, case["edge_xy"]),
            "paths_by_kind": {k: kinds.count(k) for k in sorted(set(kinds))}}


def worker_sionna(case: dict) -> dict:
    from sionna.rt import PathSolver, PlanarArray, Receiver, Transmitter, load_scene

    scene = load_scene(case["scene"], merge_shapes=False)
    scene.frequency = FREQUENCY_HZ
    scene.tx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization=case["polarization"])
    scene.rx_array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization=case["polarization"])
    scene.add(Transmitter("t", position=[float(v) for v in case["tx"]]))
    for j, point in enumerate(case["rx"]):
        scene.add(Receiver(f"r{j}", position=[float(v) for v in point]))
    paths = PathSolver()(scene, max_depth=1, los=True, specular_reflection=True, diffuse_reflection=False,
                         refraction=False, diffraction=True, edge_diffraction=False, diffraction_lit_region=True,
                         samples_per_src=int(1e6), max_num_paths_per_src=int(1e6))
    a = np.array(paths.a[0]) + 1j * np.array(paths.a[1])  # [rx, rx_ant, tx, tx_ant, paths]
    interactions, valid = np.array(paths.interactions), np.array(paths.valid)  # [depth, rx, tx, paths]
    vertices = np.array(paths.vertices)  # [depth, rx, tx, paths, 3]
    rx, power, kinds, points = [], [], [], []
    for r in range(len(case["rx"])):
        for k in np.flatnonzero(valid[r, 0] & (np.abs(a[r, 0, 0, 0]) > 0)):
            codes = [int(c) for c in interactions[:, r, 0, k] if int(c) != 0]
            rx.append(r)
            power.append(20 * np.log10(np.abs(a[r, 0, 0, 0, k])))
            kinds.append("-".join({1: "R", 8: "D"}.get(c, "?") for c in codes))
            points.append(vertices[0, r, 0, k].astype(float).tolist())
    return {"d_gain_db": _strongest_d(len(case["rx"]), rx, power, kinds, points, case["edge_xy"]),
            "paths_by_kind": {k: kinds.count(k) for k in sorted(set(kinds))}}


def run_workers(case: dict, folder: Path, reuse_sionna: bool) -> dict:
    """Both tracers on ``case``, each in its own process; Sionna's result read back with
    ``reuse_sionna`` where an earlier run left it."""
    (folder / "case.json").write_text(json.dumps(case))
    found = {}
    for kind in ("sinroute", "sionna"):
        result = folder / f"{kind}.json"
        if not (kind == "sionna" and reuse_sionna and result.exists()):
            subprocess.run([sys.executable, __file__, "--worker", kind, "--case", str(folder / "case.json"),
                            "--result", str(result)], check=True)
        found[kind] = json.loads(result.read_text())
    return found


def closed_forms(profile, rx_points: np.ndarray) -> list[dict]:
    """Per receiver: nu of the main edge, the largest diffraction angle, P.526's losses."""
    from raytrace.knife_edge import (
        bullington_loss_db,
        deygout_loss_db,
        edge_nu,
        epstein_peterson_loss_db,
    )

    edges = edges_of(profile)
    rows = []
    for x, _, h in rx_points:
        rx = (float(x), float(h))
        relative = [(ex - TX[0], eh) for ex, eh in edges]
        ends = ((0.0, TX[1]), (rx[0] - TX[0], rx[1]))
        nu = max(edge_nu(d, ends[1][0] - d, eh - (TX[1] + (rx[1] - TX[1]) * d / ends[1][0]), WAVELENGTH_M)
                 for d, eh in relative)
        angle = max(np.degrees(np.arctan2(eh - TX[1], d) + np.arctan2(eh - rx[1], ends[1][0] - d))
                    for d, eh in relative)
        rows.append({"rx_m": [float(x), float(h)], "nu_main": float(nu), "angle_deg": float(angle),
                     "deygout_db": deygout_loss_db(relative, *ends, WAVELENGTH_M),
                     "epstein_peterson_db": epstein_peterson_loss_db(relative, *ends, WAVELENGTH_M),
                     "bullington_db": bullington_loss_db(relative, *ends, WAVELENGTH_M)})
    return rows


def _free_space_gain_db(rx_points: np.ndarray) -> np.ndarray:
    d = np.hypot(rx_points[:, 0] - TX[0], rx_points[:, 2] - TX[1])
    return 20 * np.log10(WAVELENGTH_M / (4 * np.pi * d))


def summarise(profile_name: str, rows: list[dict], ours: dict, theirs: dict | None, rx_points) -> dict:
    free = _free_space_gain_db(rx_points)
    judge = "deygout_db"
    errors = {"sinroute": [], "sionna": []}
    for i, row in enumerate(rows):
        for name, result in (("sinroute", ours), ("sionna", theirs)):
            gain = None if result is None else result["d_gain_db"][i]
            row[f"{name}_db"] = None if gain is None else float(free[i] - gain)
            if gain is not None:
                errors[name].append(row[f"{name}_db"] - row[judge])
    out = {"profile": profile_name, "receivers": len(rows), "rows": rows}
    for name, e in errors.items():
        e = np.asarray(e)
        out[name] = {"reached": int(e.size),
                     "median_error_db": float(np.median(e)) if e.size else None,
                     "max_abs_error_db": float(np.abs(e).max()) if e.size else None}
    out["closed_form_db"] = {"median": float(np.median([r[judge] for r in rows])),
                             "max": float(max(r[judge] for r in rows))}
    return out


def _plot(results: list[dict], corners: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(3, len(results))
    rows_of_panels = -(-len(results) // columns) + 1
    fig, axes = plt.subplots(rows_of_panels, columns, figsize=(4.6 * columns, 4.0 * rows_of_panels), sharey=True,
                             constrained_layout=True, squeeze=False)
    for ax in axes[:-1].ravel()[len(results):]:
        ax.set_visible(False)
    for ax, result in zip(axes.ravel(), results):
        rows = result["rows"]
        n = len(RX_HEIGHTS_M)
        for j, (b, marker) in enumerate(zip(BEYOND_M, ("o", "s", "^"))):
            pick = rows[j * n:(j + 1) * n]  # receivers are made beyond-major
            h = [r["rx_m"][1] for r in pick]
            ax.plot(h, [r["deygout_db"] for r in pick], "-", color="k", lw=1,
                    label="P.526 (Deygout)" if b == BEYOND_M[0] else None)
            ax.plot(h, [r["sinroute_db"] if r["sinroute_db"] is not None else np.nan for r in pick], marker,
                    color="tab:blue", mfc="none", label=f"sinroute, {b:g} m behind")
            ax.plot(h, [r["sionna_db"] if r["sionna_db"] is not None else np.nan for r in pick], marker,
                    color="tab:red", label=f"Sionna RT, {b:g} m behind")
        ax.set_title(f"{result['profile'].split(',')[0]} ({result['material']}): sinroute {result['sinroute']['reached']}, "
                     f"Sionna {result['sionna']['reached']} of {result['receivers']} reached", fontsize=9)
        ax.set_xlabel("receiver height [m]")
        ax.grid(alpha=0.3)
    for ax in axes[:-1, 0]:
        ax.set_ylabel("diffraction loss against free space [dB]")
    axes[0, 0].legend(fontsize=7, loc="lower left")
    corner_axes = axes[-1]
    for ax in corner_axes[2:]:
        ax.set_visible(False)
    for ax, material in zip(corner_axes, ("metal", "concrete")):
        for corner in (c for c in corners if c["material"] == material):
            phi = [r["phi_deg"] for r in corner["rows"]]
            colour = "k" if corner["polarization"] == "V" else "tab:gray"
            ax.plot(phi, [-r["exact_pec_db"] for r in corner["rows"]], "-", color=colour, lw=1,
                    label=f"exact series, perfect conductor, {corner['polarization']}")
            for name, c, marker in (("sinroute", "tab:blue", "o"), ("sionna", "tab:red", "x")):
                ax.plot(phi, [-r[f"{name}_db"] if r[f"{name}_db"] is not None else np.nan for r in corner["rows"]],
                        marker, color=c, mfc="none" if corner["polarization"] == "V" else c, ms=4,
                        label=f"{'Sionna RT' if name == 'sionna' else name}, {corner['polarization']}")
        ax.set_title(f"a building's corner (n = 1.5), {material}, 20 m from the edge", fontsize=9)
        ax.set_xlabel("receiver angle from the lit face [deg] (shadow boundary 225)")
        ax.set_ylabel("loss against the incident field [dB]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left")
    fig.suptitle("Deep shadow behind building profiles at 28 GHz: one diffraction (D) against ITU-R P.526")
    fig.savefig(path, dpi=130)
    plt.close(fig)


# A building's corner (exterior angle 270 deg, n = 1.5): a block 400 x 400 x 800 m in x, y >= 0, its
# vertical edge at the origin; phi from the face on y = 0 (phi = 0 along +x) through the exterior to
# the face on x = 0 (phi = 270 deg along +y). The transmitter 2 km away at phi' = 45 deg (a plane
# wave at the edge: the spherical spreading over 2 km against 20 m changes the diffracted field by
# 0.04 dB), receivers 20 m from the edge in its deep shadow (phi = 230 to 268 deg: no incident or
# reflected ray; the field is the diffracted one alone), all 400 m up, far from roof and ground.
CORNER_S_M, CORNER_RHO_M, CORNER_PHI_PRIME_DEG, CORNER_Z_M = 2000.0, 20.0, 45.0, 400.0
CORNER_PHI_DEG = np.arange(230.0, 268.1, 2.0)


def _on_corner(r: float, phi_deg: float) -> list[float]:
    phi = math.radians(phi_deg)
    return [r * math.cos(phi), -r * math.sin(phi), CORNER_Z_M]


def corner_case(material: str, polarization: str, folder: Path) -> dict:
    import trimesh

    block = trimesh.creation.box([400.0, 400.0, 800.0])
    block.apply_translation([200.0, 200.0, 400.0])
    ground = trimesh.Trimesh(vertices=[[-3000, -3000, 0], [3000, -3000, 0], [3000, 3000, 0], [-3000, 3000, 0]],
                             faces=[[0, 1, 2], [0, 2, 3]])
    xml = write_meshes({"buildings": block, "ground": ground}, material, folder)
    return {"scene": str(xml), "tx": _on_corner(CORNER_S_M, CORNER_PHI_PRIME_DEG),
            "rx": [_on_corner(CORNER_RHO_M, p) for p in CORNER_PHI_DEG], "polarization": polarization,
            "edge_xy": [0.0, 0.0], "material": material}


def summarise_corner(material: str, polarization: str, case: dict, found: dict) -> dict:
    """The diffracted field relative to the incident field at the edge, against the exact series
    (for metal; for concrete the perfectly conducting corner's series is shown beside, not a judge)."""
    from raytrace.knife_edge import wedge_series_field

    k = 2 * math.pi / WAVELENGTH_M
    # V (E along z, the edge): soft; H: hard
    exact = 20 * np.log10(np.abs(wedge_series_field(k * CORNER_RHO_M, np.radians(CORNER_PHI_DEG),
                                                    math.radians(CORNER_PHI_PRIME_DEG), 1.5, polarization == "V")))
    incident = 20 * math.log10(WAVELENGTH_M / (4 * math.pi * CORNER_S_M))
    rows, errors = [], {"sinroute": [], "sionna": []}
    for i, phi in enumerate(CORNER_PHI_DEG):
        row = {"phi_deg": float(phi), "exact_pec_db": float(exact[i])}
        for name in ("sinroute", "sionna"):
            gain = found[name]["d_gain_db"][i]
            row[f"{name}_db"] = None if gain is None else float(gain - incident)
            if gain is not None:
                errors[name].append(row[f"{name}_db"] - row["exact_pec_db"])
        rows.append(row)
    out = {"case": f"corner, {material}, {polarization}", "material": material, "polarization": polarization,
           "receivers": len(rows), "rows": rows}
    for name, e in errors.items():
        e = np.asarray(e)
        out[name] = {"reached": int(e.size), "median_against_pec_db": float(np.median(e)) if e.size else None,
                     "max_abs_against_pec_db": float(np.abs(e).max()) if e.size else None}
    return out


def add_worker_arguments(parser) -> None:
    """The hidden options by which the script runs one tracer in a process of its own."""
    parser.add_argument("--worker", choices=["sinroute", "sionna"], help=argparse.SUPPRESS)
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)


def ran_as_worker(args, workers: dict) -> bool:
    """With ``--worker``: run that tracer's worker on ``--case`` into ``--result`` (True)."""
    if not args.worker:
        return False
    Path(args.result).write_text(json.dumps(workers[args.worker](json.loads(Path(args.case).read_text()))))
    return True


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/judge_shadow")
    parser.add_argument("--reuse-sionna", action="store_true", help="read Sionna's results of an earlier run")
    add_worker_arguments(parser)
    args = parser.parse_args(argv)
    if ran_as_worker(args, {"sinroute": worker_sinroute, "sionna": worker_sionna}):
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for name, (profile, material) in PROFILES.items():
        folder = out / name.replace(", ", "_")
        xml = write_scene(profile, material, folder)
        rx_points = receivers(profile)
        case = {"scene": str(xml), "tx": [TX[0], 0.0, TX[1]], "rx": rx_points.tolist(), "polarization": "V",
                "edge_xy": None}
        found = run_workers(case, folder, args.reuse_sionna)
        summary = summarise(name, closed_forms(profile, rx_points), found["sinroute"], found["sionna"], rx_points)
        summary["material"] = material
        summary["paths_by_kind"] = {k: v["paths_by_kind"] for k, v in found.items()}
        results.append(summary)
        print(json.dumps({k: v for k, v in summary.items() if k != "rows"}), flush=True)
    corners = []
    for material in ("metal", "concrete"):
        for polarization in ("V", "H"):
            folder = out / f"corner_{material}_{polarization}"
            case = corner_case(material, polarization, folder)
            corner = summarise_corner(material, polarization, case, run_workers(case, folder, args.reuse_sionna))
            corners.append(corner)
            print(json.dumps({k: v for k, v in corner.items() if k != "rows"}), flush=True)
    (out / "results.json").write_text(json.dumps({"frequency_hz": FREQUENCY_HZ, "tx_m": TX, "profiles": results,
                                                  "corners": corners}, indent=1))
    _plot(results, corners, out / "judge_shadow.png")
    print(f"wrote {out / 'results.json'} and {out / 'judge_shadow.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
