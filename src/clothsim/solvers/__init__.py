"""Solvers, one module each, behind one interface (`Solver.step`), chosen by name."""

from __future__ import annotations

from clothsim.scene import SolverName
from clothsim.self_collision import SelfCollision
from clothsim.solvers.base import Solver
from clothsim.solvers.mass_spring import MassSpringSolver
from clothsim.solvers.xpbd import XPBDSolver

__all__ = ["Solver", "XPBDSolver", "MassSpringSolver", "SOLVERS", "make_solver"]

SOLVERS: dict[SolverName, type[Solver]] = {
    SolverName.XPBD: XPBDSolver,
    SolverName.MASS_SPRING: MassSpringSolver,
}


def make_solver(name: SolverName | str, model, *, self_collision: SelfCollision | None = None) -> Solver:
    """The solver called `name` ("xpbd" or "mass-spring"), set up for `model`.

    self_collision: the cloth's self-collision stage (`clothsim.self_collision.SelfCollision`),
    which the solver runs inside its substep; default none (a disabled one).
    """
    solver = SOLVERS[SolverName(name)](model)
    if self_collision is not None:
        solver.use_self_collision(self_collision)
    return solver
