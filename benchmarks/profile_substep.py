"""Where an XPBD substep's time goes: each stage timed on its own, over a phase of a scene.

The substep kernel (`clothsim.solvers.xpbd.xpbd_substep`) runs its stages in one compiled call,
which no timer can look into. Here a simulation's substeps are driven from Python instead, one
compiled stage at a time, with the same arguments in the same order (the solver prepares them as
for its own call, which is then skipped), and each stage is timed: the normals for the drag, the
prediction, collider detection, the stretch and bending sweeps, self-contact (making the pair
lists valid, activating the pairs, the Gauss-Seidel response), collider response, and the
self-collision failsafe (its lists, then continuous detection). A second simulation of the same
scene runs the compiled substeps over the same frames: its time per substep is printed for
comparison, and its positions must be bitwise equal to the driven ones (the check that the driver
runs what the kernel runs); the driven substeps follow the launch mode (parallel loops or the
calling thread) that the compiled ones chose. Each driven call pays the dispatcher's typing of
its arguments, 10-20 us for the self-collision and collider stages, whose named tuples have
dozens of fields, and the failsafe's time includes one more check of the skins (`_within_skins`,
about 30 us at 64 x 64): the driven substep of the lecture at 64 x 64 took 1.2x the compiled
one, of the pile (1024 particles) 1.3-1.55x, so the small stages, and small cloths, read high.

    python benchmarks/profile_substep.py                                # the lecture, frames 31-50
    python benchmarks/profile_substep.py --start 7 --frames 13          # its impact
    python benchmarks/profile_substep.py --resolution 128 --start 25 --frames 5
    python benchmarks/profile_substep.py --scene pile --start 5 --frames 5
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time

import numba
import numpy as np
from compare_builds import scene_for

import clothsim
import clothsim.cli
import clothsim.self_collision as sc_kernels
from clothsim.contact import detect_contacts, resolve_contacts
from clothsim.solvers import common, xpbd

PARAMETERS = list(inspect.signature(xpbd.xpbd_substep.py_func).parameters)


class StageTimer:
    """Sums of wall time per stage name, in the order first met."""

    def __init__(self):
        self.total: dict[str, float] = {}

    def __call__(self, name, fn, *args):
        start = time.perf_counter()
        result = fn(*args)
        self.total[name] = self.total.get(name, 0.0) + time.perf_counter() - start
        return result


def captured_arguments(sim, dt):
    """The arguments the solver passes to xpbd_substep for the next substep, by name, without
    running it."""
    solver = sim.solver
    captured = {}

    def capture(kernel, args, tuples):
        captured.update(zip(PARAMETERS, args, strict=True))

    solver._run_compiled, run = capture, solver._run_compiled
    try:
        solver._substep(sim.model, sim.state, sim._next, sim.contacts, dt)
    finally:
        solver._run_compiled = run
    return captured


def driven_substep(sim, timer, parallel: bool) -> tuple[bool, bool]:
    """One substep of sim, stage by stage (see the module docstring), its parallel loops launched
    (parallel) or on the calling thread, as the solver's launch choice would run them. Returns
    whether it rebuilt and whether it refreshed the pair lists."""
    dt = sim.frame_dt / sim.substeps
    sim.colliders.update(sim.time, sim.time + dt)
    sim.pin_paths.apply(sim.state, sim.time, sim.time + dt)
    solver, self_collision = sim.solver, sim.solver.self_collision
    rebuilds, refreshes = self_collision.rebuilds, self_collision.stats["refreshes"]
    solver.parallel = parallel
    threads = numba.get_num_threads()
    if not parallel:
        numba.set_num_threads(1)
    try:
        _stages(sim, dt, timer)
    finally:
        numba.set_num_threads(threads)
    sim.state, sim._next = sim._next, sim.state
    sim.time += dt
    return self_collision.rebuilds != rebuilds, self_collision.stats["refreshes"] != refreshes


def _self_contact_response(q, q_out, inv_mass, touched, sc, n_vt, n_all) -> None:
    """The Gauss-Seidel passes of `solve_self_contacts` over its active pairs, then friction."""
    for _ in range(sc_kernels.SELF_CONTACT_ITERATIONS):
        sc_kernels._apply_pairs(q_out, q, inv_mass, touched, sc, n_vt, n_all, np.bool_(False))
    if sc.friction[0] > 0.0:
        sc_kernels._apply_pairs(q_out, q, inv_mass, touched, sc, n_vt, n_all, np.bool_(True))


def _stages(sim, dt, timer) -> None:
    """The stages of one substep, repeated when the self-collision buffers grew."""
    self_collision = sim.solver.self_collision
    while True:
        a = captured_arguments(sim, dt)
        q, qd, q_out, qd_out, sc = a["q"], a["qd"], a["q_out"], a["qd_out"], a["self_collision"]
        inv_mass, touched, par, thickness = a["inv_mass"], a["touched"], a["parallel"], a["thickness"]
        contacts = (a["contact_particle"], a["contact_collider"], a["contact_count"])
        if a["drag"] > 0.0:
            normals = (a["normal_starts"], a["normal_incident"], a["tri_normals"])
            timer("normals", common.accumulate_vertex_normals, q, a["tri_indices"], a["normals"], *normals)
        timer(
            "predict",
            common.integrate_and_predict,
            q,
            qd,
            a["gravity"],
            inv_mass,
            a["normals"],
            a["drag"],
            a["dt"],
            q_out,
            qd_out,
        )
        timer("collider detection", detect_contacts, a["colliders"], q, q_out, thickness, *contacts)
        damping, step = a["damping_time"], a["dt"]
        if a["stencil_rows"].shape[1] > 0:
            stencil = [a[k] for k in ("stencil_rows", "stencil_rest", "stencil_stiffness", "stencil_lambda")]
            stretch = (xpbd.solve_distance_stencil, q_out, q, inv_mass, *stencil, a["stencil_work"])
            timer("stretch", *stretch, a["grid_nx"], a["stretch_iterations"], damping, step, par)
        else:
            springs = [a[k] for k in ("spring_indices", "spring_rest", "spring_stiffness", "spring_lambda")]
            blocks = (a["spring_blocks"], a["spring_block_colors"], a["stretch_iterations"])
            stretch = (xpbd.solve_distance_constraints, q_out, q, inv_mass, *springs, damping, *blocks)
            timer("stretch", *stretch, step, par)
        bending = [
            a[k]
            for k in (
                "bend_indices",
                "bend_weights",
                "bend_flat_scale",
                "bend_flat_inv_den",
                "bend_cos_rest",
                "bend_sin_rest",
                "bend_stiffness",
            )
        ]
        blocks = (a["bend_blocks"], a["bend_block_colors"], step, par)
        timer("bending", xpbd.solve_bending_constraints, q_out, q, inv_mass, *bending, damping, *blocks)
        # solve_self_contacts, stage by stage.
        lists_ok = True
        if sc.enabled[0] != 0 and sc_kernels._finite(q_out):
            lists_ok = timer("self-contact: lists", sc_kernels._ensure_lists, q, q_out, sc)
            if lists_ok:
                n_vt, n_all = timer("self-contact: activation", sc_kernels._activate, q, q_out, sc)
                response = (q, q_out, inv_mass, touched, sc, n_vt, n_all)
                timer("self-contact: response", _self_contact_response, *response)
        if a["colliders"].kind.shape[0] > 0:
            collider = (a["colliders"], q, q_out, inv_mass, thickness, *contacts, touched)
            timer("collider response", resolve_contacts, *collider)
        if lists_ok and sc.enabled[0] != 0:
            if sc_kernels._finite(q_out):
                lists_ok = timer("failsafe: lists", sc_kernels._ensure_lists, q, q_out, sc)
            if lists_ok:
                timer("failsafe", sc_kernels.prevent_self_crossing, q, q_out, inv_mass, touched, sc)
        if lists_ok:
            timer("velocities", common.velocities_from_positions, q, q_out, inv_mass, step, qd_out)
            break
        assert self_collision.needs_retry()  # the buffers grew: repeat the substep


def drive_frames(sim, timer, modes) -> tuple[int, int, int]:
    """Drive sim's substeps (`driven_substep`) for as many frames as modes holds launch modes.
    Returns the substeps, and those that rebuilt and those that refreshed (not rebuilt) the
    lists."""
    substeps = rebuilt = refreshed = 0
    while substeps < len(modes):
        for _ in range(sim.substeps):
            rebuild, refresh = driven_substep(sim, timer, modes[substeps])
            substeps += 1
            rebuilt += rebuild
            refreshed += refresh and not rebuild
        sim.frame += 1
        sim.time = sim.frame * sim.frame_dt
    return substeps, rebuilt, refreshed


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scene", default="sphere", help="bundled scene name or .toml file (default sphere)")
    parser.add_argument("--resolution", type=int, help="grid resolution N (N x N) for a grid cloth")
    parser.add_argument(
        "--start", type=int, default=30, help="frames stepped before the timing, at least 1 (default 30)"
    )
    parser.add_argument("--frames", type=int, default=20, help="frames timed (default 20)")
    args = parser.parse_args(argv)
    driven = clothsim.Simulation(scene_for(clothsim, args.scene, args.resolution))
    if driven.solver.name != "xpbd":
        name = driven.solver.name
        print(f"profile_substep: the scene's solver is {name!r}; this profiles xpbd only", file=sys.stderr)
        raise SystemExit(2)
    if args.start < 1 or args.frames < 1:
        print(
            f"profile_substep: --start {args.start}, --frames {args.frames}: both must be at least 1",
            file=sys.stderr,
        )
        raise SystemExit(2)
    compiled = clothsim.Simulation(scene_for(clothsim, args.scene, args.resolution))
    for _ in range(args.start - 1):
        driven.step_frame()
        compiled.step_frame()
    # The compiled substeps first, keeping the launch mode the solver chose for each (small
    # cloths run on the calling thread), which the driven substeps then follow.
    modes, last = [], [True]
    launch, choose, substep = compiled.solver.launch, compiled.solver.launch.choose, compiled.substep

    def chosen():
        last[0] = choose()
        return last[0]

    def counted(dt=None):  # the mode of a substep's last try (one that grew its buffers repeats)
        substep(dt)
        modes.append(last[0])

    launch.choose, compiled.substep = chosen, counted
    # The last frame before the timing is driven untimed: the first call of each stage from
    # Python loads its kernel from the cache (tens of ms).
    compiled.step_frame()
    drive_frames(driven, StageTimer(), modes)
    modes.clear()
    start = time.perf_counter()
    for _ in range(args.frames):
        compiled.step_frame()
    compiled_wall = time.perf_counter() - start
    timer = StageTimer()
    wall = time.perf_counter()
    substeps, rebuilt, refreshed = drive_frames(driven, timer, modes)
    wall = time.perf_counter() - wall
    same = np.array_equal(driven.positions, compiled.positions)
    first_frame, last_frame = args.start + 1, args.start + args.frames
    particles = driven.model.particle_count
    print(f"{args.scene} ({particles} particles), frames {first_frame}-{last_frame}, {substeps} substeps:")
    print(f"  lists rebuilt in {rebuilt} substeps, refreshed (not rebuilt) in {refreshed}")
    parallel = sum(modes)
    print(f"  {parallel} substeps with parallel loops, {substeps - parallel} on the calling thread")
    per = 1e6 / substeps
    print(f"  compiled substep: {per * compiled_wall:8.1f} us, driven {per * wall:8.1f} us")
    print(f"  driven positions bitwise equal to the compiled ones: {same}")
    staged = sum(timer.total.values())
    for name, total in timer.total.items():
        print(f"  {name:>26}: {1e6 * total / substeps:8.1f} us/substep  {100 * total / staged:5.1f} %")
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
