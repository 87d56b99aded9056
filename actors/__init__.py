"""hil.actors: the actor loop, its hooks, evaluation, demos and Stage C shadow (README, Layout)."""
