"""Newton's cloth solvers on a square grid, with the settings of Newton's cloth_hanging example.

Those settings: 60 frames per second, 10 substeps per frame, 10 solver iterations, a cloth of 0.1 m cells and
0.1 kg particles fixed on one side, stretch stiffness 1e3, a ground plane; VBD optionally with particle self-contact
(margin 0.02, gap 0.01). Newton's models differ from CS184's: XPBD solves spring constraints implicitly, VBD
minimises an implicit-Euler energy of triangle (StVK) membranes per vertex block; both take few large substeps
where CS184's explicit Verlet takes many small ones. Only the cost per simulated second is compared.
"""

from __future__ import annotations

import time

import warp as wp


def build(solver_name: str, points: int, device: str, self_contact: bool):
    import newton

    builder = newton.ModelBuilder()
    builder.add_ground_plane()
    params = {
        "pos": wp.vec3(0.0, 0.0, 4.0),
        "rot": wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), wp.pi * 0.5),
        "vel": wp.vec3(0.0, 0.0, 0.0),
        "dim_x": points - 1,  # cells; points x points particles
        "dim_y": points - 1,
        "cell_x": 0.1,
        "cell_y": 0.1,
        "mass": 0.1,
        "fix_left": True,
        "edge_ke": 1.0e1,
        "edge_kd": 0.0,
        "particle_radius": 0.05,
    }
    if solver_name == "xpbd":
        params.update(add_springs=True, spring_ke=1.0e3, spring_kd=1.0e0)
    else:
        params.update(tri_ke=1.0e3, tri_ka=1.0e3, tri_kd=1.0e2)
    builder.add_cloth_grid(**params)
    if solver_name == "vbd":
        builder.color(include_bending=True)
    model = builder.finalize(device=device)
    model.soft_contact_ke = 1.0e2
    model.soft_contact_kd = 1.0e2 if solver_name == "vbd" else 1.0e0
    model.soft_contact_mu = 1.0
    if solver_name == "xpbd":
        solver = newton.solvers.SolverXPBD(model=model, iterations=10)
    else:
        solver = newton.solvers.SolverVBD(model=model, iterations=10, particle_enable_self_contact=self_contact,
                                          particle_self_contact_margin=0.02, particle_self_contact_gap=0.01)
    return newton, model, solver


def time_newton(solver_name: str, points: int, device: str, self_contact: bool, frames: int = 10):
    """Seconds per substep of one Newton solver on a points x points cloth, and the substeps per frame."""
    newton, model, solver = build(solver_name, points, device, self_contact)
    substeps = 10
    dt = 1.0 / 60.0 / substeps
    state_0, state_1 = model.state(), model.state()
    control = model.control()
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()

    def frame():
        nonlocal state_0, state_1
        for _ in range(substeps):
            state_0.clear_forces()
            pipeline.collide(state_0, contacts)
            solver.step(state_0, state_1, control, contacts, dt)
            state_0, state_1 = state_1, state_0

    graph = None
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as capture:
            frame()
        graph = capture.graph
    run = (lambda: wp.capture_launch(graph)) if graph is not None else frame
    run()
    wp.synchronize_device(device)
    t = time.perf_counter()
    for _ in range(frames):
        run()
    wp.synchronize_device(device)
    return (time.perf_counter() - t) / (frames * substeps), substeps
