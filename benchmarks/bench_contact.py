"""Contact cost per substep for every collider shape, and for mesh colliders of growing size.

For each shape a 1 m square cloth of n x n vertices is dropped onto it (XPBD, default substeps)
and left to settle for `--settle` seconds, so that a good part of the cloth rests on the collider
as in a real drape. Then the contact stages of one substep, `detect_contacts` (at the predicted
positions) and `resolve_contacts` (sweep, projection, friction), are timed on that state, many
times over, and the median is reported with the number of listed contacts and, for scale, the
time of a whole substep (solver included).

Shapes: sphere (r = 0.3 m), plane, box (0.6 x 0.3 x 0.6 m), capsule and cylinder (r = 0.2 m, lying
along x), and a triangle-mesh sphere (r = 0.3 m, geodesic: even triangles) of about 1k, 10k and
100k triangles: the mesh's BVH makes a query near the surface cost O(log T), so the 100k mesh
should cost little more than the 1k one. Self-collision is off: only contact with colliders is
measured.

    python benchmarks/bench_contact.py                      # n = 64 and 128, every shape
    python benchmarks/bench_contact.py --sizes 64 --shapes sphere mesh-100k

Threads: set NUMBA_NUM_THREADS (1 gives the steadiest numbers on a shared machine).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
import trimesh

import clothsim
from clothsim.contact import detect_contacts, resolve_contacts
from clothsim.scene import (
    BoxSpec,
    CapsuleSpec,
    ClothSpec,
    CylinderSpec,
    MeshSpec,
    PlaneSpec,
    Scene,
    SimulationSettings,
    SphereSpec,
)

MESH_FREQUENCY = {"mesh-1k": 7, "mesh-10k": 22, "mesh-100k": 71}
"""Geodesic sphere frequencies: 20 f^2 triangles, 980, 9,680 and 100,820."""


def geodesic_sphere(radius: float, frequency: int) -> trimesh.Trimesh:
    """Icosahedron with every face cut into frequency^2 triangles, projected onto the sphere:
    triangles of nearly equal size and shape everywhere (no poles), like a scanned surface."""
    ico = trimesh.creation.icosahedron()
    f = frequency
    vertices, faces = [], []
    for a, b, c in ico.vertices[ico.faces]:
        index = {}
        for i in range(f + 1):
            for j in range(f + 1 - i):
                index[i, j] = len(vertices)
                vertices.append(a + (b - a) * i / f + (c - a) * j / f)
        for i in range(f):
            for j in range(f - i):
                faces.append((index[i, j], index[i + 1, j], index[i, j + 1]))
                if i + j < f - 1:
                    faces.append((index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]))
    v = np.asarray(vertices)
    mesh = trimesh.Trimesh(radius * v / np.linalg.norm(v, axis=1, keepdims=True), faces)
    mesh.merge_vertices()
    return mesh


def _sphere_obj(directory: Path, name: str) -> Path:
    mesh = geodesic_sphere(0.3, MESH_FREQUENCY[name])
    path = directory / f"{name}.obj"
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    lines += [f"f {a} {b} {c}" for a, b, c in mesh.faces + 1]
    path.write_text("\n".join(lines) + "\n")
    return path


def collider(name: str, directory: Path):
    """The collider called `name`, placed so that the cloth (falling from y = 0.45) lands on it."""
    if name == "sphere":
        return SphereSpec(radius=0.3)
    if name == "plane":
        return PlaneSpec(point=(0.0, 0.3, 0.0))
    if name == "box":
        return BoxSpec(center=(0.0, 0.15, 0.0), size=(0.6, 0.3, 0.6))
    if name == "capsule":
        return CapsuleSpec(center=(0.0, 0.1, 0.0), radius=0.2, length=0.6, axis=(1.0, 0.0, 0.0))
    if name == "cylinder":
        return CylinderSpec(center=(0.0, 0.1, 0.0), radius=0.2, height=0.8, axis=(1.0, 0.0, 0.0))
    return MeshSpec(mesh=str(_sphere_obj(directory, name)))


def bench(name: str, n: int, settle: float, repeats: int, directory: Path) -> dict:
    spec = collider(name, directory)
    scene = Scene(
        simulation=SimulationSettings(duration=settle),
        cloth=ClothSpec(resolution=(n, n), size=(1.0, 1.0), center=(0.0, 0.45, 0.0), self_collision=False),
        colliders=(spec,),
    )
    sim = clothsim.Simulation(scene)
    for _ in range(max(1, round(settle / sim.frame_dt))):
        sim.step_frame()
    dt = sim.frame_dt / sim.substeps
    model, contacts = sim.model, sim.contacts
    arrays = contacts.colliders.arrays
    sim.colliders.update(sim.time, sim.time + dt)
    q = sim.state.particle_q
    q_pred = q + dt * (sim.state.particle_qd + dt * model.gravity.astype(q.dtype))
    q_out = q_pred.copy()
    touched = np.zeros(model.particle_count, np.uint8)

    def detect():
        detect_contacts(
            arrays,
            q,
            q_pred,
            model.thickness,
            contacts.contact_particle,
            contacts.contact_collider,
            contacts.contact_count,
        )

    def resolve():
        q_out[:] = q_pred
        resolve_contacts(
            arrays,
            q,
            q_out,
            model.particle_inv_mass,
            model.thickness,
            contacts.contact_particle,
            contacts.contact_collider,
            contacts.contact_count,
            touched,
        )

    def copy_only():
        q_out[:] = q_pred

    def median_time(f) -> float:
        f()
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            f()
            samples.append(time.perf_counter() - start)
        return float(np.median(samples))

    detect_s = median_time(detect)
    resolve_s = max(0.0, median_time(resolve) - median_time(copy_only))
    in_contact = int((sim.colliders.signed_distances(q)[:, 0] < model.thickness + 1e-4).sum())
    substep_s = median_time(sim.substep)
    return {
        "shape": name,
        "n": n,
        "triangles": sim.colliders.meshes[0].tri_count if sim.colliders.meshes else 0,
        "listed": int(contacts.contact_count[0]),
        "touching": in_contact,
        "detect_us": detect_s * 1e6,
        "resolve_us": resolve_s * 1e6,
        "substep_us": substep_s * 1e6,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128], help="cloth vertices per side")
    parser.add_argument(
        "--shapes",
        nargs="+",
        default=["sphere", "plane", "box", "capsule", "cylinder", *MESH_FREQUENCY],
        choices=["sphere", "plane", "box", "capsule", "cylinder", *MESH_FREQUENCY],
    )
    parser.add_argument("--settle", type=float, default=0.5, help="simulated seconds before timing [s]")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per stage")
    args = parser.parse_args(argv)
    print(f"numba threads: {numba.get_num_threads()}; median of {args.repeats} calls per stage")
    header = (
        f"{'shape':>10} {'n':>4} {'tris':>7} {'listed':>7} {'touching':>8} {'detect':>10} {'resolve':>10}"
    )
    header += f" {'contact':>10} {'per vertex':>10} {'substep':>10}"
    print(header)
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            for name in args.shapes:
                r = bench(name, n, args.settle, args.repeats, Path(tmp))
                total = r["detect_us"] + r["resolve_us"]
                print(
                    f"{r['shape']:>10} {n:>4} {r['triangles']:>7} {r['listed']:>7} {r['touching']:>8}"
                    f" {r['detect_us']:>8.0f}us {r['resolve_us']:>8.0f}us {total:>8.0f}us"
                    f" {1e3 * total / (n * n):>8.1f}ns {r['substep_us']:>8.0f}us",
                    flush=True,
                )
    print("contact = detect + resolve per substep; per vertex = contact / (n * n); substep: the whole")
    print(f"substep (solver included); log2 of 100k/1k triangles = {math.log2(100):.1f}")


if __name__ == "__main__":
    main()
