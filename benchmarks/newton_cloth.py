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

# The cloth_hanging example's settings per solver: the cloth's (ModelBuilder.add_cloth_* keywords), the contact's
# (Model attributes) and the solver's; benchmarks/newton_mesh.py gives Newton's mesh cloths the same.
SUBSTEPS, ITERATIONS = 10, 10
EDGE = {"edge_ke": 1.0e1, "edge_kd": 0.0}
CLOTH = {"xpbd": {"add_springs": True, "spring_ke": 1.0e3, "spring_kd": 1.0e0},
         "vbd": {"tri_ke": 1.0e3, "tri_ka": 1.0e3, "tri_kd": 1.0e2}}
CONTACT = {"xpbd": {"soft_contact_ke": 1.0e2, "soft_contact_kd": 1.0e0, "soft_contact_mu": 1.0},
           "vbd": {"soft_contact_ke": 1.0e2, "soft_contact_kd": 1.0e2, "soft_contact_mu": 1.0}}


def make_solver(newton, builder, solver_name: str, device: str, self_contact: bool = False):
    """``(model, solver)`` of the cloth ``builder`` holds, with the example's contact and solver settings."""
    if solver_name == "vbd":
        builder.color(include_bending=True)
    model = builder.finalize(device=device)
    for key, value in CONTACT[solver_name].items():
        setattr(model, key, value)
    if solver_name == "xpbd":
        return model, newton.solvers.SolverXPBD(model=model, iterations=ITERATIONS)
    return model, newton.solvers.SolverVBD(model=model, iterations=ITERATIONS,
                                           particle_enable_self_contact=self_contact,
                                           particle_self_contact_margin=0.02, particle_self_contact_gap=0.01)


class Frames:
    """Frames of ``SUBSTEPS`` substeps of 1/60 s over ``model``, captured as one CUDA graph on CUDA.

    Attributes:
        state: the state a frame leaves (an even number of substeps: the one it started from).
    """

    def __init__(self, newton, model, solver, device):
        self.solver, self.dt = solver, 1.0 / 60.0 / SUBSTEPS
        self.state, self._next = model.state(), model.state()
        self.control = model.control()
        self.pipeline = newton.CollisionPipeline(model)
        self.contacts = self.pipeline.contacts()
        self.graph = None
        if wp.get_device(device).is_cuda:
            with wp.ScopedCapture(device=device) as capture:
                self._substeps()
            self.graph = capture.graph

    def _substeps(self) -> None:
        for _ in range(SUBSTEPS):
            self.state.clear_forces()
            self.pipeline.collide(self.state, self.contacts)
            self.solver.step(self.state, self._next, self.control, self.contacts, self.dt)
            self.state, self._next = self._next, self.state

    def __call__(self) -> None:
        if self.graph is not None:
            wp.capture_launch(self.graph)
        else:
            self._substeps()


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
        "particle_radius": 0.05,
        **EDGE,
        **CLOTH[solver_name],
    }
    builder.add_cloth_grid(**params)
    model, solver = make_solver(newton, builder, solver_name, device, self_contact)
    return newton, model, solver


def time_newton(solver_name: str, points: int, device: str, self_contact: bool, frames: int = 10):
    """Seconds per substep of one Newton solver on a points x points cloth, and the substeps per frame."""
    newton, model, solver = build(solver_name, points, device, self_contact)
    run = Frames(newton, model, solver, device)
    run()
    wp.synchronize_device(device)
    t = time.perf_counter()
    for _ in range(frames):
        run()
    wp.synchronize_device(device)
    return (time.perf_counter() - t) / (frames * SUBSTEPS), SUBSTEPS
