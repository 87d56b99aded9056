"""hil.actors — see DESIGN.md §2; filled in by the issue that builds it."""
