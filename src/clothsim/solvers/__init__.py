"""Solvers, one module each, behind one interface (`Solver.step`), chosen by name."""

from __future__ import annotations

from clothsim.scene import SolverName
from clothsim.solvers.base import Solver
from clothsim.solvers.mass_spring import MassSpringSolver
from clothsim.solvers.xpbd import XPBDSolver

__all__ = ["Solver", "XPBDSolver", "MassSpringSolver", "SOLVERS", "make_solver"]

SOLVERS: dict[SolverName, type[Solver]] = {
    SolverName.XPBD: XPBDSolver,
    SolverName.MASS_SPRING: MassSpringSolver,
}


def make_solver(name: SolverName | str, model) -> Solver:
    """The solver called `name` ("xpbd" or "mass-spring"), set up for `model`."""
    return SOLVERS[SolverName(name)](model)
