"""The routes an arm can take, in one table: what each changes, the data it may use, whether
it is a cheaper alternative to online RL, and the check that proves it a competent attempt.

    route           changes                               data                       NO_RL?
    online          the residual, by RLPD with supervision demos + its own replay      (the candidate)
    residual-zero   nothing (δa = 0): the rollback path   none                       no
    calibration     the fixture estimate (touch probe);   none                       yes
                    optionally the part's turn, per cycle
    tuning          controller / skill parameters         none (its own rollouts)    yes
    dataset         BC residual                           demos + corrections of     yes
                                                          the baseline (its own)
    offline         IQL / CQL residual                    the same                   yes
    offline-replay  IQL / CQL residual                    demos + the online replay  never: it exists
                                                                                     only because the
                                                                                     online block ran

A route's name claims no cause its evidence does not support: `defect_class` names one
only where the route's fix isolates it (an offline arm points to a data defect only when
it learned from the approved prior dataset alone).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Route", "ROUTES", "ROUTE_NAMES", "CHEAPER_ROUTES", "ONLINE", "SOURCES", "RL_DEPENDENT_SOURCES", "defect_class"]

ONLINE = "online"  # the RL candidate's route
# The data sources an arm may declare (their arrays and costs: hil.budgets.arms.sources).
SOURCES = ("demos", "prior", "baseline-corrections", "interventions", "online-replay", "baseline-rollouts")
# They exist only because the online block ran: its replay, and the person's corrections of the
# learning policy on the states its exploration reached.
RL_DEPENDENT_SOURCES = ("online-replay", "interventions")


@dataclass(frozen=True)
class Route:
    name: str
    changes: str  # what the route changes from the approved starting point
    defect: str  # the defect class a winning arm of this route points to
    sources: tuple[str, ...]  # the data sources it learns from by default (hil.budgets.arms.sources)
    cheaper: bool  # a cheaper alternative to RL: may make the verdict NO_RL
    rl_dependent: bool  # its data exist only because the online block ran
    competence: str  # what it must show before its result counts


ROUTES: dict[str, Route] = {r.name: r for r in (
    Route(ONLINE, "the residual, by RLPD with supervision", "—", ("demos", "online-replay"), False, True,
          "training coverage and the gates"),
    Route("residual-zero", "nothing: δa = 0 (the rollback path)", "none (the baseline itself)", (), False, False,
          "reproduces the baseline's steps bit for bit"),
    Route("calibration", "the fixture estimate, by a bounded touch probe (and, where the card asks, the part's "
          "turn in the gripper by a probe every cycle)", "calibration", (), True, False,
          "the probe recovers the pose (and the part's turn) on training seeds"),
    Route("tuning", "controller and skill parameters within the admissible set", "controller", (), True, False,
          "the best score by generation has flattened"),
    Route("dataset", "a BC residual on demos and the person's corrections of the baseline (HG-DAgger)", "data",
          ("demos", "baseline-corrections"),
          True, False, "retrained on the demos alone it reproduces the baseline; demo and actor observations agree"),
    Route("offline", "an IQL / CQL residual on fixed data", "data", ("demos", "baseline-corrections"), True, False,
          "not below matched BC on the same data; its loss curve has flattened"),
    Route("offline-replay", "an IQL / CQL residual on the online block's replay", "—", ("demos", "online-replay"),
          False, True, "not below matched BC on the same data; its loss curve has flattened"),
)}
ROUTE_NAMES = tuple(n for n in ROUTES if n != ONLINE)  # what a card's arms.run may list
CHEAPER_ROUTES = tuple(n for n, r in ROUTES.items() if r.cheaper)


def defect_class(route: str, sources: tuple[str, ...] | list[str] = ()) -> str:
    """The defect class a winning arm points to, given the data it actually used."""
    r = ROUTES.get(route)
    if r is None:
        return "—"
    if route.startswith("offline"):
        if sources and set(sources) <= {"prior"}:
            return "data"  # the approved dataset alone: refining on it fixes the data's use
        return "none claimed (offline refinement on " + (" + ".join(sources) or "no data") + ")"
    return r.defect
