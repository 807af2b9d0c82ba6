"""JammingSnake planner: OMPL search, CasADi optimisation and FTL command schedules
for follow-the-leader continuum robots with fibre-jamming variable stiffness."""

__version__ = "0.1.0"
