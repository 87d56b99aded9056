"""The arms: every route a block compares with online RL, in one place.

    routes      the table of routes (what each changes, its data, whether it may yield NO_RL)
    plan        the card's `[arms]`: which routes run, their settings, maintenance, the pick rule
    sources     the data contract: each source's rows and its collection cost
    runners     how each route runs on a block's data (its evaluations and record)
    competence  the check each arm passes before its result counts
    watched     the supervised evaluation (the seeded person's takeovers, for ΔI)
    table       the attribution table the verdict reads
    hooks, probe, tuning, offline   the routes' machinery (actor hooks, touch probe, CMA-ES, IQL/CQL)

The block's stages that start and collect them are `hil.app.arms`.
"""

from hil.budgets.arms.routes import CHEAPER_ROUTES, ONLINE, ROUTE_NAMES, ROUTES, SOURCES, Route, defect_class

__all__ = ["ROUTES", "ROUTE_NAMES", "CHEAPER_ROUTES", "ONLINE", "SOURCES", "Route", "defect_class"]
