"""hil.operator — supervisors, teleop and the authority timeline; filled in by the operator issue.

Imported as `hil.operator` only. Run Python from the repository root with
PYTHONSAFEPATH=1 (setup.sh does): otherwise the current directory comes first on
sys.path and this folder would shadow the standard library's `operator`.
"""
