"""hil.operator — supervisors (scripted, pygame teleop, headless stub) and their protocol.

Imported as `hil.operator` only. Run Python from the repository root with
PYTHONSAFEPATH=1 (setup.sh does): otherwise the current directory comes first on
sys.path and this folder would shadow the standard library's `operator`.
"""

from hil.messages import ALLOWED_ROLES, KINDS, ROLES, ActorState, OperatorMessage

__all__ = ["ALLOWED_ROLES", "KINDS", "ROLES", "ActorState", "OperatorMessage"]
